"""Re-identification risk: a linkage attack across clips, and a shape generalisation against it.

The attacker holds the release: every track's fitted shape (phenotype, height) and motion (the
per-frame body pose). For each track that has another clip of the same person, the attack picks
the nearest track from the *other* clips (Euclidean distance on z-scored features); top-1 is the
share of such probes whose pick is the same person. Chance is the expected top-1 of a random
pick: the mean, over probes, of the share of same-person tracks among the candidates.

Mitigation generalises shape before release:

- ``age_band``: every phenotype is snapped to its age band's template (every parameter neutral,
  age at the band's middle) and height is rounded to ``height_round_cm``;
- ``k_anonymous``: shapes are grouped by MDAV microaggregation into clusters of at least ``k``
  and each is replaced by its cluster's mean (phenotype and height).

The attack is run again on the generalised shapes, and the kinematic cost measured: how far the
joints move when each track is posed with its generalised shape, and what that does to PCK.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.audit.records import LinkageResult

logger = logging.getLogger(__name__)

PHENOTYPE_ORDER: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
_NEUTRAL = 0.5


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


def generalise_shapes(
    tracks: Sequence[TrackFeatures], config: ReidConfig, years_to_age_param: Callable[[float], float]
) -> list[tuple[dict[str, float], float]]:
    """(phenotype, height_m) to release for each track under ``config.mitigation``."""
    step = config.height_round_cm / 100.0
    if config.mitigation is Mitigation.NONE:
        return [(dict(t.phenotype), t.height_m) for t in tracks]
    if config.mitigation is Mitigation.AGE_BAND:
        out = []
        for t in tracks:
            age = t.age_years if t.age_years is not None else 0.0
            out.append((age_band_template(age, config, years_to_age_param), float(np.round(t.height_m / step) * step)))
        return out
    x = np.array([t.shape_vector() for t in tracks])
    std = x.std(axis=0)
    z = (x - x.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)
    result: list[tuple[dict[str, float], float] | None] = [None] * len(tracks)
    for group in mdav_clusters(z, config.k):
        mean = x[group].mean(axis=0)
        pheno = {k: float(v) for k, v in zip(PHENOTYPE_ORDER, mean[:-1])}
        for j in group:
            result[j] = (pheno, float(mean[-1]))
    return [r for r in result if r is not None]


def shape_vectors(shapes: Sequence[tuple[dict[str, float], float]]) -> list[np.ndarray]:
    return [np.array([p[k] for k in PHENOTYPE_ORDER] + [h]) for p, h in shapes]
