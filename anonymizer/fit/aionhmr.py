"""AionHMR-a on one track: two-stage L-BFGS of a body model to 2D keypoints, with scale cues.

Stage 1 optimises each frame's global orientation and translation from the torso, head and
ankles, starting upright at the yaw the torso's 2D width implies (or face down where the torso
lies horizontal) in a relaxed neutral pose; frames that pose explains badly restart from seated,
all-fours and arms-raised poses and keep the best (:func:`_try_start_poses`). Stage 2 adds the
per-bone rotations, one shape shared by every frame of the track and, optionally, a camera
scale. The shape starts at a child: SMPL-A's alpha at 1, as the paper
initialises it, or anny at ``init_age_years``. Keypoints alone leave size and distance traded
off against each other; the scale cues of :mod:`anonymizer.fit.cues` fix that.

The cost is a sum of named terms (data, smoothness, floor, pose, shape and size priors), each a
method of :class:`~anonymizer.fit.problem.FitProblem`; this module runs the stages over it. The
optimiser is the same for every body model; what depends on the model's shape parameters is in
:mod:`anonymizer.fit.shape`, and the pose prior is pluggable (:mod:`anonymizer.fit.priors`).

Long tracks are fitted in windows (:func:`fit_sequence`): the shape first, on frames spread over
the whole track, then the poses window by window, each warm-started from the last and blended
over their overlap so no jump appears at a border.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable, Iterator

import numpy as np
import torch

from anonymizer.body.growth import height_for_age
from anonymizer.body.interface import BodyModel
from anonymizer.body.kernels import rotmat_to_rotvec, rotvec_to_rotmat
from anonymizer.core.records import Camera
from anonymizer.fit.body import build_pose_prior
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import Floor, ScaleCue, SubjectPrior, combine_sd
from anonymizer.fit.losses import weighted_error_px
from anonymizer.fit.priors import PosePrior, neutral_pose, start_pose
from anonymizer.fit.problem import SOLE_POINTS, FitProblem, FitState, SizePrior
from anonymizer.fit.screening import ScreenedKeypoints, residual_weights, screen_keypoints
from anonymizer.fit.shape import ShapeSpace, height_target, initial_phenotype, shape_space

if TYPE_CHECKING:
    from anonymizer.estimate.model import SizeAgeEstimate

logger = logging.getLogger(__name__)

_L_SHOULDER, _R_SHOULDER, _L_HIP, _R_HIP = 5, 6, 11, 12
_STAGE1_POINTS = (0, 5, 6, 11, 12, 15, 16)  # nose, shoulders, hips, ankles
_CALIBRATION_REL_SD = 0.01  # relative scale error a lab calibration leaves
# How far a fit's size sits from the truth with a floor, beyond the calibration and the spread of
# its frames: feet that do not rest flat (sitting, crawling, walking) and the body's own shape.
# benchmarks/fit_accuracy.py with camera + floor: mean |height error| 1.2-2.2 %, worst 4.5 %,
# while the spread and calibration alone claimed SDs the truth fell outside 12-75 % of the time.
_FLOOR_MODEL_REL_SD = 0.02


def default_camera(width: int, height: int, config: FitConfig) -> Camera:
    """Pinhole camera from the configured focal length, else from the field of view."""
    f = config.focal_length_px or (width / 2) / math.tan(math.radians(config.fov_deg) / 2)
    return Camera(fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height)


@dataclass
class TrackFitResult:
    """Fitted parameters of one track over the frames given (numpy, float64)."""

    phenotype: np.ndarray  # (K,) shape parameters, in body.shape_labels order
    height_m: float
    height_sd_m: float
    cues: list[ScaleCue]
    age_years: float | None  # None for a body model without an age (SMPL-A)
    global_orient: np.ndarray  # (T, 3) axis-angle
    transl: np.ndarray  # (T, 3) metres
    body_pose: np.ndarray  # (T, NB, 3) axis-angle
    joints3d: np.ndarray  # (T, 23, 3) metres, camera frame
    error_px: np.ndarray  # (T,)
    focal_scale: float = 1.0
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # (T,) indices into the input
    age_sd_years: float | None = None  # one-SD uncertainty of age_years, where something measured it
    objective: float = math.nan  # the final stage-2 cost per frame (data, smoothness, priors)
    # (T, 23) bool: the fit used a detection of the point (on the image, confident, consistent
    # in time and with the body); elsewhere the point is the priors' and its neighbours' guess.
    joints_observed: np.ndarray | None = None


def _screen(keypoints: np.ndarray, camera: Camera, config: FitConfig) -> ScreenedKeypoints:
    """A track's consecutive keypoints screened for detector errors (:mod:`anonymizer.fit.screening`)."""
    screened = screen_keypoints(
        np.asarray(keypoints), camera.width, camera.height, min_confidence=config.min_keypoint_confidence,
        temporal_scale=config.temporal_outlier_scale, swap_gain=config.swap_min_gain,
    )  # fmt: skip
    if any(screened.swapped.values()):
        logger.debug("left and right exchanged back in %s frames", screened.swapped)
    return screened


__all__ = ["TrackFitResult", "choose_start", "default_camera", "fit_sequence", "fit_track", "floor_point", "initial_phenotype"]


