"""Mesh-video agreement with the fit: keypoints re-detected on the mesh video against the
detections the fit was fitted to. It shows that the render shows the fit; it is not accuracy."""

from __future__ import annotations

import numpy as np

from anonymizer.core.records import Person2D
from anonymizer.metrics.pose import BODY_JOINTS
from anonymizer.detect.similarity import box_iou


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


# COCO-17 indices of the body joints, grouped as the report shows them.
JOINT_GROUPS: dict[str, tuple[int, ...]] = {
    "shoulders": (5, 6),
    "elbows": (7, 8),
    "wrists": (9, 10),
    "hips": (11, 12),
    "knees": (13, 14),
    "ankles": (15, 16),
}
# Limb angle at the middle joint of each triple (COCO-17 indices).
LIMB_ANGLES: dict[str, tuple[int, int, int]] = {
    "left_shoulder": (11, 5, 7),
    "right_shoulder": (12, 6, 8),
    "left_elbow": (5, 7, 9),
    "right_elbow": (6, 8, 10),
    "left_hip": (5, 11, 13),
    "right_hip": (6, 12, 14),
    "left_knee": (11, 13, 15),
    "right_knee": (12, 14, 16),
}
_MIN_ANGLE_FRAMES = 5
_MIN_ANGLE_STD_RAD = 0.02  # about 1 degree: below this a limb did not move and correlation is noise


def group_hits(
    original: Person2D, redetected: Person2D | None, threshold: float, min_confidence: float
) -> dict[str, tuple[int, int]]:
    """Joint group -> (counted keypoints, hits within ``threshold`` x the original box's larger side)."""
    kp = np.asarray(original.keypoints)
    x0, y0, x1, y1 = original.box
    size = max(x1 - x0, y1 - y0)
    other = np.asarray(redetected.keypoints) if redetected is not None else None
    out = {}
    for name, joints in JOINT_GROUPS.items():
        idx = np.array(joints)
        valid = kp[idx, 2] >= min_confidence
        if other is None:
            out[name] = (int(valid.sum()), 0)
            continue
        dist = np.linalg.norm(kp[idx, :2] - other[idx, :2], axis=-1)
        out[name] = (int(valid.sum()), int((valid & (dist <= threshold * size)).sum()))
    return out


def limb_angles(person: Person2D | None, min_confidence: float) -> dict[str, float]:
    """Limb -> 2D angle at its middle joint in radians (NaN where a keypoint is unseen)."""
    out = {}
    if person is None:
        return {name: float("nan") for name in LIMB_ANGLES}
    kp = np.asarray(person.keypoints)
    for name, (a, b, c) in LIMB_ANGLES.items():
        if min(kp[a, 2], kp[b, 2], kp[c, 2]) < min_confidence:
            out[name] = float("nan")
            continue
        u, v = kp[a, :2] - kp[b, :2], kp[c, :2] - kp[b, :2]
        nu, nv = np.linalg.norm(u), np.linalg.norm(v)
        out[name] = float(np.arccos(np.clip(u @ v / (nu * nv), -1.0, 1.0))) if nu > 0 and nv > 0 else float("nan")
    return out


def angle_correlation(original: np.ndarray, redetected: np.ndarray) -> float | None:
    """Pearson correlation of two (T,) angle series over frames where both are finite.

    None when fewer than 5 frames have both, or either series hardly moves (a limb held still
    has no time series to correlate).
    """
    a, b = np.asarray(original, dtype=np.float64), np.asarray(redetected, dtype=np.float64)
    both = np.isfinite(a) & np.isfinite(b)
    if both.sum() < _MIN_ANGLE_FRAMES:
        return None
    a, b = a[both], b[both]
    if a.std() < _MIN_ANGLE_STD_RAD or b.std() < _MIN_ANGLE_STD_RAD:
        return None
    return float(np.corrcoef(a, b)[0, 1])
