"""Pose priors. The free default is an L2 term (in the fit) plus these anatomical joint limits.

Angles are anny's "local-ref" rotations: axes aligned with the body's rest frame (x to the
body's left, y backwards, z up). A knee bends by a positive rotation about x; the other bones
get symmetric ranges per axis, wide enough for crawling, sitting and waving children.
"""

from __future__ import annotations

from typing import Sequence

import torch

# (min, max) radians per axis (x, y, z).
_WIDE = ((-2.6, 2.6),) * 3
JOINT_RANGES: dict[str, tuple[tuple[float, float], ...]] = {
    "lowerleg01.L": ((-0.1, 2.6), (-0.3, 0.3), (-0.3, 0.3)),
    "lowerleg01.R": ((-0.1, 2.6), (-0.3, 0.3), (-0.3, 0.3)),
    "upperleg01.L": ((-2.4, 1.0), (-1.2, 1.2), (-1.0, 1.0)),
    "upperleg01.R": ((-2.4, 1.0), (-1.2, 1.2), (-1.0, 1.0)),
    "foot.L": ((-0.9, 0.9), (-0.5, 0.5), (-0.5, 0.5)),
    "foot.R": ((-0.9, 0.9), (-0.5, 0.5), (-0.5, 0.5)),
    "spine04": ((-0.7, 0.7), (-0.5, 0.5), (-0.6, 0.6)),
    "spine02": ((-0.7, 0.7), (-0.5, 0.5), (-0.6, 0.6)),
    "neck01": ((-0.8, 0.8), (-0.6, 0.6), (-0.9, 0.9)),
    "head": ((-0.8, 0.8), (-0.6, 0.6), (-0.9, 0.9)),
    "clavicle.L": ((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5)),
    "clavicle.R": ((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5)),
}


def limits_tensor(bones: Sequence[str], dtype=torch.float32, device=None) -> torch.Tensor:
    """(NB, 3, 2) lower and upper bounds for ``bones``."""
    return torch.tensor([JOINT_RANGES.get(b, _WIDE) for b in bones], dtype=dtype, device=device)


def joint_limit_penalty(body_pose: torch.Tensor, bones: Sequence[str]) -> torch.Tensor:
    """(B,) squared excess (rad^2) of (B, NB, 3) rotations beyond the joint ranges."""
    limits = limits_tensor(bones, body_pose.dtype, body_pose.device)
    below = torch.relu(limits[None, :, :, 0] - body_pose)
    above = torch.relu(body_pose - limits[None, :, :, 1])
    return (below ** 2 + above ** 2).sum((-1, -2))
