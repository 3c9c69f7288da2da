"""Kinematic fidelity: keypoints re-detected on the mesh video against the original's."""

from __future__ import annotations

import numpy as np

from anonymizer.core.records import Person2D
from anonymizer.metrics.pose import BODY_JOINTS
from anonymizer.track.hungarian import box_iou


def match_redetection(original: Person2D, candidates: list[Person2D]) -> Person2D | None:
    """The re-detected person overlapping the original's box most (None when none overlaps)."""
    if not candidates:
        return None
    iou = box_iou(np.array([original.box]), np.array([c.box for c in candidates]))[0]
    best = int(np.argmax(iou))
    return candidates[best] if iou[best] > 0 else None


def keypoint_hits(
    original: Person2D, redetected: Person2D | None, thresholds: tuple[float, ...], min_confidence: float, body_only: bool
) -> tuple[int, list[int]]:
    """(counted keypoints, hits per threshold) for one person in one frame.

    A keypoint counts when the original saw it with ``min_confidence``; it is a hit when the
    re-detected one lies within threshold x the larger side of the original box. A person not
    re-detected misses every counted keypoint.
    """
    kp = np.asarray(original.keypoints)
    idx = np.array(BODY_JOINTS) if body_only else np.arange(len(kp))
    valid = kp[idx, 2] >= min_confidence
    counted = int(valid.sum())
    if redetected is None or counted == 0:
        return counted, [0 for _ in thresholds]
    x0, y0, x1, y1 = original.box
    size = max(x1 - x0, y1 - y0)
    other = np.asarray(redetected.keypoints)
    dist = np.linalg.norm(kp[idx, :2] - other[idx, :2], axis=-1)[valid]
    return counted, [int((dist <= t * size).sum()) for t in thresholds]
