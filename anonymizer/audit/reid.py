"""Re-identification risk: a linkage attack across clips, and a shape generalisation against it.

The attacker holds the release: every track's fitted shape (phenotype, height) and motion (the
per-frame body pose). For each track that has another clip of the same person, the attack picks
the nearest track from the *other* clips (Euclidean distance on z-scored features); top-1 is the
share of such probes whose pick is the same person. Chance is the expected top-1 of a random
pick: the mean, over probes, of the share of same-person tracks among the candidates.

Mitigation generalises shape, and the generalised shape is what the release holds (see
:mod:`anonymizer.audit.mitigation`, which applies :func:`generalise_shapes` once per run):

- ``age_band``: every phenotype is snapped to its age band's template (every parameter neutral,
  age at the band's middle) and its height parameter solved so that the template stands at the
  track's height rounded to ``height_round_cm``;
- ``k_anonymous``: shapes are grouped by MDAV microaggregation into clusters of at least ``k``
  and each is replaced by its cluster's mean phenotype.

Either way the released height is the standing height the released phenotype measures
(``height_of``), never a number beside the mesh: a template whose height parameter cannot reach
the rounded height (it is clamped to [0, 1]) releases the height it does reach.

The attack is run again on the released shapes, and the kinematic cost measured: how far the
released joints are from the fitted ones, and what that does to PCK.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.audit.records import LinkageResult

logger = logging.getLogger(__name__)

PHENOTYPE_ORDER: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
_NEUTRAL = 0.5
# Bisection steps of the height parameter: 2**-24 of its range, far below a millimetre.
_HEIGHT_STEPS = 24

HeightOf = Callable[[dict[str, float]], float]  # phenotype -> rest-pose standing height, metres


class ShapeSource(Protocol):
    """What generalisation reads of a track (a FitTrack or TrackFeatures)."""

    phenotype: dict[str, float]
    height_m: float
    age_years: float | None


@dataclass
class TrackFeatures:
    """What the release shows of one track; ``person`` is the steward's ground truth (memory only)."""

    subject_id: str
    clip_id: str
    person: str
    phenotype: dict[str, float]
    height_m: float
    age_years: float | None
    body_pose: np.ndarray  # (T, 3 * bones) axis-angle, radians

    def shape_vector(self) -> np.ndarray:
        return np.array([self.phenotype[k] for k in PHENOTYPE_ORDER] + [self.height_m])

    def motion_vector(self) -> np.ndarray:
        """Per pose component: mean, standard deviation and mean absolute frame-to-frame change."""
        pose = np.asarray(self.body_pose, dtype=np.float64)
        speed = np.abs(np.diff(pose, axis=0)).mean(axis=0) if len(pose) > 1 else np.zeros(pose.shape[1])
        return np.concatenate([pose.mean(axis=0), pose.std(axis=0), speed])


def _zscore(vectors: Sequence[np.ndarray]) -> np.ndarray:
    x = np.asarray(vectors, dtype=np.float64)
    std = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)


def _nearest(z: np.ndarray, i: int, candidates: list[int]) -> list[int]:
    """Candidates at the smallest distance from track ``i`` (several when tied, as generalised shapes are)."""
    dist = np.linalg.norm(z[candidates] - z[i], axis=1)
    best = dist.min()
    return [c for c, d in zip(candidates, dist) if d <= best + 1e-9]


def linkage_attack(vectors: Sequence[np.ndarray], persons: Sequence[str], clips: Sequence[str], features: str) -> LinkageResult:
    """Top-1 nearest-neighbour linkage of each track to tracks of other clips.

    Ties (identical generalised shapes) are broken at random, so a probe tied with ``n``
    candidates of which ``m`` are the same person counts ``m / n``: the attack's expected hit.

    Args:
        vectors: one feature vector per track (same length).
        persons: ground-truth identity per track.
        clips: clip id per track (a track is never matched within its own clip).
    """
    if len(vectors) < 2:
        return LinkageResult(features=features, probes=0, top1=None, chance=None)
    z = _zscore(vectors)
    hits, chances = [], []
    for i in range(len(z)):
        candidates = [j for j in range(len(z)) if clips[j] != clips[i]]
        same = [j for j in candidates if persons[j] == persons[i]]
        if not same:
            continue
        nearest = _nearest(z, i, candidates)
        hits.append(sum(persons[j] == persons[i] for j in nearest) / len(nearest))
        chances.append(len(same) / len(candidates))
    if not hits:
        return LinkageResult(features=features, probes=0, top1=None, chance=None)
    return LinkageResult(features=features, probes=len(hits), top1=float(np.mean(hits)), chance=float(np.mean(chances)))


