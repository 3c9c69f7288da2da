"""3D and 2D pose metrics.

MPJPE and PA-MPJPE are computed on the 12 body joints of COCO-17 (shoulders, elbows, wrists, hips,
knees, ankles): face points and feet are excluded because their definitions differ most between
body models and keypoint detectors. MPJPE aligns the pelvis (mid-hip) first; PA-MPJPE aligns by a
similarity Procrustes (rotation, translation, scale) per frame.
"""

from __future__ import annotations

import numpy as np

BODY_JOINTS = (5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16)
_L_HIP, _R_HIP = 11, 12


def _select(joints: np.ndarray) -> np.ndarray:
    return np.asarray(joints, dtype=np.float64)[..., list(BODY_JOINTS), :]


def mpjpe_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-joint position error after pelvis alignment, (T, K, 3) metres -> millimetres."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    pelvis_p = (pred[:, _L_HIP] + pred[:, _R_HIP]) / 2
    pelvis_t = (truth[:, _L_HIP] + truth[:, _R_HIP]) / 2
    p = _select(pred) - pelvis_p[:, None]
    t = _select(truth) - pelvis_t[:, None]
    return float(np.linalg.norm(p - t, axis=-1).mean() * 1000)


def procrustes_align(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Similarity transform of (K, 3) ``pred`` that best matches ``truth`` in least squares."""
    mu_p, mu_t = pred.mean(0), truth.mean(0)
    p, t = pred - mu_p, truth - mu_t
    u, s, vt = np.linalg.svd(p.T @ t)
    d = np.sign(np.linalg.det(u @ vt))
    fix = np.diag([1.0, 1.0, d])
    rot = u @ fix @ vt
    scale = (s * np.diag(fix)).sum() / (p ** 2).sum()
    return scale * p @ rot + mu_t


def pa_mpjpe_mm(pred: np.ndarray, truth: np.ndarray) -> float:
    """Procrustes-aligned MPJPE, (T, K, 3) metres -> millimetres."""
    p, t = _select(pred), _select(truth)
    errors = [np.linalg.norm(procrustes_align(pi, ti) - ti, axis=-1).mean() for pi, ti in zip(p, t)]
    return float(np.mean(errors) * 1000)


def pck(pred_2d: np.ndarray, truth_2d: np.ndarray, boxes: np.ndarray, threshold: float, valid: np.ndarray | None = None) -> float:
    """Percentage of correct 2D keypoints (0-1).

    A keypoint is correct when it lies within ``threshold`` times the larger side of the
    ground-truth person's 2D bounding box (the normaliser the AionHMR paper uses).

    Args:
        pred_2d, truth_2d: (T, K, 2) pixels.
        boxes: (T, 4) x0, y0, x1, y1 of the ground-truth person, pixels.
        valid: (T, K) mask of keypoints to count (default all).
    """
    pred_2d = np.asarray(pred_2d, dtype=np.float64)
    truth_2d = np.asarray(truth_2d, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    size = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    dist = np.linalg.norm(pred_2d - truth_2d, axis=-1)
    correct = dist <= threshold * size[:, None]
    mask = np.ones(correct.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if mask.sum() == 0:
        return float("nan")
    return float(correct[mask].mean())
