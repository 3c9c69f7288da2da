"""AionHMR-a on one track: two-stage L-BFGS of a body model to 2D keypoints, with scale cues.

Stage 1 optimises each frame's global orientation and translation from the torso, head and
ankles, starting upright at the yaw the torso's 2D width implies (or face down where the torso
lies horizontal) in a relaxed neutral pose; frames that pose explains badly restart from seated,
all-fours and arms-raised poses and keep the best (:func:`_try_start_poses`). Stage 2 adds the
per-bone rotations, one shape shared by every frame of the track and, optionally, a camera
scale. The shape starts at a child: SMPL-A's alpha at 1, as the paper
initialises it, or anny at ``init_age_years``. Keypoints alone leave size and distance traded
off against each other; the scale cues of :mod:`anonymizer.fit.cues` fix that.

The optimiser is the same for every body model; what depends on the model's shape parameters
is in :mod:`anonymizer.fit.shape`, and the pose prior is pluggable (:mod:`anonymizer.fit.priors`).

Long tracks are fitted in windows (:func:`fit_sequence`): the shape first, on frames spread over
the whole track, then the poses window by window, each warm-started from the last and blended
over their overlap so no jump appears at a border.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterator

import numpy as np
import torch

from anonymizer.body.interface import BodyModel
from anonymizer.body.kernels import rotmat_to_rotvec, rotvec_to_rotmat
from anonymizer.core.records import Camera
from anonymizer.fit.body import build_pose_prior
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import ScaleCue, SubjectPrior, combine_sd
from anonymizer.fit.losses import bisquare, geman_mcclure, project, smoothness, weighted_error_px
from anonymizer.fit.priors import PosePrior, neutral_pose, start_pose
from anonymizer.fit.growth import height_for_age
from anonymizer.fit.shape import ShapeSpace, height_target, initial_phenotype, shape_space

if TYPE_CHECKING:
    from anonymizer.estimate.model import SizeAgeEstimate

logger = logging.getLogger(__name__)

_L_SHOULDER, _R_SHOULDER, _L_HIP, _R_HIP = 5, 6, 11, 12
_STAGE1_POINTS = (0, 5, 6, 11, 12, 15, 16)  # nose, shoulders, hips, ankles
_SOLE_POINTS = (17, 18, 19, 20, 21, 22)  # toes and heels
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


def _smooth_term(joints: torch.Tensor, config: FitConfig) -> torch.Tensor:
    if config.smooth_term == "acceleration":
        return smoothness(joints, 2)
    if config.smooth_term == "relative_velocity":
        # The body may translate freely (a walker covers ground); turning and bending still cost.
        return smoothness(joints - joints.mean(1, keepdim=True), 1)
    return smoothness(joints, 1)


def _robust(residual_sq: torch.Tensor, config: FitConfig) -> torch.Tensor:
    if config.robust_loss == "bisquare":
        return bisquare(residual_sq, config.robust_sigma_px, config.bisquare_c)
    return geman_mcclure(residual_sq, config.robust_sigma_px)


__all__ = ["TrackFitResult", "choose_start", "default_camera", "fit_sequence", "fit_track", "floor_point", "floor_terms", "initial_phenotype"]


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
        return body(pheno, orient, zeros, pose)["keypoints"]


def _initial_translation(
    body: BodyModel, pheno: torch.Tensor, orient: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor, camera: Camera,
    floor: tuple[np.ndarray, float] | None,
) -> torch.Tensor:
    """(T, 3) start translations.

    With a floor: the feet's pixels cast onto the floor give their 3D position. Without: depth
    from the torso's pixel size, x/y from its centre.
    """
    joints = _rest_points(body, pheno, orient)  # (T, 23, 3)
    out = torch.zeros(kp.shape[0], 3, dtype=body.dtype)
    for i in range(kp.shape[0]):
        c = conf[i]
        sole = [k for k in _SOLE_POINTS + (15, 16) if c[k] > 0]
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
    body: BodyModel, pheno: torch.Tensor, orient: torch.Tensor, transl: torch.Tensor, pose: torch.Tensor,
    orient0: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor, stage1_conf: torch.Tensor, camera: Camera, config: FitConfig,
    estimated: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> None:
    """Restart stage 1 from the other start poses on the frames the neutral pose explains badly;
    keep, per frame, whichever start fits all keypoints best (``orient``, ``transl`` and ``pose``
    are updated in place).

    From the neutral pose, L-BFGS meets a seated or crawling child's legs by tilting the whole
    body, a local minimum that stage 2 does not leave. Only frames whose misfit is above
    ``start_pose_misfit`` pay for the extra restarts, so standing and walking fits cost what
    they did; a warm-started frame (a window after the first) restarts only when its warm start
    fits badly, say where the child sat down, and keeps the warm start unless a restart fits better.
    ``estimated`` ((T, 3) orientations, (T, NB, 3) poses) is the keypoint estimator's reading of
    each frame, tried as one more start: it has seen lying, kneeling and squatting bodies that
    the fixed start poses do not cover.
    """
    with torch.no_grad():
        joints = body(pheno, orient, transl, pose)["keypoints"]
        best = _misfit(project(joints, camera.fx, camera.fy, camera.cx, camera.cy), kp, conf)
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
            uv = project(body(pheno, trial_orient, trial_transl, trial_pose)["keypoints"], camera.fx, camera.fy, camera.cx, camera.cy)
            residual_sq = ((uv - kp[rows]) ** 2).sum(-1)
            return config.weight_data * (stage1_conf[rows] * _robust(residual_sq, config)).sum() / len(rows)

        _lbfgs([trial_orient, trial_transl], closure, config.stage1_iterations, config)
        with torch.no_grad():
            uv = project(body(pheno, trial_orient, trial_transl, trial_pose)["keypoints"], camera.fx, camera.fy, camera.cx, camera.cy)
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
        rest = body(shape, body.camera_facing_orient(1).to(body.dtype), torch.zeros(1, 3, dtype=body.dtype), torch.zeros(1, n_bones, 3, dtype=body.dtype), vertices=True)
        lowest = rest["vertices"][0, :, 1].max()  # y points down in the camera frame
        return (lowest - rest["keypoints"][0, list(_SOLE_POINTS), 1]).clamp(min=0.0).detach()


def floor_point(pixel: np.ndarray, camera: Camera, floor) -> np.ndarray | None:
    """(3,) camera-frame point where the ray through ``pixel`` (x, y) meets the floor, or None
    when the ray does not go down to it. ``floor`` is (n, d): height above it = n . x + d."""
    n = np.asarray(floor[0], dtype=np.float64)
    ray = np.array([(float(pixel[0]) - camera.cx) / camera.fx, (float(pixel[1]) - camera.cy) / camera.fy, 1.0])
    denom = float(n @ ray)
    if denom >= -1e-6:  # n points up: a ray reaching the floor goes against it
        return None
    return ray * (-float(floor[1]) / denom)


def _floor_scale(body: BodyModel, orient, transl, pose, shape, kp, conf, camera: Camera, floor) -> float | None:
    """How much farther (>1) or nearer the body's lowest sole point is than the floor under its
    pixel: the median over frames of (depth where that pixel's ray meets the floor) / (fitted
    depth of that point). None when no frame shows a sole point over the floor."""
    with torch.no_grad():
        joints = body(shape, orient, transl, pose)["keypoints"].double().cpu().numpy()

    def lowest_foot_point(i: int) -> list[int]:
        visible = [k for k in _SOLE_POINTS + (15, 16) if conf[i, k] > 0]
        return [max(visible, key=lambda k: float(kp[i, k, 1]))] if visible else []  # lowest in the image

    ratios = _floor_depth_ratios(joints, kp, camera, floor, lowest_foot_point)
    return float(np.median(ratios)) if ratios else None


def _floor_depth_ratios(joints: np.ndarray, kp: torch.Tensor, camera: Camera, floor, points_of_frame) -> list[float]:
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


def floor_terms(heights: torch.Tensor, sole_offsets: torch.Tensor, config: FitConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The floor's contact and penetration costs (unweighted, summed over frames) of (T, 23)
    keypoint heights above the floor in metres, given each sole point's height at rest.

    Contact: each sole point's height above where it would touch the floor; the lowest of them,
    softly, is on it. A softmin-weighted mean rather than a soft minimum, which lies below every
    value (by 0.01 ln 6 m with both feet flat) and so lifts the feet. Penetration: keypoints lie
    inside the body, so none may go below the floor, per centimetre squared; a margin above the
    floor (half a sole point's rest height, once used) also caught a walker's toes rolling off
    the floor and tilted the legs away from it.
    """
    clearance = heights[:, list(_SOLE_POINTS)] - sole_offsets
    lowest_sole = (torch.softmax(-clearance / 0.01, dim=-1) * clearance).sum(-1)
    contact = geman_mcclure((lowest_sole / config.floor_contact_scale_m) ** 2, 1.0)
    below = torch.relu(-heights) / 0.01
    return contact.sum(), (below ** 2).sum()


