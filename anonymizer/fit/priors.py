"""Pose priors, pluggable (:class:`PosePrior`): the free default is a part-wise max-mixture of L2
terms (each limb and the trunk towards the nearest of a relaxed neutral pose and a few canonical
postures) plus anatomical joint limits (:class:`L2LimitsPrior`); :class:`VPoserPrior` replaces the
L2 by VPoser's latent mean, from a checkpoint the user supplies (:mod:`anonymizer.fit.vposer`).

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

from anonymizer.fit.losses import geman_mcclure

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


# The pose the L2 prior pulls towards and the fit starts from: anny's rest pose is an A-pose
# (arms 41 degrees out, elbows bent 48 degrees), which people seldom hold; a relaxed stance has
# the arms down at the sides. Seen side-on, how far the arms stand out is depth the keypoints
# do not show, and the prior's centre decides it. SMPL's zero pose is left as it is.
NEUTRAL_POSE: dict[str, tuple[float, float, float]] = {
    "upperarm01.L": (0.0, 0.5, 0.0), "upperarm01.R": (0.0, -0.5, 0.0),
    "lowerarm01.L": (0.3, 0.0, 0.0), "lowerarm01.R": (0.3, 0.0, 0.0),
}


def neutral_pose(bones: Sequence[str], dtype=torch.float32, device=None) -> torch.Tensor:
    """(NB, 3) axis-angle of :data:`NEUTRAL_POSE` for ``bones`` (zero for bones it does not name)."""
    return torch.tensor([NEUTRAL_POSE.get(b, (0.0, 0.0, 0.0)) for b in bones], dtype=dtype, device=device)


# Start poses a fit tries besides the neutral pose, for frames the neutral pose explains badly
# (a child sitting on the floor or on all fours is far from any standing pose, and L-BFGS from
# it tilts the whole body instead of bending the hips; arms raised overhead are reached by
# twisting the clavicles and spine instead). Rough canonical postures, keyed by bone name like
# the ranges above; bones not named are as in the neutral pose. SMPL's arms rest sideways
# (T-pose), so only its legs are posed.
START_POSES: dict[str, dict[str, tuple[float, float, float]]] = {
    "seated": {
        "upperleg01.L": (-1.4, 0.0, 0.0), "upperleg01.R": (-1.4, 0.0, 0.0),
        "lowerleg01.L": (0.3, 0.0, 0.0), "lowerleg01.R": (0.3, 0.0, 0.0),
        "left_hip": (-1.4, 0.0, 0.0), "right_hip": (-1.4, 0.0, 0.0),
        "left_knee": (0.3, 0.0, 0.0), "right_knee": (0.3, 0.0, 0.0),
    },
    "arms_raised": {
        "upperarm01.L": (0.0, -2.0, 0.0), "upperarm01.R": (0.0, 2.0, 0.0),
    },
    "all_fours": {
        "upperleg01.L": (-1.4, 0.0, 0.0), "upperleg01.R": (-1.4, 0.0, 0.0),
        "lowerleg01.L": (1.4, 0.0, 0.0), "lowerleg01.R": (1.4, 0.0, 0.0),
        "upperarm01.L": (-1.4, 0.0, 0.0), "upperarm01.R": (-1.4, 0.0, 0.0),
        "left_hip": (-1.4, 0.0, 0.0), "right_hip": (-1.4, 0.0, 0.0),
        "left_knee": (1.4, 0.0, 0.0), "right_knee": (1.4, 0.0, 0.0),
    },
}


# Body parts the mixture prior centres independently: a child may sit with an arm raised, so
# each limb picks its own nearest posture. anny's bones, then SMPL's (every posed bone of either
# model is named); a bone no part names forms a part of its own.
BODY_PARTS: dict[str, tuple[str, ...]] = {
    "leg.L": ("upperleg01.L", "lowerleg01.L", "foot.L", "left_hip", "left_knee", "left_ankle", "left_foot"),
    "leg.R": ("upperleg01.R", "lowerleg01.R", "foot.R", "right_hip", "right_knee", "right_ankle", "right_foot"),
    "arm.L": ("clavicle.L", "upperarm01.L", "lowerarm01.L", "left_collar", "left_shoulder", "left_elbow", "left_wrist", "left_hand"),
    "arm.R": ("clavicle.R", "upperarm01.R", "lowerarm01.R", "right_collar", "right_shoulder", "right_elbow", "right_wrist", "right_hand"),
    "trunk": ("spine04", "spine02", "neck01", "head", "spine1", "spine2", "spine3", "neck"),
}


def body_parts(bones: Sequence[str]) -> list[list[int]]:
    """Indices into ``bones`` per body part of :data:`BODY_PARTS`; each bone no part names is a part alone."""
    parts = [[i for i, b in enumerate(bones) if b in members] for members in BODY_PARTS.values()]
    named = {i for part in parts for i in part}
    return [part for part in parts if part] + [[i] for i in range(len(bones)) if i not in named]


def start_pose(bones: Sequence[str], name: str, dtype=torch.float32, device=None) -> torch.Tensor:
    """(NB, 3) axis-angle of the start pose ``name`` (a key of :data:`START_POSES`) for ``bones``."""
    table = START_POSES[name]
    return torch.tensor([table.get(b, NEUTRAL_POSE.get(b, (0.0, 0.0, 0.0))) for b in bones], dtype=dtype, device=device)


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
    ``term_names`` names each, in order, for :meth:`FitProblem.terms <anonymizer.fit.problem.FitProblem.terms>`.
    """

    term_names: tuple[str, ...]

    def terms(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Weighted scalar terms, each summed over frames."""
        ...


class L2LimitsPrior:
    """The free default: per body part (:data:`BODY_PARTS`), ``weight_pose`` times the squared
    distance of its rotations to the nearest of the neutral pose and the ``modes`` postures of
    :data:`START_POSES`, plus ``weight_limits`` times the squared excess past :data:`JOINT_RANGES`.

    The nearest centre is a max-mixture, as SMPLify's GMM pose prior takes the best of its
    components (Bogo et al. 2016): a single centre strong enough to settle what 2D keypoints
    leave open (how far a limb stands out in depth, a torso leaning towards the camera) would pull
    every seated, crawling or arms-raised child back towards standing. Taken per part, a child
    may sit with an arm raised. With ``scale_rad`` > 0 each part's squared distance d^2 enters
    robustly, as s^2 d^2 / (s^2 + d^2) (Geman-McClure): quadratic near a centre, bounded by s^2
    far from all of them, so a pose between the centres (a wave, an arm reaching forward) is left
    to the keypoints instead of being pulled to the nearest posture. With ``modes=()`` and
    ``scale_rad=0`` it is the plain L2 towards the neutral pose.
    """

    term_names = ("pose_prior", "joint_limits")

    def __init__(
        self, bones: Sequence[str], weight_pose: float, weight_limits: float, modes: Sequence[str] = (), scale_rad: float = 0.0
    ):
        self.bones = tuple(bones)
        self.weight_pose = weight_pose
        self.weight_limits = weight_limits
        self.scale_rad = scale_rad
        # (M, NB, 3): the neutral pose first, then the postures.
        self.centres = torch.stack([neutral_pose(self.bones, torch.float64)] + [start_pose(self.bones, m, torch.float64) for m in modes])
        self.parts = body_parts(self.bones)

    def terms(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, ...]:
        limits = self.weight_limits * joint_limit_penalty(body_pose, self.bones).sum()
        centres = self.centres.to(body_pose.dtype).to(body_pose.device)
        if len(centres) == 1 and self.scale_rad == 0:
            # The plain L2 (the paper's configuration), summed as it always was.
            return (self.weight_pose * ((body_pose - centres[0]) ** 2).sum(), limits)
        distance = ((body_pose[:, None] - centres[None]) ** 2).sum(-1)  # (B, M, NB)
        cost = 0.0
        for part in self.parts:
            nearest = distance[:, :, part].sum(-1).min(1).values  # (B,) rad^2
            if self.scale_rad > 0:
                nearest = geman_mcclure(nearest, self.scale_rad)
            cost = cost + nearest.sum()
        return (self.weight_pose * cost, limits)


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

    term_names = ("pose_prior", "hand_pose", "joint_limits")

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
