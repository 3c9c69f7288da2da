"""AionHMR-a on one track: two-stage L-BFGS of a body model to 2D keypoints.

Stage 1 optimises each frame's global orientation and translation from the torso keypoints;
stage 2 adds the per-bone rotations and one phenotype shared by every frame of the track. The
phenotype starts at a child (``init_age_years``), as the paper initialises SMPL-A's alpha at the
child end. Keypoints alone leave size and distance traded off against each other: the fitted
height follows the start age, which a later issue fixes with scale cues.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from anonymizer.body.anny_model import PHENOTYPE_LABELS, AnnyBody, years_to_age_param
from anonymizer.core.records import Camera
from anonymizer.fit.config import FitConfig
from anonymizer.fit.losses import project, reprojection_loss, smoothness, weighted_error_px

logger = logging.getLogger(__name__)

_TORSO = (5, 6, 11, 12)  # shoulders and hips
_L_SHOULDER, _R_SHOULDER, _L_HIP, _R_HIP = 5, 6, 11, 12
_PHENO_EPS = 1e-3


def default_camera(width: int, height: int, config: FitConfig) -> Camera:
    """Pinhole camera from the configured focal length, else from the field of view."""
    f = config.focal_length_px or (width / 2) / math.tan(math.radians(config.fov_deg) / 2)
    return Camera(fx=f, fy=f, cx=width / 2, cy=height / 2, width=width, height=height)


@dataclass
class TrackFitResult:
    """Fitted parameters of one track over its observed frames (numpy, float64)."""

    phenotype: np.ndarray  # (6,) in PHENOTYPE_LABELS order
    height_m: float
    age_years: float
    global_orient: np.ndarray  # (T, 3) axis-angle
    transl: np.ndarray  # (T, 3) metres
    body_pose: np.ndarray  # (T, NB, 3) axis-angle
    joints3d: np.ndarray  # (T, 23, 3) metres, camera frame
    error_px: np.ndarray  # (T,)


def _logit(p: torch.Tensor) -> torch.Tensor:
    p = p.clamp(_PHENO_EPS, 1 - _PHENO_EPS)
    return torch.log(p / (1 - p))


def _initial_translation(
    body: AnnyBody, phenotype: torch.Tensor, orient: torch.Tensor, kp: torch.Tensor, conf: torch.Tensor, camera: Camera
) -> torch.Tensor:
    """(T, 3) start translations: depth from the torso's pixel size, x/y from its centre."""
    batch = kp.shape[0]
    with torch.no_grad():
        rest = body(phenotype, orient[:1], torch.zeros(1, 3, dtype=body.dtype), torch.zeros(1, len(body.pose_bones), 3, dtype=body.dtype))
        joints = rest["keypoints"][0]
        shoulders = (joints[_L_SHOULDER] + joints[_R_SHOULDER]) / 2
        hips = (joints[_L_HIP] + joints[_R_HIP]) / 2
        torso_m = float((shoulders - hips).norm())
        torso_offset = (shoulders + hips) / 2  # body-frame point the torso centre sits at
    t = torch.zeros(batch, 3, dtype=body.dtype)
    for i in range(batch):
        c = conf[i]
        ok_sh = c[_L_SHOULDER] > 0 and c[_R_SHOULDER] > 0
        ok_hip = c[_L_HIP] > 0 and c[_R_HIP] > 0
        if ok_sh and ok_hip:
            sh = (kp[i, _L_SHOULDER] + kp[i, _R_SHOULDER]) / 2
            hp = (kp[i, _L_HIP] + kp[i, _R_HIP]) / 2
            torso_px = float((sh - hp).norm())
            centre = (sh + hp) / 2
        else:
            visible = kp[i][c > 0]
            if len(visible) < 2:
                torso_px, centre = camera.height / 4, torch.tensor([camera.cx, camera.cy], dtype=body.dtype)
            else:
                span = visible.max(0).values - visible.min(0).values
                torso_px = float(span[1]) / 3
                centre = visible.mean(0)
        depth = camera.fy * torso_m / max(torso_px, 1.0)
        t[i, 0] = (float(centre[0]) - camera.cx) * depth / camera.fx
        t[i, 1] = (float(centre[1]) - camera.cy) * depth / camera.fy
        t[i, 2] = depth
    return t - torso_offset[None]


