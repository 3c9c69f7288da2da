"""The fit's cost as named terms: :class:`FitProblem`.

One track's (or window's) cost is a sum of separate terms, each a method of :class:`FitProblem`
over the free parameters of :class:`FitState`:

- ``data``: robust, confidence-weighted 2D reprojection of the body's keypoints;
- ``smoothness``: the joints' motion between consecutive frames;
- ``floor_contact`` and ``floor_penetration``: the lowest sole on a known floor, nothing under it;
- ``pose_prior`` and the prior's other terms (``joint_limits``; VPoser's ``hand_pose``): the
  pluggable prior of :mod:`anonymizer.fit.priors`;
- ``shape_prior``: the free shape parameters towards their start;
- ``age_prior`` and ``height_prior``: a roster's or the keypoint estimator's age and height.

:meth:`FitProblem.terms` names every term of a stage and :meth:`FitProblem.cost` adds them up in
that order; the order is part of the arithmetic (floating-point addition does not associate), so
fits stay bit-identical to the closure this replaced.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch

from anonymizer.body.interface import BodyModel
from anonymizer.core.records import Camera
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import Floor
from anonymizer.fit.losses import bisquare, geman_mcclure, project, reprojection_loss, smoothness
from anonymizer.fit.priors import PosePrior
from anonymizer.fit.shape import ShapeSpace

SOLE_POINTS = (17, 18, 19, 20, 21, 22)  # toes and heels, in KEYPOINT_NAMES order


@dataclass(frozen=True)
class SizePrior:
    """A Gaussian prior on the fitted body's standing height (m) or age (years), in units of ``sd``."""

    quantity: Literal["height", "age"]
    mean: float
    sd: float
    weight: float


@dataclass
class FitState:
    """The free parameters L-BFGS moves, each a leaf tensor."""

    orient: torch.Tensor  # (T, 3) axis-angle
    transl: torch.Tensor  # (T, 3) metres
    pose: torch.Tensor  # (T, NB, 3) axis-angle per bone
    shape_free: torch.Tensor  # (1, K) the shape in the shape space's free form (anny: logits)
    log_focal: torch.Tensor  # (1,) log of the camera's focal scale


