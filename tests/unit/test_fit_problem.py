"""The fit's cost as named terms (anonymizer.fit.problem): each term against its hand computation,
the cost as their sum, and the typed floor."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from anonymizer.body.registry import load_body_model
from anonymizer.core.records import Camera
from anonymizer.fit.body import build_pose_prior
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import CalibratedCamera, Floor
from anonymizer.fit.losses import geman_mcclure, project
from anonymizer.fit.priors import neutral_pose
from anonymizer.fit.problem import SOLE_POINTS, FitProblem, FitState, SizePrior, floor_terms
from anonymizer.fit.shape import shape_space

F64 = torch.float64
CAMERA = Camera(fx=600.0, fy=610.0, cx=320.0, cy=240.0, width=640, height=480)
FLOOR = Floor(np.array([0.0, -1.0, 0.0]), 1.2)  # y down in the camera frame: the floor 1.2 m below it


@pytest.fixture(scope="module")
def body():
    return load_body_model("anny", dtype=F64)


def _state(body, frames: int = 3, seed: int = 0) -> FitState:
    g = torch.Generator().manual_seed(seed)
    space = shape_space(body)
    pose = neutral_pose(body.pose_bones, F64).expand(frames, -1, -1) + 0.1 * torch.randn(frames, len(body.pose_bones), 3, generator=g, dtype=F64)
    return FitState(
        orient=body.camera_facing_orient(frames) + 0.05 * torch.randn(frames, 3, generator=g, dtype=F64),
        transl=torch.tensor([[0.1, 0.2, 3.0]], dtype=F64).repeat(frames, 1) + 0.02 * torch.randn(frames, 3, generator=g, dtype=F64),
        pose=pose.clone(),
        shape_free=space.to_free(body.initial_shape(6.0)).clone(),
        log_focal=torch.tensor([0.05], dtype=F64),
    )


def _problem(body, config: FitConfig, state: FitState, **fields) -> FitProblem:
    space = shape_space(body)
    g = torch.Generator().manual_seed(7)
    observed = 300 + 40 * torch.randn(state.orient.shape[0], 23, 2, generator=g, dtype=F64)
    defaults = dict(
        body=body, space=space, camera=CAMERA, floor=None, observed=observed, config=config, pose_prior=build_pose_prior(config, body),
        fit_shape=True, start_free=state.shape_free + 0.3,
    )  # fmt: skip
    return FitProblem(**{**defaults, **fields})


def test_each_term_is_its_hand_computation(body):
    config = FitConfig(weight_data=0.003, weight_smooth=2.0, weight_smooth_stage2=0.5, weight_shape=0.2, optimise_camera_scale=True)
    state = _state(body)
    problem = _problem(body, config, state)
    weights = torch.rand(3, 23, generator=torch.Generator().manual_seed(3), dtype=F64)
    shape = torch.sigmoid(state.shape_free)
    joints = body.pose(shape, state.orient, state.transl, state.pose).keypoints
    scale = float(torch.exp(state.log_focal))
    uv = project(joints, CAMERA.fx * scale, CAMERA.fy * scale, CAMERA.cx, CAMERA.cy)
    residual_sq = ((uv - problem.observed) ** 2).sum(-1)

    terms = problem.terms(state, weights, stage2=True, with_floor=False)
    assert list(terms) == ["data", "smoothness", "pose_prior", "joint_limits", "shape_prior"]
    pose_terms = problem.pose_prior.terms(state.pose)
    assert torch.equal(terms["pose_prior"], pose_terms[0]) and torch.equal(terms["joint_limits"], pose_terms[1])
    expected_data = 0.003 * float((weights * geman_mcclure(residual_sq, config.robust_sigma_px)).sum())
    assert float(terms["data"]) == pytest.approx(expected_data, rel=1e-12)
    centred = joints - joints.mean(1, keepdim=True)  # relative_velocity, stage 2's weight
    assert float(terms["smoothness"]) == pytest.approx(0.5 * float(((centred[1:] - centred[:-1]) ** 2).sum()), rel=1e-12)
    assert float(terms["shape_prior"]) == pytest.approx(0.2 * 3 * 6 * 0.3**2 / 10, rel=1e-9)
    # Stage 1: no priors, stage 1's smoothness weight and the camera's own focal length.
    stage1 = problem.terms(state, weights, stage2=False, with_floor=False)
    assert list(stage1) == ["data", "smoothness"]
    assert float(stage1["smoothness"]) == pytest.approx(4 * float(terms["smoothness"]), rel=1e-12)
    uv1 = project(joints, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy)
    expected1 = 0.003 * float((weights * geman_mcclure(((uv1 - problem.observed) ** 2).sum(-1), config.robust_sigma_px)).sum())
    assert float(stage1["data"]) == pytest.approx(expected1, rel=1e-12)


def test_cost_is_the_terms_added_in_order_per_frame(body):
    config = FitConfig(robust_loss="bisquare", smooth_term="acceleration")
    state = _state(body, frames=4, seed=1)
    problem = _problem(
        body, config, state, floor=FLOOR, sole_offsets=torch.full((6,), 0.02, dtype=F64),
        size_priors=(SizePrior("height", 1.1, 0.05, 2.0), SizePrior("age", 5.0, 0.7, 3.0)),
    )  # fmt: skip
    weights = torch.full((4, 23), 0.9, dtype=F64)
    terms = problem.terms(state, weights, stage2=True, with_floor=True)
    assert list(terms) == ["data", "smoothness", "floor_contact", "floor_penetration", "pose_prior", "joint_limits", "shape_prior", "height_prior", "age_prior"]
    total = None
    for term in terms.values():
        total = term if total is None else total + term
    assert torch.equal(problem.cost(state, weights, stage2=True, with_floor=True), total / 4)
    assert all(float(t) >= 0 for t in terms.values())
    # The size priors: squared z-scores of the shape's height and age, per frame.
    shape = torch.sigmoid(state.shape_free)
    height = float(body.height(shape)[0])
    years = float(shape_space(body).age_years(shape))
    assert float(terms["height_prior"]) == pytest.approx(4 * 2.0 * ((height - 1.1) / 0.05) ** 2, rel=1e-9)
    assert float(terms["age_prior"]) == pytest.approx(4 * 3.0 * ((years - 5.0) / 0.7) ** 2, rel=1e-9)
    # The floor terms are floor_terms of the keypoints' heights above the floor, weighted.
    joints = body.pose(shape, state.orient, state.transl, state.pose).keypoints
    contact, below = floor_terms(1.2 - joints[..., 1], problem.sole_offsets, config.floor_contact_scale_m)
    assert float(terms["floor_contact"]) == pytest.approx(config.weight_floor_contact * float(contact), rel=1e-12)
    assert float(terms["floor_penetration"]) == pytest.approx(config.weight_floor_penetration * float(below), rel=1e-12)
    # A fixed shape (a window after the shape fit) has neither a shape nor a size prior.
    window = replace(problem, fit_shape=False)
    assert list(window.terms(state, weights, True, False)) == ["data", "smoothness", "pose_prior", "joint_limits"]


def test_floor_is_typed_and_unpacks_as_a_pair():
    calib = CalibratedCamera(fx=600, fy=600, cx=320, cy=240, rotation=((1, 0, 0), (0, 0, -1), (0, 1, 0)), translation=(0.0, 1.0, 0.0))
    floor = calib.floor_in_camera()
    assert isinstance(floor, Floor)
    n, d = floor  # what callers of the old (n, d) pair still read
    points = torch.tensor([[0.0, 1.0, 3.0], [0.3, -0.5, 2.0]], dtype=F64)  # camera frame, y down
    assert torch.allclose(floor.heights(points), points @ torch.as_tensor(n) + d)
    # The camera sits 1 m above the floor: a point 1 m below it (y = +1) lies on the floor.
    assert float(floor.heights(points)[0]) == pytest.approx(0.0, abs=1e-12)
    assert float(floor.heights(points)[1]) == pytest.approx(1.5, abs=1e-12)
    assert len(SOLE_POINTS) == 6