def fit_track(
    body: BodyModel,
    camera: Camera,
    keypoints: np.ndarray,
    config: FitConfig,
    *,
    prior: SubjectPrior | None = None,
    floor: tuple[np.ndarray, float] | None = None,
    phenotype: np.ndarray | None = None,
    init: dict[str, np.ndarray] | None = None,
    pose_prior: PosePrior | None = None,
    estimate: "SizeAgeEstimate | None" = None,
    start_shape: np.ndarray | None = None,
) -> TrackFitResult:
    """Fit one track (or one window of it).

    Args:
        body: the body model.
        camera: pinhole intrinsics (a calibrated camera's when ``floor`` is given).
        keypoints: (T, 23, 3) observed (x px, y px, confidence) per frame, in time order.
        config: fit settings.
        prior: the roster's age, sex and height of this subject, if known.
        floor: (n, d) of the floor in the camera frame (height above it = n . x + d), if known.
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
    """
    dtype = body.dtype
    kp_all = torch.as_tensor(np.asarray(keypoints), dtype=dtype, device=body.device)
    kp = kp_all[..., :2]
    conf = kp_all[..., 2] * (kp_all[..., 2] >= config.min_keypoint_confidence)
    batch = kp.shape[0]
    fit_shape = phenotype is None
    space = shape_space(body)
    pose_prior = pose_prior if pose_prior is not None else build_pose_prior(config, body)

    target = height_target(prior, config)
    # The estimate stands in for a roster: it sets the start and, where the floor does not fix
    # the size, a prior as wide as its own uncertainty.
    estimated_shape = estimate is not None and target is None
    use_estimate_prior = estimated_shape and floor is None
    if not fit_shape:
        start_pheno = torch.as_tensor(phenotype[None], dtype=dtype)
    elif start_shape is not None:
        start_pheno = torch.as_tensor(np.asarray(start_shape)[None], dtype=dtype, device=body.device)
    elif estimated_shape:
        start_pheno = space.start_at(body, estimate.age_years, estimate.height_m, estimate.phenotype)
    else:
        start_pheno = space.start(body, prior, config)
    # The free shape parameters L-BFGS moves (anny: logits of its phenotype; SMPL-A: betas, alpha).
    pheno_logit = space.to_free(start_pheno).clone().requires_grad_(fit_shape)
    start_logit = pheno_logit.detach().clone()

    orient0 = _facing_orientation(body, space, start_pheno, kp, conf)
    transl0 = _initial_translation(body, start_pheno, orient0, kp, conf, camera, floor)
    pose0 = neutral_pose(body.pose_bones, dtype, body.device).expand(batch, -1, -1).clone()
    if init is not None:
        mask = torch.as_tensor(init["mask"], dtype=torch.bool)
        orient0[mask] = torch.as_tensor(init["global_orient"], dtype=dtype)[mask]
        transl0[mask] = torch.as_tensor(init["transl"], dtype=dtype)[mask]
        pose0[mask] = torch.as_tensor(init["body_pose"], dtype=dtype)[mask]
    orient = orient0.clone().requires_grad_(True)
    transl = transl0.clone().requires_grad_(True)
    pose = pose0.clone().requires_grad_(True)
    log_focal = torch.zeros(1, dtype=dtype, requires_grad=True)

    stage1_conf = torch.zeros_like(conf)
    stage1_conf[:, list(_STAGE1_POINTS)] = conf[:, list(_STAGE1_POINTS)]
    cues: list[ScaleCue] = []
    if target is not None:
        cues.append(target[2])
    if floor is not None:
        cues.append(ScaleCue.CAMERA_FLOOR)
        floor_n = torch.as_tensor(floor[0], dtype=dtype)
        floor_d = float(floor[1])
        sole_offsets = _sole_offsets(body, start_pheno)

    def loss_fn(weights: torch.Tensor, stage2: bool, with_floor: bool) -> torch.Tensor:
        # Stage 1 moves no shape: a detached one lets the body model reuse its rest model.
        pheno = space.to_shape(pheno_logit if stage2 else pheno_logit.detach())
        joints = body(pheno, orient, transl, pose)["keypoints"]
        scale = torch.exp(log_focal) if (stage2 and config.optimise_camera_scale and floor is None) else 1.0
        uv = project(joints, camera.fx * scale, camera.fy * scale, camera.cx, camera.cy)
        residual_sq = ((uv - kp) ** 2).sum(-1)
        w_smooth = config.weight_smooth_stage2 if (stage2 and config.weight_smooth_stage2 is not None) else config.weight_smooth
        total = config.weight_data * (weights * _robust(residual_sq, config)).sum() + w_smooth * _smooth_term(joints, config)
        if with_floor:
            contact, below = floor_terms(joints @ floor_n + floor_d, sole_offsets, config)
            total = total + config.weight_floor_contact * contact + config.weight_floor_penetration * below
        if stage2:
            for term in pose_prior.terms(pose):
                total = total + term
            if fit_shape:
                total = total + config.weight_shape * batch * ((pheno_logit - start_logit) ** 2).sum() / 10
                years = space.age_years(pheno) if (prior is not None and prior.age_months is not None) else None
                if years is not None:
                    age_sd = prior.age_sd_years or config.age_prior_sd_years
                    total = total + batch * config.weight_age_prior * ((years - prior.age_months / 12) / age_sd) ** 2
                if target is not None:
                    height = body.height(pheno)[0]
                    total = total + batch * config.weight_height_prior * ((height - target[0]) / target[1]) ** 2
                if use_estimate_prior:
                    height = body.height(pheno)[0]
                    total = total + batch * config.weight_height_prior * ((height - estimate.height_m) / estimate.height_sd_m) ** 2
                    years = space.age_years(pheno)
                    if years is not None:
                        total = total + batch * config.weight_age_prior * ((years - estimate.age_years) / max(estimate.age_sd_years, 0.05)) ** 2
        return total / batch

    _lbfgs([orient, transl], lambda: loss_fn(stage1_conf, False, False), config.stage1_iterations, config)
    estimated_pose = None
    if estimate is not None and body.name == "anny" and estimate.body_pose.shape[0] == batch:
        estimated_pose = (
            torch.as_tensor(estimate.global_orient, dtype=dtype, device=body.device),
            torch.as_tensor(estimate.body_pose, dtype=dtype, device=body.device),
        )
    if config.start_poses or estimated_pose is not None:
        _try_start_poses(body, space.to_shape(pheno_logit.detach()), orient, transl, pose, orient0, kp, conf, stage1_conf, camera, config, estimated_pose)
    if floor is not None:
        if fit_shape and (prior is None or (prior.age_months is None and prior.height_m is None)):
            # No roster: the floor says how far the feet are, hence how much larger or smaller
            # the body must be than the start shape. Restart the shape at that size (anny: its
            # age-stature curve; SMPL-A: alpha), scaling the translations so the image stays.
            with torch.no_grad():
                current = space.to_shape(pheno_logit.detach())
            factor = _floor_scale(body, orient.detach(), transl.detach(), pose.detach(), current, kp, conf, camera, floor)
            if factor is not None:
                with torch.no_grad():
                    pheno_logit.copy_(space.to_free(space.resized(body, space.to_shape(pheno_logit), factor)))
                    start_logit.copy_(pheno_logit)
                    transl.mul_(factor)
                sole_offsets = _sole_offsets(body, space.to_shape(pheno_logit.detach()))
        # The floor enters once the 2D layout has set the orientation: pulling the feet down
        # onto it from a wrong start orientation would lock that orientation in.
        _lbfgs([orient, transl], lambda: loss_fn(stage1_conf, False, True), max(1, config.stage1_iterations // 2), config)
    params = [orient, transl, pose] + ([pheno_logit] if fit_shape else [])
    if config.optimise_camera_scale and floor is None:
        params.append(log_focal)
    _lbfgs(params, lambda: loss_fn(conf, True, floor is not None), config.stage2_iterations, config)

    with torch.no_grad():
        objective = float(loss_fn(conf, True, floor is not None))
        pheno = space.to_shape(pheno_logit)
        joints = body(pheno, orient, transl, pose)["keypoints"]
        focal_scale = float(torch.exp(log_focal)) if (config.optimise_camera_scale and floor is None) else 1.0
        error = weighted_error_px(project(joints, camera.fx * focal_scale, camera.fy * focal_scale, camera.cx, camera.cy), kp, conf)
        height = float(body.height(pheno)[0])
        years = space.age_years(pheno.double())
        age_years = float(years) if years is not None else None
    sds = []
    if target is not None:
        sds.append(target[1])
    if floor is not None:
        sds.append(_floor_height_sd(joints, kp, conf, camera, floor, height))
    if not cues:
        cues.append(ScaleCue.KEYPOINTS)
        # Reprojection cannot tell size from distance: the estimate's own SD, or the fixed one.
        sds.append(estimate.height_sd_m if use_estimate_prior else config.keypoints_only_height_rel_sd * height)
    age_sd = None
    if age_years is not None:
        if prior is not None and prior.age_months is not None:
            age_sd = prior.age_sd_years or config.age_prior_sd_years
        elif estimated_shape:
            age_sd = estimate.age_sd_years
    return TrackFitResult(
        phenotype=pheno[0].detach().double().cpu().numpy(),
        height_m=height,
        height_sd_m=combine_sd(*sds),
        cues=cues,
        age_years=age_years,
        global_orient=orient.detach().double().cpu().numpy(),
        transl=transl.detach().double().cpu().numpy(),
        body_pose=pose.detach().double().cpu().numpy(),
        joints3d=joints.double().cpu().numpy(),
        error_px=error.double().cpu().numpy(),
        focal_scale=focal_scale,
        frames=np.arange(batch),
        age_sd_years=age_sd,
        objective=objective,
    )


def _floor_height_sd(joints: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor, camera: Camera, floor, height: float) -> float:
    """Height SD from the floor cue: the spread over frames of the scale that would put each
    frame's observed sole exactly on the floor, the calibration's own error, and the fit's
    (``_FLOOR_MODEL_REL_SD``)."""
    ratios = _floor_depth_ratios(
        joints.double().cpu().numpy(), kp, camera, floor, lambda i: [k for k in _SOLE_POINTS if conf[i, k] > 0]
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
    floor: tuple[np.ndarray, float] | None = None,
    estimate: "SizeAgeEstimate | None" = None,
) -> Iterator[TrackFitResult]:
    """Fit a whole track, in windows when it is longer than ``window_frames``.

    Yields consecutive pieces whose ``frames`` index the input; each piece is final when
    yielded, so a caller can write it out and memory stays flat in track length. One shape is
    fitted first, on ``shape_frames`` frames spread over the track, and kept for every window.
    Without a scale cue the shape starts where :func:`choose_start` says. ``estimate`` is the
    keypoint estimator's reading of the whole track (its per-frame arrays index ``keypoints``).
    """
    total = len(keypoints)
    window = config.window_frames
    pose_prior = build_pose_prior(config, body)
    start = choose_start(body, camera, keypoints, config, prior=prior, floor=floor, estimate=estimate, pose_prior=pose_prior)
    if window == 0 or total <= window:
        yield fit_track(body, camera, keypoints, config, prior=prior, floor=floor, pose_prior=pose_prior, estimate=estimate, start_shape=start)
        return
    overlap = min(config.window_overlap, window // 2)
    pick = np.unique(np.linspace(0, total - 1, min(config.shape_frames, total)).round().astype(int))
    shape = fit_track(
        body, camera, keypoints[pick], config, prior=prior, floor=floor, pose_prior=pose_prior,
        estimate=estimate.take(pick) if estimate is not None else None, start_shape=start,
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
        piece = fit_track(
            body, camera, chunk, config, prior=prior, floor=floor, phenotype=phenotype, init=init, pose_prior=pose_prior,
            estimate=estimate.take(slice(start, stop)) if estimate is not None else None,
        )  # fmt: skip
        piece = _shift(piece, start)
        piece.height_m, piece.height_sd_m, piece.cues, piece.age_years = shape.height_m, shape.height_sd_m, shape.cues, shape.age_years
        piece.age_sd_years = shape.age_sd_years
        if pending is not None:
            piece = _blend(pending, piece)
        last = stop >= total
        keep = len(piece.frames) if last else len(piece.frames) - overlap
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
    floor: tuple[np.ndarray, float] | None = None,
    estimate: "SizeAgeEstimate | None" = None,
    pose_prior: PosePrior | None = None,
) -> np.ndarray | None:
    """(K,) the shape a track's fit starts from when no scale cue fixes it, else None.

    The estimator's start and one start at each of ``age_starts_years`` (the WHO median height of
    that age, those within 3 of the estimate's SDs) are each fitted, briefly, on
    ``age_start_frames`` frames spread over the track; the start whose fit costs least, by robust
    reprojection and priors (the estimate's included), wins. Proportions decide where the
    estimate is unsure: an infant's limbs and head do not fit an adult's shape at any size.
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
    # A comparison, not the fit: fewer iterations, and the estimate's pose the only restart.
    trial_config = config.model_copy(
        update={"stage1_iterations": min(config.stage1_iterations, 15), "stage2_iterations": min(config.stage2_iterations, 25), "start_poses": ()}
    )
    costs = []
    for name, shape in starts:
        trial = fit_track(
            body, camera, keypoints[pick], trial_config, prior=prior, pose_prior=pose_prior, estimate=sub,
            start_shape=shape[0].detach().cpu().numpy(),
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
    return out
