"""Keypoints to the estimator's input: turned upright, centred on the person, divided by its size.

Dividing by the person's size removes what 2D cannot tell (distance, hence absolute size) and
keeps what it can: proportions and posture. The points are turned so the torso points up, so a
lying infant reads like a standing one (the turn itself is kept, as its cosine and sine, for the
orientation the estimator also predicts), and the lengths of the body's segments are given
outright, since their ratios are what carry age (an infant's head is a quarter of its length, an
adult's an eighth). Missing keypoints (below the confidence floor) are zeros with a zero
flag, and a segment with a missing end has length zero, so the network knows what it did not
see.
"""

from __future__ import annotations

import torch

from anonymizer.core.records import NUM_KEYPOINTS

# Segments whose lengths are given: head (eyes, ears, nose to shoulders), torso, arms, legs, feet.
SEGMENTS = (
    (1, 2), (3, 4), (0, 5), (0, 6), (5, 6), (11, 12), (5, 11), (6, 12), (5, 7), (6, 8), (7, 9), (8, 10),
    (11, 13), (12, 14), (13, 15), (14, 16), (15, 21), (16, 22), (21, 17), (22, 18),
)  # fmt: skip
FEATURES = NUM_KEYPOINTS * 3 + 2 + len(SEGMENTS)
_SHOULDERS, _HIPS = (5, 6), (11, 12)


def _mean_of(xy: torch.Tensor, valid: torch.Tensor, indices: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 2) mean of the valid points among ``indices``, and (...,) whether any was valid."""
    w = valid[..., list(indices)].to(xy.dtype)
    total = (xy[..., list(indices), :] * w[..., None]).sum(-2)
    count = w.sum(-1)
    return total / count.clamp(min=1.0)[..., None], count > 0


def normalise(keypoints: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """Upright, scale-free features of 2D keypoints.

    Args:
        keypoints: (..., 23, 3) (x px, y px, confidence).
        min_confidence: points below it count as missing.
    Returns:
        (..., FEATURES): 23 (x, y) turned so hips-to-shoulders points up (image -y), centred on the
        box around the usable points and divided by its larger side; 23 flags, 1 where the point is
        usable (not the confidence itself: each detector has a scale of its own, and MediaPipe
        says 1.0 of nearly every point); the cosine and sine of the turn; the SEGMENTS' lengths in the same units. A frame
        with fewer than two usable points is all zeros.
    """
    xy = keypoints[..., :2]
    conf = keypoints[..., 2]
    valid = conf >= min_confidence
    usable = valid.sum(-1) >= 2
    shoulders, has_s = _mean_of(xy, valid, _SHOULDERS)
    hips, has_h = _mean_of(xy, valid, _HIPS)
    # The torso's direction where both ends show; else the spread of the points (its long axis,
    # pointing away from the ankles' side), a weaker guess for a truncated body.
    centre_all, _ = _mean_of(xy, valid, tuple(range(NUM_KEYPOINTS)))
    axis = shoulders - hips
    has_axis = has_s & has_h & (axis.norm(dim=-1) > 1e-6)
    offsets = (xy - centre_all[..., None, :]) * valid[..., None].to(xy.dtype)
    cov = offsets.transpose(-1, -2) @ offsets  # (..., 2, 2)
    _, vectors = torch.linalg.eigh(cov + 1e-9 * torch.eye(2, dtype=xy.dtype))
    major = vectors[..., :, 1]
    head, has_head = _mean_of(xy, valid, (0, 1, 2, 3, 4, 5, 6))
    towards_head = ((head - centre_all) * major).sum(-1)
    major = torch.where((towards_head < 0)[..., None], -major, major)
    fallback = torch.where((has_head & (major.norm(dim=-1) > 0))[..., None], major, torch.tensor([0.0, -1.0], dtype=xy.dtype))
    up = torch.where(has_axis[..., None], axis, fallback)
    up = up / up.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    # Rotation taking ``up`` to (0, -1): a frame of the image's own up stays as it is.
    cos, sin = -up[..., 1], -up[..., 0]
    rot = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # (..., 2, 2)
    turned = xy @ rot.transpose(-1, -2)
    big = torch.finfo(xy.dtype).max / 4
    lo = torch.where(valid[..., None], turned, torch.full_like(turned, big)).amin(-2)
    hi = torch.where(valid[..., None], turned, torch.full_like(turned, -big)).amax(-2)
    lo = torch.where(usable[..., None], lo, torch.zeros_like(lo))
    hi = torch.where(usable[..., None], hi, torch.ones_like(hi))
    centre = (lo + hi) / 2
    size = (hi - lo).amax(-1).clamp(min=1e-6)
    norm = (turned - centre[..., None, :]) / size[..., None, None]
    keep = (valid & usable[..., None]).to(xy.dtype)
    norm = norm * keep[..., None]
    a = torch.tensor([s[0] for s in SEGMENTS])
    b = torch.tensor([s[1] for s in SEGMENTS])
    lengths = (norm[..., a, :] - norm[..., b, :]).norm(dim=-1) * keep[..., a] * keep[..., b]
    angle = torch.stack([cos, sin], -1) * usable[..., None].to(xy.dtype)
    return torch.cat([norm.flatten(-2), keep, angle, lengths], dim=-1)
