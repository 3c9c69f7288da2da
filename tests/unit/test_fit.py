"""Body-model kernels and the AionHMR-a fit on keypoints projected from a known body."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anonymizer.body.anny_model import POSE_BONES, AnnyBody, age_param_to_years, years_to_age_param
from anonymizer.body.kernels import rotmat_to_rotvec, rotvec_to_rotmat, sparse_lbs
from anonymizer.fit.aionhmr import default_camera, fit_track
from anonymizer.fit.config import FitConfig
from anonymizer.fit.losses import geman_mcclure, project, reprojection_loss
from anonymizer.metrics.pose import pa_mpjpe_mm


def test_rotvec_roundtrip_and_gradcheck():
    rv = torch.tensor([[0.3, -0.2, 0.9], [0.0, 0.0, 0.0], [1e-6, 0, 0]], dtype=torch.float64)
    assert torch.allclose(rotmat_to_rotvec(rotvec_to_rotmat(rv)), rv, atol=1e-9)
    r = rotvec_to_rotmat(rv)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    x = torch.tensor([[0.3, -0.2, 0.9], [1e-5, 2e-5, 0.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rotvec_to_rotmat, (x,))


def test_sparse_lbs_matches_hand_computation():
    rest = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64)
    weights = torch.tensor([[0.25, 0.75]], dtype=torch.float64)
    indices = torch.tensor([[0, 1]])
    t0 = torch.eye(4, dtype=torch.float64)
    t1 = torch.eye(4, dtype=torch.float64)
    t1[:3, 3] = torch.tensor([0.0, 2.0, 0.0])
    out = sparse_lbs(rest, weights, indices, torch.stack([t0, t1])[None])
    assert torch.allclose(out, torch.tensor([[[1.0, 1.5, 0.0]]], dtype=torch.float64))


def test_geman_mcclure_and_projection():
    r2 = torch.tensor([0.0, 100.0, 1e8])
    gm = geman_mcclure(r2, sigma=10.0)
    assert gm[0] == 0 and gm[1] == pytest.approx(50.0) and gm[2] < 100.0 + 1e-3
    pts = torch.tensor([[[0.5, -0.25, 2.0]]])
    uv = project(pts, 100.0, 100.0, 50.0, 40.0)
    assert torch.allclose(uv, torch.tensor([[[75.0, 27.5]]]))
    loss = reprojection_loss(uv, uv + 3.0, torch.ones(1, 1), lambda r2: geman_mcclure(r2, 100.0))
    assert loss.item() == pytest.approx(10000 * 18 / (10000 + 18))
    # Summed over frames and keypoints, each weighted by its confidence.
    two = reprojection_loss(uv.repeat(2, 2, 1), uv.repeat(2, 2, 1) + 3.0, torch.tensor([[1.0, 0.5], [0.0, 0.25]]), lambda r2: r2)
    assert two.item() == pytest.approx(18 * (1.0 + 0.5 + 0.0 + 0.25))


def test_age_mapping_matches_anny_anchors():
    assert float(age_param_to_years(torch.tensor(0.215))) == pytest.approx(4.0)
    assert float(age_param_to_years(torch.tensor(0.415))) == pytest.approx(11.0)
    assert float(years_to_age_param(torch.tensor(18.0))) == pytest.approx(0.77)


@pytest.fixture(scope="module")
def body():
    return AnnyBody()


def test_sparse_keypoints_match_full_mesh(body):
    pheno = torch.tensor([[0.5, 0.27, 0.5, 0.5, 0.5, 0.5]])
    orient = body.camera_facing_orient(2)
    transl = torch.tensor([[0.0, 0.0, 3.0], [0.1, 0.2, 2.5]])
    pose = torch.zeros(2, len(POSE_BONES), 3)
    pose[1, POSE_BONES.index("lowerleg01.L"), 0] = 0.8
    full = body.pose(pheno, orient, transl, pose, vertices=True)
    fast = body.pose(pheno, orient, transl, pose)
    assert full.vertices.shape[1] > 10_000
    assert (full.keypoints - fast.keypoints).norm(dim=-1).max() < 5e-4  # metres
    assert body.n_regressor_vertices < 2_000
    # The body stands upright facing the camera: head above the ankles (smaller y), nose nearer.
    kp = fast.keypoints[0]
    assert kp[0, 1] < kp[15, 1] and kp[0, 2] < kp[11, 2]


def test_fit_recovers_a_known_pose(body):
    torch.manual_seed(0)
    config = FitConfig()
    camera = default_camera(640, 480, config)
    frames = 8
    pheno = torch.tensor([[0.5, 0.27, 0.5, 0.5, 0.5, 0.5]])
    orient = body.camera_facing_orient(frames)
    transl = torch.tensor([[0.1, 0.15, 3.0]]).repeat(frames, 1)
    pose = torch.zeros(frames, len(POSE_BONES), 3)
    pose[:, POSE_BONES.index("lowerleg01.R"), 0] = torch.linspace(0.0, 0.9, frames)
    with torch.no_grad():
        joints = body.pose(pheno, orient, transl, pose).keypoints
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv + torch.randn_like(uv), torch.full((frames, 23, 1), 0.9)], dim=-1).numpy()
    result = fit_track(body, camera, observed, config)
    assert result.error_px.mean() < 3.0
    # Bound measured at 20-50 mm on such clips (depth of limbs is ambiguous from one view).
    assert pa_mpjpe_mm(result.joints3d, joints.numpy()) < 60.0
    assert abs(result.height_m - float(body.height(pheno))) < 0.15
    assert np.all(np.abs(result.transl[:, 2] - 3.0) < 0.5)
