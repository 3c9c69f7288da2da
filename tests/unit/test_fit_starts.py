"""Where the fit starts and what it is pulled towards: the yaw read off the 2D torso, the
restarts from seated, all-fours and arms-raised poses, the neutral pose of the L2 prior, and a
smoothness term that lets the body travel."""

from __future__ import annotations

import math

import pytest
import torch

from anonymizer.body.anny_model import POSE_BONES, AnnyBody, years_to_age_param
from anonymizer.body.kernels import rotvec_to_rotmat
from anonymizer.fit.aionhmr import _facing_orientation, default_camera, fit_track
from anonymizer.fit.config import FitConfig
from anonymizer.fit.losses import project, smoothness
from anonymizer.fit.priors import L2LimitsPrior, neutral_pose, start_pose
from anonymizer.fit.shape import shape_space
from anonymizer.metrics.pose import pa_mpjpe_mm
from fit_scenes import turned


@pytest.fixture(scope="module")
def body():
    return AnnyBody()


def _observe(body, camera, pheno, orient, transl, pose, noise_px: float = 0.5):
    with torch.no_grad():
        joints = body.pose(pheno, orient, transl, pose).keypoints
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv + noise_px * torch.randn_like(uv), torch.full((len(uv), 23, 1), 0.9)], dim=-1)
    return observed, joints


def _yaw_of(body, rotvec: torch.Tensor) -> float:
    facing = rotvec_to_rotmat(body.camera_facing_orient(1))[0].double()
    m = rotvec_to_rotmat(rotvec[None].double())[0] @ facing.T
    return math.atan2(float(m[0, 2]), float(m[2, 2]))


@pytest.mark.parametrize("yaw_deg", [0.0, -60.0, 50.0, 150.0])
def test_start_yaw_follows_the_torsos_2d_width(body, yaw_deg):
    config = FitConfig()
    camera = default_camera(640, 480, config)
    pheno = shape_space(body).start(body, None, config)
    orient = turned(body, math.radians(yaw_deg), 1)
    pose = neutral_pose(POSE_BONES)[None]
    observed, _ = _observe(body, camera, pheno, orient, torch.tensor([[0.0, 0.2, 3.0]]), pose, noise_px=0.0)
    start = _facing_orientation(body, shape_space(body), pheno, observed[..., :2], observed[..., 2])
    error = math.degrees(_yaw_of(body, start[0]) - math.radians(yaw_deg))
    assert abs((error + 180) % 360 - 180) < 15.0


def test_seated_child_is_fitted_from_a_seated_start(body):
    """A child sitting on the floor, legs forward, seen three-quarters: from the neutral pose
    alone L-BFGS tilts the whole body back instead of bending the hips; the seated start finds it."""
    torch.manual_seed(0)
    config = FitConfig()
    camera = default_camera(640, 480, config)
    frames = 3
    pheno = torch.tensor([[0.5, float(years_to_age_param(torch.tensor(1.5))), 0.5, 0.5, 0.5, 0.5]])
    orient = turned(body, -0.6, frames)
    transl = torch.tensor([[0.0, 0.4, 2.2]]).repeat(frames, 1)
    pose = neutral_pose(POSE_BONES).repeat(frames, 1, 1)
    for side in ("L", "R"):
        pose[:, POSE_BONES.index(f"upperleg01.{side}"), 0] = -1.55
        pose[:, POSE_BONES.index(f"lowerleg01.{side}"), 0] = torch.linspace(0.05, 0.25, frames)
    observed, joints = _observe(body, camera, pheno, orient, transl, pose)
    seated = fit_track(body, camera, observed.numpy(), config)
    one_start = fit_track(body, camera, observed.numpy(), FitConfig(start_poses=()))
    assert seated.error_px.mean() < 3.0
    assert pa_mpjpe_mm(seated.joints3d, joints.numpy()) < 30.0
    assert pa_mpjpe_mm(seated.joints3d, joints.numpy()) < pa_mpjpe_mm(one_start.joints3d, joints.numpy())


def test_start_poses_fill_unnamed_bones_from_the_neutral_pose():
    neutral = neutral_pose(POSE_BONES)
    seated = start_pose(POSE_BONES, "seated")
    arm = POSE_BONES.index("upperarm01.L")
    assert torch.equal(seated[arm], neutral[arm]) and neutral[arm].abs().sum() > 0
    assert seated[POSE_BONES.index("upperleg01.L"), 0] < -1.0
    # SMPL's bones: only the legs are posed, the rest stays at SMPL's zero.
    smpl = start_pose(("left_hip", "left_knee", "left_shoulder"), "all_fours")
    assert smpl[0, 0] < -1.0 and smpl[1, 0] > 1.0 and smpl[2].abs().sum() == 0


def test_l2_prior_is_centred_on_the_neutral_pose():
    prior = L2LimitsPrior(POSE_BONES, weight_pose=1.0, weight_limits=1.0)
    at_neutral = prior.terms(neutral_pose(POSE_BONES)[None])
    at_rest = prior.terms(torch.zeros(1, len(POSE_BONES), 3))
    assert float(at_neutral[0]) == 0.0 and float(at_rest[0]) > 0.0


def test_relative_smoothness_lets_the_body_travel():
    joints = torch.randn(1, 23, 3).repeat(4, 1, 1) + torch.arange(4.0)[:, None, None] * torch.tensor([0.1, 0.0, 0.05])
    assert float(smoothness(joints, 1)) > 0.0
    assert float(smoothness(joints - joints.mean(1, keepdim=True), 1)) < 1e-10
    assert float(smoothness(joints, 2)) < 1e-10  # constant velocity
    assert float(smoothness(joints[:2], 2)) == 0.0


def test_sole_offsets_grow_with_the_body_and_heels_sit_higher(body):
    from anonymizer.fit.aionhmr import _sole_offsets

    def pheno(years: float) -> torch.Tensor:
        return torch.tensor([[0.5, float(years_to_age_param(torch.tensor(years))), 0.5, 0.5, 0.5, 0.5]])

    infant, adult = _sole_offsets(body, pheno(1.0)), _sole_offsets(body, pheno(30.0))
    assert infant.shape == (6,) and bool((infant >= 0).all())
    assert bool((adult > infant).all())
    assert float(adult[4:].min()) > float(adult[:4].max())  # heels (the last two) above the toes