def _facing_orientation(body: AnnyBody, kp: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    """(T, 3) upright start orientations, turned away from the camera where the image says so.

    Facing the camera, a person's left shoulder and hip appear right of their right ones.
    """
    from anonymizer.body.kernels import rotmat_to_rotvec, rotvec_to_rotmat

    batch = kp.shape[0]
    facing = rotvec_to_rotmat(body.camera_facing_orient(1).to(body.dtype))[0]
    turn = rotvec_to_rotmat(torch.tensor([0.0, math.pi, 0.0], dtype=body.dtype))
    away = turn @ facing
    out = []
    for i in range(batch):
        lr = 0.0
        for left, right in ((_L_SHOULDER, _R_SHOULDER), (_L_HIP, _R_HIP)):
            if conf[i, left] > 0 and conf[i, right] > 0:
                lr += float(kp[i, left, 0] - kp[i, right, 0])
        out.append(away if lr < 0 else facing)
    return rotmat_to_rotvec(torch.stack(out))


def _lbfgs(params: list[torch.Tensor], closure, iterations: int, config: FitConfig) -> None:
    if iterations <= 0:
        return
    optimizer = torch.optim.LBFGS(
        params,
        lr=config.lbfgs_lr,
        max_iter=iterations,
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

    optimizer.step(step)


def fit_track(
    body: AnnyBody, camera: Camera, keypoints: np.ndarray, config: FitConfig
) -> TrackFitResult:
    """Fit one track.

    Args:
        body: the body model.
        camera: pinhole intrinsics.
        keypoints: (T, 23, 3) observed (x px, y px, confidence) per frame, frames in time order.
        config: fit settings.
    """
    dtype = body.dtype
    kp_all = torch.as_tensor(keypoints, dtype=dtype, device=body.device)
    kp = kp_all[..., :2]
    conf = kp_all[..., 2] * (kp_all[..., 2] >= config.min_keypoint_confidence)
    batch = kp.shape[0]
    n_bones = len(body.pose_bones)
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy

    init_pheno = torch.full((1, len(PHENOTYPE_LABELS)), 0.5, dtype=dtype)
    init_pheno[0, PHENOTYPE_LABELS.index("age")] = years_to_age_param(torch.tensor(config.init_age_years, dtype=torch.float64)).item()
    pheno_logit = _logit(init_pheno).clone().requires_grad_(True)
    init_logit = pheno_logit.detach().clone()

    orient = _facing_orientation(body, kp, conf).clone().requires_grad_(True)
    transl = _initial_translation(body, init_pheno, orient.detach(), kp, conf, camera).clone().requires_grad_(True)
    pose = torch.zeros(batch, n_bones, 3, dtype=dtype, requires_grad=True)
    torso_conf = torch.zeros_like(conf)
    torso_conf[:, list(_TORSO)] = conf[:, list(_TORSO)]
    # Stage 1 also keeps the head and ankles: they fix the body's vertical extent and depth.
    torso_conf[:, [0, 15, 16]] = conf[:, [0, 15, 16]]

    def loss_fn(weights: torch.Tensor, with_priors: bool) -> torch.Tensor:
        pheno = torch.sigmoid(pheno_logit)
        joints = body(pheno, orient, transl, pose)["keypoints"]
        data = reprojection_loss(project(joints, fx, fy, cx, cy), kp, weights, config.robust_sigma_px).sum()
        total = config.weight_data * data + config.weight_smooth * smoothness(joints)
        if with_priors:
            total = total + config.weight_pose * (pose ** 2).sum() + config.weight_shape * batch * ((pheno_logit - init_logit) ** 2).sum() / 10
        return total / batch

    _lbfgs([orient, transl], lambda: loss_fn(torso_conf, False), config.stage1_iterations, config)
    _lbfgs([orient, transl, pose, pheno_logit], lambda: loss_fn(conf, True), config.stage2_iterations, config)

    with torch.no_grad():
        pheno = torch.sigmoid(pheno_logit)
        joints = body(pheno, orient, transl, pose)["keypoints"]
        error = weighted_error_px(project(joints, fx, fy, cx, cy), kp, conf)
        height = float(body.height(pheno)[0])
        from anonymizer.body.anny_model import age_param_to_years

        age_years = float(age_param_to_years(pheno[0, PHENOTYPE_LABELS.index("age")].double()))
    return TrackFitResult(
        phenotype=pheno[0].double().numpy(),
        height_m=height,
        age_years=age_years,
        global_orient=orient.detach().double().numpy(),
        transl=transl.detach().double().numpy(),
        body_pose=pose.detach().double().numpy(),
        joints3d=joints.double().numpy(),
        error_px=error.double().numpy(),
    )
