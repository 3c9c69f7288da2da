"""Re-identification risk: a linkage attack across clips, on the fitted and on the released shapes.

The attacker holds the release: every track's fitted shape (phenotype, height) and motion (the
per-frame body pose). For each track that has another clip of the same person, the attack picks
the nearest track from the *other* clips (Euclidean distance on z-scored features); top-1 is the
share of such probes whose pick is the same person. Chance is the expected top-1 of a random
pick: the mean, over probes, of the share of same-person tracks among the candidates.

A shape vector is the track's shape parameters in its body model's order (:func:`~anonymizer.shapes.generalise.shape_order`:
anny's six phenotype values, or SMPL-A's ten betas and alpha) followed by its height. Vectors of
different body models do not compare, so the attack and the generalisation each take tracks of
one body model (a run has one fit config, hence one body model) and refuse a mix.

The release holds generalised shapes (:mod:`anonymizer.shapes`: the shapes stage applies
:func:`~anonymizer.shapes.generalise.generalise_shapes` once per run, under ``[audit.reid]``).

The attack is run again on the released shapes, and the kinematic cost measured: how far the
released joints are from the fitted ones, and what that does to PCK.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from anonymizer.audit.records import LinkageResult
from anonymizer.shapes.generalise import shape_vector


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
    body_model: str = "anny"

    def shape_vector(self) -> np.ndarray:
        return shape_vector(self.phenotype, self.height_m, self.body_model)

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
