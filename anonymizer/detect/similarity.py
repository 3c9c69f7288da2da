"""How alike two people's boxes and keypoints are: box IoU and object keypoint similarity (OKS).

OKS follows COCO's definition, ``exp(-d^2 / (2 s^2 k^2))`` per keypoint with ``s^2`` the object's
area and ``k = 2 sigma`` the keypoint's falloff, averaged over the keypoints both people show. The
sigmas are COCO's for the 17 body points and COCO-WholeBody's for the six foot points.
"""

from __future__ import annotations

import numpy as np

from anonymizer.core.records import FACE_KEYPOINTS, KEYPOINT_NAMES, NUM_KEYPOINTS

# COCO-17 then, in KEYPOINT_NAMES order, COCO-WholeBody's foot sigmas.
KEYPOINT_SIGMAS = np.array(
    [0.026, 0.025, 0.025, 0.035, 0.035, 0.079, 0.079, 0.072, 0.072, 0.062, 0.062,
     0.107, 0.107, 0.087, 0.087, 0.089, 0.089,
     0.068, 0.092, 0.066, 0.094, 0.066, 0.094]
)  # fmt: skip
# Keypoints at least this confident count in OKS.
OKS_MIN_CONFIDENCE = 0.3

assert KEYPOINT_SIGMAS.shape == (NUM_KEYPOINTS,)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU between (N, 4) and (M, 4) boxes (x0, y0, x1, y1) -> (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-9), 0.0)


def box_cover(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Share of each (N, 4) box ``a`` (x0, y0, x1, y1) lying inside each (M, 4) box ``b`` -> (N, M)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    width = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    height = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    return np.where(area_a[:, None] > 0, width * height / np.maximum(area_a[:, None], 1e-9), 0.0)


def oks(a: np.ndarray, b: np.ndarray, area: np.ndarray, min_confidence: float = OKS_MIN_CONFIDENCE) -> np.ndarray:
    """Object keypoint similarity of every pair.

    Args:
        a: (N, 23, 3) keypoints (x px, y px, confidence), the reference people.
        b: (M, 23, 3) keypoints.
        area: (N,) square pixels, the scale of each reference person (e.g. its box area).
        min_confidence: a keypoint counts where both people have it at least this confident.
    Returns:
        (N, M) in [0, 1]; 0 where a pair shares no confident keypoint.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    both = (a[:, None, :, 2] >= min_confidence) & (b[None, :, :, 2] >= min_confidence)  # (N, M, K)
    d2 = ((a[:, None, :, :2] - b[None, :, :, :2]) ** 2).sum(-1)  # (N, M, K)
    variances = (2 * KEYPOINT_SIGMAS) ** 2  # (K,)
    scale = np.maximum(np.asarray(area, dtype=np.float64), 1.0)[:, None, None]
    per_point = np.exp(-d2 / (2 * variances * scale))
    count = both.sum(-1)
    return np.where(count > 0, (per_point * both).sum(-1) / np.maximum(count, 1), 0.0)


def face_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Pixels between the faces (mean of the face keypoints, confident or not) of two (23, C) poses.

    BlazePose finds a person by the face: two poses with one face are one person's, however their
    bodies differ, and two faces apart are two people, however much body they share.
    """
    face = list(FACE_KEYPOINTS)
    return float(np.linalg.norm(np.asarray(a, dtype=np.float64)[face, :2].mean(0) - np.asarray(b, dtype=np.float64)[face, :2].mean(0)))


def _mirror_index() -> list[int]:
    index = {name: i for i, name in enumerate(KEYPOINT_NAMES)}
    swap = {"left_": "right_", "right_": "left_"}
    out = []
    for name in KEYPOINT_NAMES:
        side = next((s for s in swap if name.startswith(s)), None)
        out.append(index[swap[side] + name[len(side):]] if side else index[name])
    return out


MIRROR_INDEX: tuple[int, ...] = tuple(_mirror_index())  # keypoint i of a left-right swapped pose


def mirrored(points: np.ndarray) -> np.ndarray:
    """(..., K, C) keypoints with every left point and its right counterpart swapped: the pose a
    detector reports when it takes a person facing it for one facing away."""
    return np.asarray(points)[..., list(MIRROR_INDEX), :]
