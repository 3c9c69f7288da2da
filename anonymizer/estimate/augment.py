"""Detector-like corruption of clean synthetic keypoints, drawn anew for every batch.

A keypoint detector on real footage is not a projection of the true joints: it jitters more at
wrists and ankles than at shoulders, puts a point on the wrong person or the wrong side now and
then, reports low confidence for what it cannot see, and sees nothing past the frame's edge.
Each of those is drawn here, so the estimator learns to read proportions through them.
"""

from __future__ import annotations

import math

import torch

from anonymizer.core.records import NUM_KEYPOINTS
from anonymizer.estimate.detector_map import DetectorMap, DetectorResiduals, body_frame, from_body, to_body

IMAGE_WIDTH = 640.0
IMAGE_HEIGHT = 480.0

# Relative jitter per keypoint: face points are sharp, the ends of limbs and the feet are not.
_JITTER = torch.tensor(
    [0.7, 0.7, 0.7, 0.8, 0.8, 1.0, 1.0, 1.3, 1.3, 1.6, 1.6, 1.1, 1.1, 1.3, 1.3, 1.6, 1.6, 1.8, 1.8, 1.8, 1.8, 1.8, 1.8]
)
# Left/right pairs of KEYPOINT_NAMES, and the limbs a detector swaps on its own.
_PAIRS = ((1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16), (17, 18), (19, 20), (21, 22))
_ARM_PAIRS = ((7, 8), (9, 10))
_LEG_PAIRS = ((13, 14), (15, 16), (17, 18), (19, 20), (21, 22))
# Body parts an occluder (a table, a parent, a blanket) hides.
_PARTS = (
    (7, 9),  # left forearm
    (8, 10),  # right forearm
    (13, 14, 15, 16, 17, 18, 19, 20, 21, 22),  # legs
    (15, 16, 17, 18, 19, 20, 21, 22),  # lower legs and feet
    (0, 1, 2, 3, 4),  # face
    (5, 7, 9, 11, 13, 15, 17, 19, 21),  # the far side
)
_FEET = tuple(range(17, 23))
_MISSING_CONFIDENCE = 0.1  # what a detector reports for a point it guesses


def _swap(points: torch.Tensor, which: torch.Tensor, pairs) -> torch.Tensor:
    """Swap the given left/right pairs of (N, T, 23, C) points where (N, T) ``which`` holds."""
    out = points.clone()
    for a, b in pairs:
        pa, pb = points[:, :, a], points[:, :, b]
        out[:, :, a] = torch.where(which[..., None], pb, pa)
        out[:, :, b] = torch.where(which[..., None], pa, pb)
    return out


def project(keypoints3d: torch.Tensor, focal: torch.Tensor) -> torch.Tensor:
    """(N, T, 23, 2) pixels of (N, T, 23, 3) camera-frame points through (N,) focal lengths."""
    z = keypoints3d[..., 2:3].clamp(min=0.05)
    centre = torch.tensor([IMAGE_WIDTH / 2, IMAGE_HEIGHT / 2], dtype=keypoints3d.dtype)
    return keypoints3d[..., :2] / z * focal[:, None, None, None] + centre


# Share of windows whose points move to where the detector marks them (the rest keep anny's own,
# as a detector of another definition would roughly give).
MAPPED_SHARE = 0.85
# Share of the mapped windows that take a real frame's residual (the rest: drawn noise).
RESIDUAL_SHARE = 0.6