def reidentified(vectors: Sequence[np.ndarray], persons: Sequence[str], clips: Sequence[str]) -> list[bool]:
    """Per track: are all its nearest tracks in other clips the same person?"""
    z = _zscore(vectors)
    out = []
    for i in range(len(z)):
        candidates = [j for j in range(len(z)) if clips[j] != clips[i]]
        out.append(bool(candidates) and all(persons[j] == persons[i] for j in _nearest(z, i, candidates)))
    return out


def age_band_template(age_years: float, config: ReidConfig, years_to_age_param: Callable[[float], float]) -> dict[str, float]:
    """The neutral phenotype of the age band holding ``age_years`` (age at the band's middle)."""
    edges = list(config.age_bands_years)
    band = max(0, min(len(edges) - 2, int(np.searchsorted(edges, age_years, side="right")) - 1))
    middle = (edges[band] + edges[band + 1]) / 2
    template = {k: _NEUTRAL for k in PHENOTYPE_ORDER}
    template["age"] = float(years_to_age_param(middle))
    return template


def mdav_clusters(x: np.ndarray, k: int) -> list[list[int]]:
    """MDAV microaggregation: groups of at least ``k`` rows of ``x`` (all in one group when fewer than 2k)."""
    remaining = list(range(len(x)))
    groups: list[list[int]] = []

    def take_around(row: int) -> list[int]:
        order = sorted(remaining, key=lambda j: (float(np.linalg.norm(x[j] - x[row])), j))
        return order[:k]

    while len(remaining) >= 3 * k:
        centre = x[remaining].mean(axis=0)
        far = max(remaining, key=lambda j: (float(np.linalg.norm(x[j] - centre)), -j))
        group = take_around(far)
        groups.append(group)
        remaining = [j for j in remaining if j not in group]
        far2 = max(remaining, key=lambda j: (float(np.linalg.norm(x[j] - x[far])), -j))
        group = take_around(far2)
        groups.append(group)
        remaining = [j for j in remaining if j not in group]
    if len(remaining) >= 2 * k:
        centre = x[remaining].mean(axis=0)
        far = max(remaining, key=lambda j: (float(np.linalg.norm(x[j] - centre)), -j))
        group = take_around(far)
        groups.append(group)
        remaining = [j for j in remaining if j not in group]
    if remaining:
        groups.append(remaining)
    return groups


def solve_height_param(phenotype: dict[str, float], target_m: float, height_of: HeightOf) -> dict[str, float]:
    """``phenotype`` with its ``height`` parameter set (in [0, 1]) so it stands ``target_m`` tall.

    Standing height grows with the parameter, so bisection finds it; a target outside what the
    other parameters allow ends at the nearer bound.
    """
    lo, hi = 0.0, 1.0
    for _ in range(_HEIGHT_STEPS):
        mid = (lo + hi) / 2
        if height_of({**phenotype, "height": mid}) < target_m:
            lo = mid
        else:
            hi = mid
    return {**phenotype, "height": (lo + hi) / 2}


def generalise_shapes(
    tracks: Sequence[ShapeSource], config: ReidConfig, years_to_age_param: Callable[[float], float], height_of: HeightOf
) -> list[tuple[dict[str, float], float]]:
    """(phenotype, height_m) to release for each track under ``config.mitigation``.

    ``none`` returns every fitted shape unchanged. Otherwise each height is ``height_of`` the
    released phenotype. ``k_anonymous`` clusters every track given, so the result for one track
    depends on all of them: call it once over every track of the run.
    """
    step = config.height_round_cm / 100.0
    if config.mitigation is Mitigation.NONE:
        return [(dict(t.phenotype), t.height_m) for t in tracks]
    if config.mitigation is Mitigation.AGE_BAND:
        out = []
        for t in tracks:
            age = t.age_years if t.age_years is not None else 0.0
            target = float(np.round(t.height_m / step) * step)
            pheno = solve_height_param(age_band_template(age, config, years_to_age_param), target, height_of)
            height = float(height_of(pheno))
            if abs(height - target) > 0.005:
                logger.warning(
                    "the age-band template reaches %.3f m, not the rounded %.2f m (its height parameter is "
                    "at a bound); the release states the %.3f m its mesh stands", height, target, height,
                )
            out.append((pheno, height))
        return out
    x = np.array([[t.phenotype[k] for k in PHENOTYPE_ORDER] + [t.height_m] for t in tracks])
    std = x.std(axis=0)
    z = (x - x.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)
    result: list[tuple[dict[str, float], float] | None] = [None] * len(tracks)
    for group in mdav_clusters(z, config.k):
        mean = x[group].mean(axis=0)
        pheno = {k: float(v) for k, v in zip(PHENOTYPE_ORDER, mean[:-1])}
        height = float(height_of(pheno))
        for j in group:
            result[j] = (pheno, height)
    return [r for r in result if r is not None]


def shape_vectors(shapes: Sequence[tuple[dict[str, float], float]]) -> list[np.ndarray]:
    return [np.array([p[k] for k in PHENOTYPE_ORDER] + [h]) for p, h in shapes]