def _facing_orientation(body: BodyModel, space: ShapeSpace, pheno: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    """(T, 3) start orientations from the 2D layout of each frame.

    Upright, turned about the vertical by the yaw the torso's 2D width implies: its shoulders
    and hips appear narrower, relative to the torso's length, the more the person is turned
    (by the arccos of the ratio to the rest body's); the nose tells which way, and the left
    shoulder and hip appearing left of the right ones tell a person turned away. A side-on
    person started facing the camera ends in a wrong yaw that the limbs then bend to explain.
    Lying face down (crawling) where the torso is horizontal in the image, the head towards the
    side the shoulders are on.
    """
    facing = rotvec_to_rotmat(body.camera_facing_orient(1).to(body.dtype))[0]
    prone_right, prone_left = space.prone_rotations(body.dtype)
    rest = _rest_points(body, pheno, body.camera_facing_orient(1).to(body.dtype))[0]  # (23, 3)
    rest_width = float((rest[_L_SHOULDER] - rest[_R_SHOULDER])[0] + (rest[_L_HIP] - rest[_R_HIP])[0])
    rest_length = float(((rest[_L_SHOULDER] + rest[_R_SHOULDER]) / 2 - (rest[_L_HIP] + rest[_R_HIP]) / 2).norm())
    out = []
    for i in range(kp.shape[0]):
        c = conf[i]
        lr = 0.0
        for left, right in ((_L_SHOULDER, _R_SHOULDER), (_L_HIP, _R_HIP)):
            if c[left] > 0 and c[right] > 0:
                lr += float(kp[i, left, 0] - kp[i, right, 0])
        sh = [k for k in (_L_SHOULDER, _R_SHOULDER) if c[k] > 0]
        hp = [k for k in (_L_HIP, _R_HIP) if c[k] > 0]
        yaw = 0.0 if lr >= 0 else math.pi
        if sh and hp:
            torso = kp[i, sh].mean(0) - kp[i, hp].mean(0)
            if abs(float(torso[0])) > 1.5 * abs(float(torso[1])):
                out.append(prone_right if float(torso[0]) > 0 else prone_left)
                continue
            if len(sh) == 2 and len(hp) == 2 and c[0] > 0:
                # Pixels per metre along the torso, assuming it is upright (foreshortening of
                # the length by the camera's tilt is small next to that of the width by a turn).
                scale = float(torso.norm()) / rest_length
                turn = math.acos(min(1.0, abs(lr) / max(scale * rest_width, 1e-6)))
                towards_right = float(kp[i, 0, 0]) > float(kp[i, sh].mean(0)[0])
                # Rotating by -yaw about the camera's y turns the face towards image +x.
                yaw = turn if lr >= 0 else math.pi - turn
                yaw = -yaw if towards_right else yaw
        rot = torch.tensor([[math.cos(yaw), 0.0, math.sin(yaw)], [0.0, 1.0, 0.0], [-math.sin(yaw), 0.0, math.cos(yaw)]], dtype=body.dtype)
        out.append(rot @ facing)
    return rotmat_to_rotvec(torch.stack(out))


def _rest_points(body: BodyModel, pheno: torch.Tensor, orient: torch.Tensor) -> torch.Tensor:
    """(T, 23, 3) keypoints of the unposed body under each start orientation, at the origin."""
    with torch.no_grad():
        zeros = torch.zeros(orient.shape[0], 3, dtype=body.dtype)
        pose = torch.zeros(orient.shape[0], len(body.pose_bones), 3, dtype=body.dtype)
        return body.pose(pheno, orient, zeros, pose).keypoints


def _initial_translation(
    body: BodyModel, pheno: torch.Tensor, orient: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor, camera: Camera,
    floor: Floor | None,
) -> torch.Tensor:
    """(T, 3) start translations.

    With a floor: the feet's pixels cast onto the floor give their 3D position. Without: depth
    from the torso's pixel size, x/y from its centre.
    """
    joints = _rest_points(body, pheno, orient)  # (T, 23, 3)
    out = torch.zeros(kp.shape[0], 3, dtype=body.dtype)
    for i in range(kp.shape[0]):
        c = conf[i]
        sole = [k for k in SOLE_POINTS + (15, 16) if c[k] > 0]
        if floor is not None and sole:
            foot = floor_point(kp[i, sole].mean(0).double().cpu().numpy(), camera, floor)
            if foot is not None:
                out[i] = torch.as_tensor(foot, dtype=body.dtype) - joints[i, sole].mean(0)
                continue
        ok = all(c[k] > 0 for k in (_L_SHOULDER, _R_SHOULDER, _L_HIP, _R_HIP))
        if ok:
            sh = (kp[i, _L_SHOULDER] + kp[i, _R_SHOULDER]) / 2
            hp = (kp[i, _L_HIP] + kp[i, _R_HIP]) / 2
            torso_px = float((sh - hp).norm())
            centre = (sh + hp) / 2
            body_centre = (joints[i, _L_SHOULDER] + joints[i, _R_SHOULDER] + joints[i, _L_HIP] + joints[i, _R_HIP]) / 4
            torso_m = float(((joints[i, _L_SHOULDER] + joints[i, _R_SHOULDER]) / 2 - (joints[i, _L_HIP] + joints[i, _R_HIP]) / 2).norm())
        else:
            visible = kp[i][c > 0]
            if len(visible) >= 2:
                span = visible.max(0).values - visible.min(0).values
                torso_px, centre = max(float(span[1]), float(span[0])) / 3, visible.mean(0)
            else:
                torso_px, centre = camera.height / 4, torch.tensor([camera.cx, camera.cy], dtype=body.dtype)
            body_centre = joints[i].mean(0)
            torso_m = float((joints[i, 0] - joints[i, 15]).norm()) / 3
        depth = camera.fy * torso_m / max(torso_px, 1.0)
        target = torch.tensor([(float(centre[0]) - camera.cx) * depth / camera.fx, (float(centre[1]) - camera.cy) * depth / camera.fy, depth], dtype=body.dtype)
        out[i] = target - body_centre
    return out


def _misfit(uv: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    """(T,) confidence-weighted mean pixel error as a fraction of the person's 2D extent (the
    larger side of the box around the usable keypoints)."""
    error = weighted_error_px(uv, kp, conf)
    big = kp.abs().max() * 4 + 1.0
    lo = torch.where(conf[..., None] > 0, kp, big).min(1).values
    hi = torch.where(conf[..., None] > 0, kp, -big).max(1).values
    extent = (hi - lo).max(-1).values.clamp(min=1.0)
    return error / extent


def _try_start_poses(
    problem: FitProblem, state: FitState, orient0: torch.Tensor, observed: _Observed,
    estimated: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> None:
    """Restart stage 1 from the other start poses on the frames the neutral pose explains badly;
    keep, per frame, whichever start fits all keypoints best (``state``'s orientation,
    translation and pose are updated in place).

    From the neutral pose, L-BFGS meets a seated or crawling child's legs by tilting the whole
    body, a local minimum that stage 2 does not leave. Only frames whose misfit is above
    ``start_pose_misfit`` pay for the extra restarts, so standing and walking fits cost what
    they did; a warm-started frame (a window after the first) restarts only when its warm start
    fits badly, say where the child sat down, and keeps the warm start unless a restart fits better.
    ``estimated`` ((T, 3) orientations, (T, NB, 3) poses) is the keypoint estimator's reading of
    each frame, tried as one more start: it has seen lying, kneeling and squatting bodies that
    the fixed start poses do not cover.
    """
    body, config = problem.body, problem.config
    kp, conf, stage1_conf = observed.uv, observed.weight, observed.stage1_weight
    orient, transl, pose = state.orient, state.transl, state.pose
    pheno = problem.space.to_shape(state.shape_free.detach())
    with torch.no_grad():
        best = _misfit(problem.project(body.pose(pheno, orient, transl, pose).keypoints), kp, conf)
    rows = torch.nonzero(best > config.start_pose_misfit).flatten()
    if len(rows) == 0:
        return
    starts = [(name, start_pose(body.pose_bones, name, body.dtype, body.device).expand(len(rows), -1, -1).clone(), orient0[rows]) for name in config.start_poses]
    if estimated is not None:
        starts.append(("estimate", estimated[1][rows].clone(), estimated[0][rows]))
    for name, trial_pose, start_orient in starts:
        trial_orient = start_orient.clone().requires_grad_(True)
        trial_transl = transl.detach()[rows].clone().requires_grad_(True)

        def closure():
            uv = problem.project(body.pose(pheno, trial_orient, trial_transl, trial_pose).keypoints)
            return problem.data(uv, kp[rows], stage1_conf[rows]) / len(rows)

        _lbfgs([trial_orient, trial_transl], closure, config.stage1_iterations, config)
        with torch.no_grad():
            uv = problem.project(body.pose(pheno, trial_orient, trial_transl, trial_pose).keypoints)
            misfit = _misfit(uv, kp[rows], conf[rows])
            better = misfit < best[rows]
            logger.debug("start pose %s: misfit %s -> %s", name, best[rows].tolist(), misfit.tolist())
            take = rows[better]
            orient[take] = trial_orient.detach()[better]
            transl[take] = trial_transl.detach()[better]
            pose[take] = trial_pose[better]
            best[take] = misfit[better]


def _lbfgs(params: list[torch.Tensor], closure, steps: int, config: FitConfig) -> None:
    """``steps`` L-BFGS optimiser steps of ``lbfgs_inner_iterations`` iterations each."""
    if steps <= 0:
        return
    inner = config.lbfgs_inner_iterations
    optimizer = torch.optim.LBFGS(
        params,
        lr=config.lbfgs_lr,
        max_iter=inner if inner > 1 else steps,
        max_eval=int(math.ceil((inner if inner > 1 else steps) * config.lbfgs_max_eval_factor)),
        history_size=config.lbfgs_history,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-9,
        tolerance_change=1e-12,
    )

    def step():
        optimizer.zero_grad()
        loss = closure()
        loss.backward()
        return loss

    # With one inner iteration, one step of `steps` iterations is the same optimisation and
    # saves the per-step overhead.
    for _ in range(steps if inner > 1 else 1):
        optimizer.step(step)


def _sole_offsets(body: BodyModel, shape: torch.Tensor) -> torch.Tensor:
    """(6,) how far each sole keypoint (toes, heels) sits above the mesh's lowest point when the
    body of (1, K) ``shape`` stands in the rest pose, metres."""
    with torch.no_grad():
        n_bones = len(body.pose_bones)
        rest = body.pose(shape, body.camera_facing_orient(1).to(body.dtype), torch.zeros(1, 3, dtype=body.dtype), torch.zeros(1, n_bones, 3, dtype=body.dtype), vertices=True)
        assert rest.vertices is not None
        lowest = rest.vertices[0, :, 1].max()  # y points down in the camera frame
        return (lowest - rest.keypoints[0, list(SOLE_POINTS), 1]).clamp(min=0.0).detach()


def floor_point(pixel: np.ndarray, camera: Camera, floor: Floor) -> np.ndarray | None:
    """(3,) camera-frame point where the ray through ``pixel`` (x, y) meets the floor, or None
    when the ray does not go down to it."""
    n = np.asarray(floor.normal, dtype=np.float64)
    ray = np.array([(float(pixel[0]) - camera.cx) / camera.fx, (float(pixel[1]) - camera.cy) / camera.fy, 1.0])
    denom = float(n @ ray)
    if denom >= -1e-6:  # n points up: a ray reaching the floor goes against it
        return None
    return ray * (-float(floor.offset) / denom)


def _floor_scale(problem: FitProblem, state: FitState, observed: _Observed) -> float | None:
    """How much farther (>1) or nearer the body's lowest sole point is than the floor under its
    pixel: the median over frames of (depth where that pixel's ray meets the floor) / (fitted
    depth of that point). None when no frame shows a sole point over the floor."""
    assert problem.floor is not None
    kp, conf = observed.uv, observed.weight
    with torch.no_grad():
        shape = problem.space.to_shape(state.shape_free.detach())
        joints = problem.body.pose(shape, state.orient.detach(), state.transl.detach(), state.pose.detach()).keypoints.double().cpu().numpy()

    def lowest_foot_point(i: int) -> list[int]:
        visible = [k for k in SOLE_POINTS + (15, 16) if conf[i, k] > 0]
        return [max(visible, key=lambda k: float(kp[i, k, 1]))] if visible else []  # lowest in the image

    ratios = _floor_depth_ratios(joints, kp, problem.camera, problem.floor, lowest_foot_point)
    return float(np.median(ratios)) if ratios else None


def _floor_depth_ratios(joints: np.ndarray, kp: torch.Tensor, camera: Camera, floor: Floor, points_of_frame) -> list[float]:
    """Per frame, (depth where the ray through the mean pixel of ``points_of_frame(i)`` meets the
    floor) / (fitted depth of those points' mean); frames with no points, or whose ray misses
    the floor, are left out. ``joints``: (T, 23, 3) fitted keypoints, metres."""
    ratios = []
    for i in range(joints.shape[0]):
        points = points_of_frame(i)
        if not points:
            continue
        on_floor = floor_point(kp[i, points].double().cpu().numpy().mean(0), camera, floor)
        fitted = joints[i, points].mean(0)
        if on_floor is None or fitted[2] <= 0:
            continue
        ratios.append(float(on_floor[2]) / float(fitted[2]))
    return ratios


@dataclass(frozen=True)
class _Observed:
    """A track's keypoints as the fit sees them (screened) and as they were detected, on the body's device."""

    uv: torch.Tensor  # (T, 23, 2) screened pixels: swaps undone
    weight: torch.Tensor  # (T, 23) data weights: 0 for off-image, faint, temporally inconsistent points
    stage1_weight: torch.Tensor  # (T, 23) ``weight`` on the torso, head and ankles only (stage 1)
    detected_uv: torch.Tensor  # (T, 23, 2) the detections, which the reported error is against
    detected_weight: torch.Tensor  # (T, 23)
    size_px: torch.Tensor  # (T,) the person's 2D size

    @property
    def batch(self) -> int:
        return int(self.uv.shape[0])


def _observe(body: BodyModel, camera: Camera, keypoints: np.ndarray, config: FitConfig, screened: ScreenedKeypoints | None) -> _Observed:
    dtype, device = body.dtype, body.device
    kp_all = torch.as_tensor(np.asarray(keypoints), dtype=dtype, device=device)
    if screened is None:
        screened = _screen(keypoints, camera, config)
    # The fit sees the screened points: swaps undone, off-image, faint and temporally
    # inconsistent points without weight. The reported error stays against the detections.
    conf = torch.as_tensor(screened.weight, dtype=dtype, device=device)
    stage1_conf = torch.zeros_like(conf)
    stage1_conf[:, list(_STAGE1_POINTS)] = conf[:, list(_STAGE1_POINTS)]
    return _Observed(
        uv=torch.as_tensor(screened.uv, dtype=dtype, device=device),
        weight=conf,
        stage1_weight=stage1_conf,
        detected_uv=kp_all[..., :2],
        detected_weight=kp_all[..., 2] * ((kp_all[..., 2] >= config.min_keypoint_confidence) & torch.as_tensor(screened.in_frame, device=device)),
        size_px=torch.as_tensor(screened.size_px, dtype=dtype, device=device),
    )


@dataclass(frozen=True)
class _SizeSources:
    """What sets a track's size: a roster's height target, else the estimate (as start and, without
    a floor, as a prior as wide as its own uncertainty)."""

    target: tuple[float, float, ScaleCue] | None  # (height m, SD m, cue) from the roster
    estimated_shape: bool  # the estimate stands in for a roster: it sets the start
    estimate_prior: bool  # ... and, where no floor fixes the size, a height and age prior

    @classmethod
    def of(cls, prior: SubjectPrior | None, floor: Floor | None, estimate: "SizeAgeEstimate | None", config: FitConfig) -> "_SizeSources":
        target = height_target(prior, config)
        estimated = estimate is not None and target is None
        return cls(target, estimated, estimated and floor is None)

    def priors(self, prior: SubjectPrior | None, estimate: "SizeAgeEstimate | None", config: FitConfig) -> tuple[SizePrior, ...]:
        """The size priors, in the order the fit has always added them."""
        out = []
        if prior is not None and prior.age_months is not None:
            out.append(SizePrior("age", prior.age_months / 12, prior.age_sd_years or config.age_prior_sd_years, config.weight_age_prior))
        if self.target is not None:
            out.append(SizePrior("height", self.target[0], self.target[1], config.weight_height_prior))
        if self.estimate_prior:
            assert estimate is not None
            out.append(SizePrior("height", estimate.height_m, estimate.height_sd_m, config.weight_height_prior))
            out.append(SizePrior("age", estimate.age_years, max(estimate.age_sd_years, 0.05), config.weight_age_prior))
        return tuple(out)


def _start_shape(
    body: BodyModel, space: ShapeSpace, config: FitConfig, sizes: _SizeSources, *, prior: SubjectPrior | None,
    phenotype: np.ndarray | None, start_shape: np.ndarray | None, estimate: "SizeAgeEstimate | None",
) -> torch.Tensor:
    """(1, K) the shape the fit starts from (and keeps, given ``phenotype``)."""
    if phenotype is not None:
        return torch.as_tensor(phenotype[None], dtype=body.dtype)
    if start_shape is not None:
        return torch.as_tensor(np.asarray(start_shape)[None], dtype=body.dtype, device=body.device)
    if sizes.estimated_shape:
        assert estimate is not None
        return space.start_at(body, estimate.age_years, estimate.height_m, estimate.phenotype)
    return space.start(body, prior, config)


def _initial_state(
    body: BodyModel, space: ShapeSpace, camera: Camera, floor: Floor | None, observed: _Observed, start: torch.Tensor,
    fit_shape: bool, init: dict[str, np.ndarray] | None,
) -> tuple[FitState, torch.Tensor]:
    """(the free parameters at their start, (T, 3) the start orientations the restarts reuse)."""
    dtype = body.dtype
    # The free shape parameters L-BFGS moves (anny: logits of its phenotype; SMPL-A: betas, alpha).
    shape_free = space.to_free(start).clone().requires_grad_(fit_shape)
    orient0 = _facing_orientation(body, space, start, observed.uv, observed.weight)
    transl0 = _initial_translation(body, start, orient0, observed.uv, observed.weight, camera, floor)
    pose0 = neutral_pose(body.pose_bones, dtype, body.device).expand(observed.batch, -1, -1).clone()
    if init is not None:
        mask = torch.as_tensor(init["mask"], dtype=torch.bool)
        orient0[mask] = torch.as_tensor(init["global_orient"], dtype=dtype)[mask]
        transl0[mask] = torch.as_tensor(init["transl"], dtype=dtype)[mask]
        pose0[mask] = torch.as_tensor(init["body_pose"], dtype=dtype)[mask]
    state = FitState(
        orient=orient0.clone().requires_grad_(True),
        transl=transl0.clone().requires_grad_(True),
        pose=pose0.clone().requires_grad_(True),
        shape_free=shape_free,
        log_focal=torch.zeros(1, dtype=dtype, requires_grad=True),
    )
    return state, orient0


def fit_track(
    body: BodyModel,
    camera: Camera,
    keypoints: np.ndarray,
    config: FitConfig,
    *,
    prior: SubjectPrior | None = None,
    floor: Floor | tuple[np.ndarray, float] | None = None,
    phenotype: np.ndarray | None = None,
    init: dict[str, np.ndarray] | None = None,
    pose_prior: PosePrior | None = None,
    estimate: "SizeAgeEstimate | None" = None,
    start_shape: np.ndarray | None = None,
    screened: ScreenedKeypoints | None = None,
    progress: Callable[[float], None] | None = None,
) -> TrackFitResult:
    """Fit one track (or one window of it).

    Args:
        body: the body model.
        camera: pinhole intrinsics (a calibrated camera's when ``floor`` is given).
        keypoints: (T, 23, 3) observed (x px, y px, confidence) per frame, in time order.
        config: fit settings.
        prior: the roster's age, sex and height of this subject, if known.
        floor: the floor in the camera frame (a :class:`~anonymizer.fit.problem.Floor` or its
            ``(n, d)``: height above it = n . x + d), if known.
        phenotype: (K,) shape parameters to keep fixed (windows after the shape fit); else
            the shape is fitted.
        init: start values ``global_orient`` (T, 3), ``transl`` (T, 3), ``body_pose`` (T, NB, 3),
            for any subset of the frames marked by ``init["mask"]`` (T,) bool.
        pose_prior: the pose prior; by default the one ``config`` names.
        estimate: the keypoint estimator's reading of these frames. Without a roster age or
            height it sets the shape's start and, without a floor, a height and age prior with
            its own SD (which is then the height's reported SD); its per-frame orientation and
            pose are one more start for frames the neutral pose fits badly.
        start_shape: (K,) shape to start from instead (one of :func:`fit_sequence`'s age starts).
        screened: these frames' keypoints as :func:`~anonymizer.fit.screening.screen_keypoints`
            saw them over the whole track; else they are screened here, which judges them against
            their neighbours in this array, so it must hold consecutive frames.
        progress: called after each L-BFGS stage with the share of this fit's planned L-BFGS
            steps done (0 to 1, rising; 1 after the last stage), for a progress bar only.
    """
    floor = Floor(*floor) if floor is not None else None
    observed = _observe(body, camera, keypoints, config, screened)
    space = shape_space(body)
    pose_prior = pose_prior if pose_prior is not None else build_pose_prior(config, body)
    sizes = _SizeSources.of(prior, floor, estimate, config)
    fit_shape = phenotype is None
    start = _start_shape(body, space, config, sizes, prior=prior, phenotype=phenotype, start_shape=start_shape, estimate=estimate)
    state, orient0 = _initial_state(body, space, camera, floor, observed, start, fit_shape, init)
    problem = FitProblem(
        body=body, space=space, camera=camera, floor=floor, observed=observed.uv, config=config, pose_prior=pose_prior,
        fit_shape=fit_shape, start_free=state.shape_free.detach().clone(),
        sole_offsets=_sole_offsets(body, start) if floor is not None else None, size_priors=sizes.priors(prior, estimate, config),
    )  # fmt: skip
    estimated_pose = None
    if estimate is not None and body.name == "anny" and estimate.body_pose.shape[0] == observed.batch:
        estimated_pose = (
            torch.as_tensor(estimate.global_orient, dtype=body.dtype, device=body.device),
            torch.as_tensor(estimate.body_pose, dtype=body.dtype, device=body.device),
        )
    roster_size = prior is not None and (prior.age_months is not None or prior.height_m is not None)
    problem, weights = _optimise(problem, state, observed, orient0, estimated_pose, rescale_to_floor=fit_shape and not roster_size, progress=progress)
    return _result(problem, state, observed, weights, sizes, prior, estimate)


def _optimise(
    problem: FitProblem, state: FitState, observed: _Observed, orient0: torch.Tensor,
    estimated_pose: tuple[torch.Tensor, torch.Tensor] | None, *, rescale_to_floor: bool, progress: Callable[[float], None] | None,
) -> tuple[FitProblem, torch.Tensor]:
    """The L-BFGS stages on ``state`` (in place): stage 1 (orientation, translation), its
    restarts, the floor, stage 2 (everything) and its reweighting rounds.

    Returns the problem as it ends (the floor may restart the shape, and with it the shape
    prior's centre and the soles' rest heights) and the data weights of the last round.
    """
    config, floor = problem.config, problem.floor
    orient, transl = state.orient, state.transl
    # Progress by L-BFGS steps planned, the fit's cost: a window of hundreds of frames takes
    # minutes, and its stages are the only points in it where one can be reported.
    restarts = len(config.start_poses) + (estimated_pose is not None)
    floor_steps = max(1, config.stage1_iterations // 2) if floor is not None else 0
    rounds = config.reweight_rounds if config.stage2_iterations > 0 else 0
    planned = config.stage1_iterations * (1 + restarts) + floor_steps + config.stage2_iterations + rounds * config.reweight_iterations
    steps_done = 0

    def advance(steps: int) -> None:
        nonlocal steps_done
        steps_done += steps
        if progress is not None:
            progress(min(1.0, steps_done / planned) if planned else 1.0)

    stage1 = problem
    _lbfgs([orient, transl], lambda: stage1.cost(state, observed.stage1_weight, False, False), config.stage1_iterations, config)
    advance(config.stage1_iterations)
    if config.start_poses or estimated_pose is not None:
        _try_start_poses(problem, state, orient0, observed, estimated_pose)
    # Counted when no frame needed a restart too: the plan, not the time, sets the share.
    advance(config.stage1_iterations * restarts)
    if floor is not None:
        if rescale_to_floor:
            problem = _rescale_to_floor(problem, state, observed)
        # The floor enters once the 2D layout has set the orientation: pulling the feet down
        # onto it from a wrong start orientation would lock that orientation in.
        on_floor = problem
        _lbfgs([orient, transl], lambda: on_floor.cost(state, observed.stage1_weight, False, True), max(1, config.stage1_iterations // 2), config)
        advance(floor_steps)
    final = problem
    params = [orient, transl, state.pose] + ([state.shape_free] if final.fit_shape else [])
    if final.scales_camera:
        params.append(state.log_focal)
    _lbfgs(params, lambda: final.cost(state, observed.weight, True, floor is not None), config.stage2_iterations, config)
    advance(config.stage2_iterations)
    weights = observed.weight
    for _ in range(rounds):
        # Iteratively reweighted: a point the fitted body cannot reach (a wrist on the person
        # beside, a limb the temporal test could not judge) loses its pull on the next round.
        with torch.no_grad():
            uv = final.project(final.keypoints(state)[1], final.focal_scale(state, True))
            weights = observed.weight * residual_weights(uv, observed.uv, observed.size_px, config.reweight_scale)
        round_weights = weights
        _lbfgs(params, lambda: final.cost(state, round_weights, True, floor is not None), config.reweight_iterations, config)
        advance(config.reweight_iterations)
    return final, weights


def _rescale_to_floor(problem: FitProblem, state: FitState, observed: _Observed) -> FitProblem:
    """No roster: the floor says how far the feet are, hence how much larger or smaller the body
    must be than the start shape. Restart the shape at that size (anny: its age-stature curve;
    SMPL-A: alpha), scaling the translations so the image stays, and centre the shape prior there."""
    body, space = problem.body, problem.space
    factor = _floor_scale(problem, state, observed)
    if factor is None:
        return problem
    with torch.no_grad():
        state.shape_free.copy_(space.to_free(space.resized(body, space.to_shape(state.shape_free), factor)))
        start_free = state.shape_free.detach().clone()
        state.transl.mul_(factor)
    return replace(problem, start_free=start_free, sole_offsets=_sole_offsets(body, space.to_shape(state.shape_free.detach())))


def _result(
    problem: FitProblem, state: FitState, observed: _Observed, weights: torch.Tensor, sizes: _SizeSources,
    prior: SubjectPrior | None, estimate: "SizeAgeEstimate | None",
) -> TrackFitResult:
    """The fitted track, with its height's SD from every cue that fixed it."""
    body, space, config, floor, camera = problem.body, problem.space, problem.config, problem.floor, problem.camera
    with torch.no_grad():
        objective = float(problem.cost(state, weights, True, floor is not None))
        pheno, joints = problem.keypoints(state)
        focal_scale = float(problem.focal_scale(state, True))
        error = weighted_error_px(problem.project(joints, focal_scale), observed.detected_uv, observed.detected_weight)
        height = float(body.height(pheno)[0])
        years = space.age_years(pheno.double())
        age_years = float(years) if years is not None else None
    cues: list[ScaleCue] = []
    sds = []
    if sizes.target is not None:
        cues.append(sizes.target[2])
        sds.append(sizes.target[1])
    if floor is not None:
        cues.append(ScaleCue.CAMERA_FLOOR)
        sds.append(_floor_height_sd(joints, observed.uv, observed.weight, camera, floor, height))
    if not cues:
        cues.append(ScaleCue.KEYPOINTS)
        # Reprojection cannot tell size from distance: the estimate's own SD, or the fixed one.
        sds.append(_keypoints_only_height_sd(height, estimate) if (sizes.estimate_prior and estimate is not None) else config.keypoints_only_height_rel_sd * height)
    age_sd = None
    if age_years is not None:
        if prior is not None and prior.age_months is not None:
            age_sd = prior.age_sd_years or config.age_prior_sd_years
        elif sizes.estimated_shape and estimate is not None:
            age_sd = estimate.age_sd_years
    return TrackFitResult(
        phenotype=pheno[0].detach().double().cpu().numpy(),
        height_m=height,
        height_sd_m=combine_sd(*sds),
        cues=cues,
        age_years=age_years,
        global_orient=state.orient.detach().double().cpu().numpy(),
        transl=state.transl.detach().double().cpu().numpy(),
        body_pose=state.pose.detach().double().cpu().numpy(),
        joints3d=joints.double().cpu().numpy(),
        error_px=error.double().cpu().numpy(),
        focal_scale=focal_scale,
        frames=np.arange(observed.batch),
        age_sd_years=age_sd,
        objective=objective,
        joints_observed=(weights > 0).cpu().numpy(),
    )


def _keypoints_only_height_sd(height: float, estimate: "SizeAgeEstimate") -> float:
    """Height SD of a fit that only the estimate sized: the estimate's relative SD, widened by
    how far the fit ended from the estimate's height.

    Reprojection cannot tell size from distance, so where the fit moved the height off the
    estimate (an age start that fitted the proportions better) nothing measured the new size:
    the truth is as likely near the estimate as near the fit. (The fit-accuracy suite does not
    show it: there the fits stay at the estimate, and its adults outside 2 SD are the sitting
    ones, whom the estimate itself reads a third short.)
    """
    rel_sd = estimate.height_sd_m / estimate.height_m
    moved = math.log(height / estimate.height_m)
    return height * math.hypot(rel_sd, moved)


def _floor_height_sd(joints: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor, camera: Camera, floor: Floor, height: float) -> float:
    """Height SD from the floor cue: the spread over frames of the scale that would put each
    frame's observed sole exactly on the floor, the calibration's own error, and the fit's
    (``_FLOOR_MODEL_REL_SD``)."""
    ratios = _floor_depth_ratios(
        joints.double().cpu().numpy(), kp, camera, floor, lambda i: [k for k in SOLE_POINTS if conf[i, k] > 0]
    )
    if len(ratios) < 2:
        return 0.05 * height
    spread = float(np.std(ratios)) / math.sqrt(len(ratios))
    return height * math.sqrt(spread**2 + _CALIBRATION_REL_SD**2 + _FLOOR_MODEL_REL_SD**2)


def fit_sequence(
    body: BodyModel,
    camera: Camera,
    keypoints: np.ndarray,
    config: FitConfig,
    *,
    prior: SubjectPrior | None = None,
    floor: Floor | tuple[np.ndarray, float] | None = None,
    estimate: "SizeAgeEstimate | None" = None,
    progress: Callable[[int], None] | None = None,
) -> Iterator[TrackFitResult]:
    """Fit a whole track, in windows when it is longer than ``window_frames``.

    Yields consecutive pieces whose ``frames`` index the input; each piece is final when
    yielded, so a caller can write it out and memory stays flat in track length. One shape is
    fitted first, on ``shape_frames`` frames spread over the track, and kept for every window.
    Without a scale cue the shape starts where :func:`choose_start` says. ``estimate`` is the
    keypoint estimator's reading of the whole track (its per-frame arrays index ``keypoints``).
    ``progress`` is called with frames newly done: during a window, its share of them as its
    L-BFGS stages finish; the counts sum to ``len(keypoints)`` once the last piece is yielded.
    """
    total = len(keypoints)
    window = config.window_frames
    reported = 0

    def report(done: int) -> None:
        """Frames ``[0, done)`` of the track are done (never counted twice, never past ``total``)."""
        nonlocal reported
        done = min(done, total)
        if progress is not None and done > reported:
            progress(done - reported)
        reported = max(reported, done)

    pose_prior = build_pose_prior(config, body)
    # Screened once over the whole track: the shape's and the age starts' frames are spread over
    # it, and a window's first frames have their neighbours in the window before.
    screened = _screen(keypoints, camera, config)
    start = choose_start(body, camera, keypoints, config, prior=prior, floor=floor, estimate=estimate, pose_prior=pose_prior, screened=screened)
    if window == 0 or total <= window:
        whole = fit_track(
            body, camera, keypoints, config, prior=prior, floor=floor, pose_prior=pose_prior, estimate=estimate, start_shape=start, screened=screened,
            progress=lambda share: report(int(share * total)),
        )  # fmt: skip
        report(total)
        yield whole
        return
    overlap = min(config.window_overlap, window // 2)
    pick = np.unique(np.linspace(0, total - 1, min(config.shape_frames, total)).round().astype(int))
    shape = fit_track(
        body, camera, keypoints[pick], config, prior=prior, floor=floor, pose_prior=pose_prior,
        estimate=estimate.take(pick) if estimate is not None else None, start_shape=start, screened=screened.take(pick),
    )  # fmt: skip
    phenotype = shape.phenotype
    step = window - overlap
    pending: TrackFitResult | None = None  # the previous window's last `overlap` frames, not yet final
    start = 0
    while start < total:
        stop = min(start + window, total)
        chunk = np.asarray(keypoints[start:stop])
        init = None
        if pending is not None:
            # Warm start: the shared frames from the previous window, the rest from its last frame.
            length = stop - start
            init = {
                "mask": np.ones(length, dtype=bool),
                "global_orient": _pad(pending.global_orient, length),
                "transl": _pad(pending.transl, length),
                "body_pose": _pad(pending.body_pose, length),
            }
        last = stop >= total
        # This window makes final the frames up to its own last `overlap` (all, when it is the last).
        keep = stop - start if last else stop - start - overlap
        piece = fit_track(
            body, camera, chunk, config, prior=prior, floor=floor, phenotype=phenotype, init=init, pose_prior=pose_prior,
            estimate=estimate.take(slice(start, stop)) if estimate is not None else None, screened=screened.take(slice(start, stop)),
            progress=lambda share, start=start, keep=keep: report(start + int(share * keep)),
        )  # fmt: skip
        piece = _shift(piece, start)
        piece.height_m, piece.height_sd_m, piece.cues, piece.age_years = shape.height_m, shape.height_sd_m, shape.cues, shape.age_years
        piece.age_sd_years = shape.age_sd_years
        if pending is not None:
            piece = _blend(pending, piece)
        report(start + keep)
        yield _take(piece, slice(0, keep))
        if last:
            return
        pending = _take(piece, slice(keep, len(piece.frames)))
        start += step


def choose_start(
    body: BodyModel,
    camera: Camera,
    keypoints: np.ndarray,
    config: FitConfig,
    *,
    prior: SubjectPrior | None = None,
    floor: Floor | tuple[np.ndarray, float] | None = None,
    estimate: "SizeAgeEstimate | None" = None,
    pose_prior: PosePrior | None = None,
    screened: ScreenedKeypoints | None = None,
) -> np.ndarray | None:
    """(K,) the shape a track's fit starts from when no scale cue fixes it, else None.

    The estimator's start and one start at each of ``age_starts_years`` (the WHO median height of
    that age, those within 3 of the estimate's SDs) are each fitted, briefly, on
    ``age_start_frames`` frames spread over the track; the start whose fit costs least, by robust
    reprojection and priors (the estimate's included), wins. Proportions decide where the
    estimate is unsure: an infant's limbs and head do not fit an adult's shape at any size.
    ``screened`` is the whole track's screening (:func:`fit_sequence` passes it); else it is
    done here.
    """
    # Without an estimate the starts would be compared by reprojection alone, which cannot tell
    # size from distance: on the suite it took infants to adult size (136 % against the fixed
    # start's error), so the fixed start stands then.
    if estimate is None or height_target(prior, config) is not None or floor is not None or not config.age_starts_years:
        return None
    space = shape_space(body)
    starts = [("estimate", space.start_at(body, estimate.age_years, estimate.height_m, estimate.phenotype))]
    for years in config.age_starts_years:
        height = height_for_age(years * 12)[0]
        # A start more than 3 SD from the estimate's height would lose to its prior anyway.
        if abs(math.log(height / estimate.height_m)) <= 3 * estimate.height_sd_m / estimate.height_m:
            starts.append((f"{years:g} years", space.start_at(body, years, height)))
    total = len(keypoints)
    pick = np.unique(np.linspace(0, total - 1, min(config.age_start_frames, total)).round().astype(int))
    sub = estimate.take(pick) if estimate is not None else None
    screened = (screened if screened is not None else _screen(keypoints, camera, config)).take(pick)
    # A comparison, not the fit: fewer iterations, and the estimate's pose the only restart.
    # No reweighting either: each start would weigh the keypoints its own way, and the costs
    # compare only on the same weights.
    trial_config = config.model_copy(
        update={"stage1_iterations": min(config.stage1_iterations, 15), "stage2_iterations": min(config.stage2_iterations, 25), "start_poses": (), "reweight_rounds": 0}
    )
    costs = []
    for name, shape in starts:
        trial = fit_track(
            body, camera, keypoints[pick], trial_config, prior=prior, pose_prior=pose_prior, estimate=sub,
            start_shape=shape[0].detach().cpu().numpy(), screened=screened,
        )  # fmt: skip
        costs.append(trial.objective)
        logger.debug("shape start %s: cost %.4g, height %.2f m", name, trial.objective, trial.height_m)
    best = int(np.nanargmin(costs))
    return starts[best][1][0].detach().cpu().numpy()


def _pad(values: np.ndarray, length: int) -> np.ndarray:
    """Extend (n, ...) values to (length, ...) by repeating the last row."""
    if len(values) >= length:
        return values[:length]
    return np.concatenate([values, np.repeat(values[-1:], length - len(values), axis=0)])


def _shift(piece: TrackFitResult, offset: int) -> TrackFitResult:
    piece.frames = piece.frames + offset
    return piece


def _take(piece: TrackFitResult, index: slice) -> TrackFitResult:
    return TrackFitResult(
        phenotype=piece.phenotype, height_m=piece.height_m, height_sd_m=piece.height_sd_m, cues=piece.cues,
        age_years=piece.age_years, global_orient=piece.global_orient[index], transl=piece.transl[index],
        body_pose=piece.body_pose[index], joints3d=piece.joints3d[index], error_px=piece.error_px[index],
        focal_scale=piece.focal_scale, frames=piece.frames[index], age_sd_years=piece.age_sd_years, objective=piece.objective,
        joints_observed=piece.joints_observed[index] if piece.joints_observed is not None else None,
    )


def _blend(previous: TrackFitResult, current: TrackFitResult) -> TrackFitResult:
    """Cross-fade the shared frames of two windows linearly, previous to current."""
    n = len(previous.frames)
    assert np.array_equal(previous.frames, current.frames[:n])
    w = ((np.arange(n) + 1) / (n + 1))[:, None]
    out = _take(current, slice(0, len(current.frames)))
    for name in ("global_orient", "transl", "joints3d", "body_pose", "error_px"):
        a, b = getattr(previous, name), getattr(current, name)[:n]
        shape = (n,) + (1,) * (a.ndim - 1)
        mixed = a * (1 - w.reshape(shape)) + b * w.reshape(shape)
        merged = getattr(out, name).copy()
        merged[:n] = mixed
        setattr(out, name, merged)
    if previous.joints_observed is not None and out.joints_observed is not None:
        # A blended frame leans on both fits: a point either of them used was observed.
        observed = out.joints_observed.copy()
        observed[:n] |= previous.joints_observed
        out.joints_observed = observed
    return out