def corrupt(
    keypoints3d: torch.Tensor,
    focal: torch.Tensor,
    generator: torch.Generator,
    strength: float = 1.0,
    detector_map: DetectorMap | None = None,
    residuals: DetectorResiduals | None = None,
    posture: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Detector-like 2D keypoints of clean camera-frame points, and which frames a window has.

    Args:
        keypoints3d: (N, T, 23, 3) metres, camera frame.
        focal: (N,) pixels.
        generator: the random stream (seeded by the caller: training is reproducible).
        strength: scales every corruption's probability and size (0: clean projection).
        detector_map: where the detector puts anny's keypoints (:mod:`.detector_map`), applied
            to MAPPED_SHARE of the windows before the noise.
        residuals: the detector's own errors on rendered subjects; RESIDUAL_SHARE of the mapped
            windows take one real frame's (drawn in the window's ``posture``, (N,) indices) in
            place of the drawn jitter, outliers, swaps and confidences.
    Returns:
        ((N, T, 23, 3) x px, y px, confidence; (N, T) bool frame mask, at least the first frame).
    """
    n, t = keypoints3d.shape[:2]
    dtype = keypoints3d.dtype

    def uniform(*shape):
        return torch.rand(*shape, generator=generator, dtype=dtype)

    def normal(*shape):
        return torch.randn(*shape, generator=generator, dtype=dtype)

    uv = project(keypoints3d, focal)
    real = torch.zeros(n, dtype=torch.bool)
    if detector_map is not None:
        mapped = uniform(n) < MAPPED_SHARE
        moved = detector_map.apply(uv)
        if residuals is not None:
            real = mapped & (uniform(n) < RESIDUAL_SHARE * strength)
            offsets, real_confidence = residuals.draw(posture, generator)
            frame = body_frame(moved)
            observed = from_body(to_body(moved, frame) + offsets[:, None].to(dtype), frame)
            moved = torch.where(real[:, None, None, None], observed, moved)
        uv = torch.where(mapped[:, None, None, None], moved, uv)
    lo, hi = uv.amin(2), uv.amax(2)  # (N, T, 2)
    size = (hi - lo).amax(-1).clamp(min=1.0)  # (N, T) px
    # Jitter: a level per window, correlated over its frames (half fixed, half per frame).
    level = (0.004 + 0.03 * uniform(n, 1, 1, 1) ** 1.5) * strength
    # A real frame's residual brings its own error; only the frame-to-frame wobble is added.
    level = torch.where(real[:, None, None, None], torch.full_like(level, 0.003 * strength), level)
    sigma = level * size[..., None, None] * _JITTER.to(dtype)[None, None, :, None]
    uv = uv + sigma * (0.6 * normal(n, 1, NUM_KEYPOINTS, 2) + 0.8 * normal(n, t, NUM_KEYPOINTS, 2))
    confidence = (0.95 - 4.0 * level[..., 0] - 0.1 * uniform(n, t, NUM_KEYPOINTS)).clamp(0.35, 1.0)
    # Outliers: a point snaps to something else (another person, the background).
    outlier = (uniform(n, t, NUM_KEYPOINTS) < 0.03 * strength) & ~real[:, None, None]
    angle = 2 * math.pi * uniform(n, t, NUM_KEYPOINTS)
    reach = (0.1 + 0.3 * uniform(n, t, NUM_KEYPOINTS)) * size[..., None]
    jump = torch.stack([torch.cos(angle), torch.sin(angle)], -1) * reach[..., None]
    uv = torch.where(outlier[..., None], uv + jump, uv)
    confidence = torch.where(outlier, 0.3 + 0.6 * uniform(n, t, NUM_KEYPOINTS), confidence)
    if residuals is not None:
        confidence = torch.where(real[:, None, None], real_confidence[:, None].to(dtype).expand(n, t, NUM_KEYPOINTS), confidence)
    points = torch.cat([uv, confidence[..., None]], -1)
    # Left/right confusions: one limb, or the whole body mirrored (a real residual has its own).
    drawn = ~real[:, None]
    points = _swap(points, (uniform(n, t) < 0.03 * strength) & drawn, _ARM_PAIRS)
    points = _swap(points, (uniform(n, t) < 0.03 * strength) & drawn, _LEG_PAIRS)
    points = _swap(points, (uniform(n, t) < 0.02 * strength) & drawn, _PAIRS)
    conf = points[..., 2].clone()
    # Occlusion: a part hidden in the whole window or in some of its frames.
    occluded = uniform(n) < 0.3 * strength
    part = (uniform(n) * len(_PARTS)).long().clamp(max=len(_PARTS) - 1)
    some_frames = uniform(n, t) < 0.7
    for k, indices in enumerate(_PARTS):
        hide = (occluded & (part == k))[:, None] & some_frames
        for i in indices:
            conf[:, :, i] = torch.where(hide, _MISSING_CONFIDENCE * uniform(n, t), conf[:, :, i])
    # Truncation at the frame's edge: everything below (or beside) a line through the body.
    truncated = uniform(n) < 0.15 * strength
    cut = lo[..., 1] + (0.3 + 0.55 * uniform(n, 1)) * (hi[..., 1] - lo[..., 1])  # (N, T)
    below = points[..., 1] > cut[..., None]
    conf = torch.where(truncated[:, None, None] & below, torch.zeros_like(conf), conf)
    side_cut = uniform(n) < 0.05 * strength
    cut_x = lo[..., 0] + (0.3 + 0.4 * uniform(n, 1)) * (hi[..., 0] - lo[..., 0])
    conf = torch.where(side_cut[:, None, None] & (points[..., 0] > cut_x[..., None]), torch.zeros_like(conf), conf)
    # Detectors without foot points (COCO-17 only).
    no_feet = uniform(n) < 0.2 * strength
    for i in _FEET:
        conf[:, :, i] = torch.where(no_feet[:, None], torch.zeros_like(conf[:, :, i]), conf[:, :, i])
    points[..., 2] = conf
    # Windows of 1..T frames, as short tracks and still images give.
    length = 1 + (uniform(n) * t).long().clamp(max=t - 1)
    mask = torch.arange(t)[None, :] < length[:, None]
    return points, mask