def floor_terms(heights: torch.Tensor, sole_offsets: torch.Tensor, contact_scale_m: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The floor's contact and penetration costs (unweighted, summed over frames) of (T, 23)
    keypoint heights above the floor in metres, given each sole point's height at rest (6,).

    Contact: each sole point's height above where it would touch the floor; the lowest of them,
    softly, is on it, robustly at ``contact_scale_m``. A softmin-weighted mean rather than a soft
    minimum, which lies below every value (by 0.01 ln 6 m with both feet flat) and so lifts the
    feet. Penetration: keypoints lie inside the body, so none may go below the floor, per
    centimetre squared; a margin above the floor (half a sole point's rest height, once used)
    also caught a walker's toes rolling off the floor and tilted the legs away from it.
    """
    clearance = heights[:, list(SOLE_POINTS)] - sole_offsets
    lowest_sole = (torch.softmax(-clearance / 0.01, dim=-1) * clearance).sum(-1)
    contact = geman_mcclure((lowest_sole / contact_scale_m) ** 2, 1.0)
    below = torch.relu(-heights) / 0.01
    return contact.sum(), (below ** 2).sum()


def smoothness_of(joints: torch.Tensor, term: Literal["velocity", "relative_velocity", "acceleration"]) -> torch.Tensor:
    """Scalar m^2 smoothness of (T, K, 3) joints by the config's ``smooth_term``."""
    if term == "acceleration":
        return smoothness(joints, 2)
    if term == "relative_velocity":
        # The body may translate freely (a walker covers ground); turning and bending still cost.
        return smoothness(joints - joints.mean(1, keepdim=True), 1)
    return smoothness(joints, 1)


def robust_penalty(config: FitConfig) -> Callable[[torch.Tensor], torch.Tensor]:
    """The config's robust penalty of squared pixel residuals (px^2 -> px^2)."""
    if config.robust_loss == "bisquare":
        return lambda residual_sq: bisquare(residual_sq, config.robust_sigma_px, config.bisquare_c)
    return lambda residual_sq: geman_mcclure(residual_sq, config.robust_sigma_px)


@dataclass(frozen=True)
class FitProblem:
    """What one fit minimises: the body, the camera, the observed keypoints and the weighted terms.

    Attributes:
        body: the body model; ``space``: its shape parameters' free form.
        camera: pinhole intrinsics (a calibrated camera's where ``floor`` is given).
        floor: the floor in the camera frame, if known.
        observed: (T, 23, 2) screened keypoints, pixels.
        config: the weights and the robust penalty of the terms.
        pose_prior: the pose prior.
        fit_shape: whether stage 2 moves the shape (else it is fixed, a window after the shape fit).
        start_free: (1, K) the shape prior's centre, in free form.
        sole_offsets: (6,) each sole point's height at rest, metres (with a floor).
        size_priors: age and height priors, in the order they are added.
    """

    body: BodyModel
    space: ShapeSpace
    camera: Camera
    floor: Floor | None
    observed: torch.Tensor
    config: FitConfig
    pose_prior: PosePrior
    fit_shape: bool
    start_free: torch.Tensor
    sole_offsets: torch.Tensor | None = None
    size_priors: tuple[SizePrior, ...] = ()

    @property
    def batch(self) -> int:
        return int(self.observed.shape[0])

    @property
    def scales_camera(self) -> bool:
        """Stage 2 also fits the focal scale: asked for, and no calibrated floor fixes the camera."""
        return self.config.optimise_camera_scale and self.floor is None

    # The terms, each a scalar tensor.

    def data(self, projected: torch.Tensor, observed: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        """``weight_data`` times the robust reprojection loss of (B, 23, 2) pixels, summed."""
        return self.config.weight_data * reprojection_loss(projected, observed, weights, robust_penalty(self.config))

    def smoothness(self, joints: torch.Tensor, stage2: bool) -> torch.Tensor:
        """The stage's smoothness weight times the joints' smoothness."""
        config = self.config
        weight = config.weight_smooth_stage2 if stage2 else config.weight_smooth
        return weight * smoothness_of(joints, config.smooth_term)

    def floor_contact_and_penetration(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The weighted floor contact and penetration terms of (T, 23, 3) keypoints."""
        assert self.floor is not None and self.sole_offsets is not None
        contact, below = floor_terms(self.floor.heights(joints), self.sole_offsets, self.config.floor_contact_scale_m)
        return self.config.weight_floor_contact * contact, self.config.weight_floor_penetration * below

    def shape_prior(self, shape_free: torch.Tensor) -> torch.Tensor:
        """``weight_shape`` times the squared distance of the free shape from its start, per frame
        (the prior weighs as much against a long track's data as against a short one's)."""
        return self.config.weight_shape * self.batch * ((shape_free - self.start_free) ** 2).sum() / 10

    def size_prior(self, value: torch.Tensor, prior: SizePrior) -> torch.Tensor:
        """``prior.weight`` times the squared z-score of a height or age, per frame."""
        return self.batch * prior.weight * ((value - prior.mean) / prior.sd) ** 2

    # The sum.

    def focal_scale(self, state: FitState, stage2: bool) -> torch.Tensor | float:
        return torch.exp(state.log_focal) if (stage2 and self.scales_camera) else 1.0

    def project(self, joints: torch.Tensor, scale: torch.Tensor | float = 1.0) -> torch.Tensor:
        """(B, K, 2) pixels of (B, K, 3) camera-frame points, the focal length times ``scale``."""
        camera = self.camera
        return project(joints, camera.fx * scale, camera.fy * scale, camera.cx, camera.cy)

    def keypoints(self, state: FitState, stage2: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """((1, K) shape, (T, 23, 3) keypoints) of ``state``."""
        # Stage 1 moves no shape: a detached one lets the body model reuse its rest model.
        shape = self.space.to_shape(state.shape_free if stage2 else state.shape_free.detach())
        return shape, self.body.pose(shape, state.orient, state.transl, state.pose).keypoints

    def terms(self, state: FitState, weights: torch.Tensor, stage2: bool, with_floor: bool) -> dict[str, torch.Tensor]:
        """Every term of the cost of ``state`` by name, in the order :meth:`cost` adds them.

        Args:
            weights: (T, 23) each keypoint's weight in the data term.
            stage2: add the pose, shape and size priors (stage 1 fits orientation and translation).
            with_floor: add the floor's terms.
        """
        shape, joints = self.keypoints(state, stage2)
        out = {
            "data": self.data(self.project(joints, self.focal_scale(state, stage2)), self.observed, weights),
            "smoothness": self.smoothness(joints, stage2),
        }
        if with_floor:
            out["floor_contact"], out["floor_penetration"] = self.floor_contact_and_penetration(joints)
        if not stage2:
            return out
        terms = self.pose_prior.terms(state.pose)
        assert len(terms) == len(self.pose_prior.term_names)
        out.update(zip(self.pose_prior.term_names, terms))
        if self.fit_shape:
            out["shape_prior"] = self.shape_prior(state.shape_free)
            height = years = None
            for prior in self.size_priors:
                if prior.quantity == "height":
                    # After the body's forward pass of the same shape: anny reuses its rest model.
                    height = self.body.height(shape)[0] if height is None else height
                    out["height_prior"] = self.size_prior(height, prior)
                else:
                    years = self.space.age_years(shape) if years is None else years
                    if years is not None:
                        out["age_prior"] = self.size_prior(years, prior)
        return out

    def cost(self, state: FitState, weights: torch.Tensor, stage2: bool, with_floor: bool) -> torch.Tensor:
        """The scalar cost per frame: :meth:`terms` added in order, over the frames."""
        total = None
        for term in self.terms(state, weights, stage2, with_floor).values():
            total = term if total is None else total + term
        assert total is not None
        return total / self.batch
