"""Pose priors, pluggable (:class:`PosePrior`): the free default is an L2 term plus anatomical
joint limits (:class:`L2LimitsPrior`); :class:`VPoserPrior` replaces the L2 by VPoser's latent
mean, from a checkpoint the user supplies (:mod:`anonymizer.fit.vposer`).

anny's angles are its "local-ref" rotations: axes aligned with the body's rest frame (x to the
body's left, y backwards, z up). A knee bends by a positive rotation about x; the other bones
get symmetric ranges per axis, wide enough for crawling, sitting and waving children.

SMPL's angles are each joint's rotation in its parent's frame from the T-pose (x to the body's
left, y up, z forward). Only the hinges get limits, the ones SMPLify's angle prior constrains
(Bogo et al. 2016): knees bend by a positive rotation about x, the left elbow by a negative and
the right by a positive rotation about y. Every other SMPL joint is left to the L2 (or VPoser)
term, because symmetric per-axis boxes on ball joints in SMPL's frames would cut off real poses.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, Sequence

import torch

if TYPE_CHECKING:
    from anonymizer.fit.vposer import VPoser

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
    # SMPL joints (see the module docstring).
    "left_knee": ((-0.1, 2.6), (-0.5, 0.5), (-0.5, 0.5)),
    "right_knee": ((-0.1, 2.6), (-0.5, 0.5), (-0.5, 0.5)),
    "left_elbow": ((-2.6, 2.6), (-2.6, 0.1), (-2.6, 2.6)),
    "right_elbow": ((-2.6, 2.6), (-0.1, 2.6), (-2.6, 2.6)),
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


class PosePrior(Protocol):
    """A prior over (B, NB, 3) per-bone axis-angle rotations, as weighted scalar terms.

    The fit adds the terms to its loss one after another (their sum is the prior); keeping them
    apart keeps the default fit's arithmetic exactly what it was before priors were pluggable.
    """

    def terms(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Weighted scalar terms, each summed over frames."""
        ...


class L2LimitsPrior:
    """The free default: ``weight_pose`` |rotations|^2 plus ``weight_limits`` times the squared
    excess past :data:`JOINT_RANGES`."""

    def __init__(self, bones: Sequence[str], weight_pose: float, weight_limits: float):
        self.bones = tuple(bones)
        self.weight_pose = weight_pose
        self.weight_limits = weight_limits

    def terms(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (
            self.weight_pose * (body_pose ** 2).sum(),
            self.weight_limits * joint_limit_penalty(body_pose, self.bones).sum(),
        )


class VPoserPrior:
    """VPoser on SMPL's 21 body joints: ``weight_pose`` |mu(pose)|^2, the squared mean of its
    encoder (eval mode: BatchNorm running statistics, no dropout), plus the joint limits.

    This is the penalty form of the SMPLify-X prior: instead of optimising the pose in VPoser's
    latent space (which would replace the per-bone rotations that the rest of the fit, the
    windows' warm starts and the records use), the rotations stay the free parameters and a pose
    pays for being far from the mode of VPoser's latent Gaussian. The encoder mean is smooth in
    the pose, which suits L-BFGS. SMPL's two hand joints (after the 21 VPoser covers) move no
    keypoint; they keep a plain L2 term so they stay at rest.
    """

    def __init__(self, vposer: "VPoser", bones: Sequence[str], weight_pose: float, weight_limits: float):
        self.vposer = vposer
        self.bones = tuple(bones)
        self.weight_pose = weight_pose
        self.weight_limits = weight_limits
        self.n_joints = vposer.n_joints
        if len(self.bones) < self.n_joints:
            raise ValueError(f"VPoser covers {self.n_joints} body joints; this body poses only {len(self.bones)}")

    def terms(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
        mu = self.vposer.latent_mean(body_pose[:, : self.n_joints])  # (B, latent)
        return (
            self.weight_pose * (mu ** 2).sum(),
            self.weight_pose * (body_pose[:, self.n_joints :] ** 2).sum(),
            self.weight_limits * joint_limit_penalty(body_pose, self.bones).sum(),
        )
