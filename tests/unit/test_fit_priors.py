"""The default pose prior: per body part, the L2 distance to the nearest of the neutral pose and
the seated, all-fours and arms-raised postures (a max-mixture), robust so that it is bounded
between them, plus joint limits; its weight's default per prior; and what it buys a fit: a
strong prior that keeps depth plausible without pulling a seated, arms-raised or waving child
to a posture it is not in."""

from __future__ import annotations

import itertools

import pytest
import torch

from anonymizer.body.anny_model import POSE_BONES, AnnyBody, years_to_age_param
from anonymizer.body.smpl import SMPL_JOINT_NAMES
from anonymizer.core.errors import ConfigError
from anonymizer.core.hashing import canonical_json, stage_key
from anonymizer.fit.aionhmr import default_camera, fit_track
from anonymizer.fit.body import build_pose_prior
from anonymizer.fit.config import POSE_WEIGHT_DEFAULTS, FitConfig
from anonymizer.fit.losses import project
from anonymizer.fit.priors import BODY_PARTS, START_POSES, L2LimitsPrior, body_parts, neutral_pose, start_pose
from anonymizer.metrics.pose import pa_mpjpe_mm
from anonymizer.pipeline.config import load_pipeline
from fit_scenes import turned

MODES = ("seated", "all_fours", "arms_raised")


def test_every_bone_of_both_models_is_in_exactly_one_part():
    for bones in (POSE_BONES, SMPL_JOINT_NAMES[1:]):
        parts = body_parts(bones)
        flat = sorted(i for part in parts for i in part)
        assert flat == list(range(len(bones)))
        # Every bone of the two models is named by a part: none is left to stand alone.
        assert len(parts) == len(BODY_PARTS), bones
    assert body_parts(("upperleg01.L", "some_bone")) == [[0], [1]]


@pytest.mark.parametrize("centre", ("neutral",) + MODES)
def test_each_centre_costs_nothing(centre):
    prior = L2LimitsPrior(POSE_BONES, weight_pose=1.0, weight_limits=1.0, modes=MODES)
    pose = neutral_pose(POSE_BONES) if centre == "neutral" else start_pose(POSE_BONES, centre)
    l2, limits = prior.terms(pose[None].double())
    assert float(l2) == pytest.approx(0.0, abs=1e-12)
    assert float(limits) == 0.0


def test_parts_choose_their_centres_independently():
    """Legs seated and arms raised at once: each part is at one of its centres, so no cost."""
    prior = L2LimitsPrior(POSE_BONES, weight_pose=1.0, weight_limits=1.0, modes=MODES)
    pose = start_pose(POSE_BONES, "seated").clone()
    raised = start_pose(POSE_BONES, "arms_raised")
    for bone in ("clavicle.L", "upperarm01.L", "lowerarm01.L", "clavicle.R", "upperarm01.R", "lowerarm01.R"):
        pose[POSE_BONES.index(bone)] = raised[POSE_BONES.index(bone)]
    assert float(prior.terms(pose[None].double())[0]) == pytest.approx(0.0, abs=1e-12)
    # The single-centre prior charges the same pose for every bent limb.
    single = L2LimitsPrior(POSE_BONES, weight_pose=1.0, weight_limits=1.0)
    assert float(single.terms(pose[None].double())[0]) > 5.0


@pytest.mark.parametrize("scale", [0.0, 0.5])
def test_the_nearest_centre_is_charged_per_part(scale):
    """The value against a sum over parts of the minimum over centres, computed here bone by
    bone, plain or through the robust s^2 d^2 / (s^2 + d^2)."""
    torch.manual_seed(3)
    weight = 0.7
    prior = L2LimitsPrior(POSE_BONES, weight_pose=weight, weight_limits=0.0, modes=MODES, scale_rad=scale)
    poses = (torch.randn(4, len(POSE_BONES), 3) * 0.8).double()
    centres = [neutral_pose(POSE_BONES).double()] + [start_pose(POSE_BONES, m).double() for m in MODES]
    expected = 0.0
    for pose, members in itertools.product(poses, BODY_PARTS.values()):
        idx = [POSE_BONES.index(b) for b in members if b in POSE_BONES]
        d2 = min(float(((pose[idx] - c[idx]) ** 2).sum()) for c in centres)
        expected += d2 if scale == 0 else scale ** 2 * d2 / (scale ** 2 + d2)
    assert float(prior.terms(poses)[0]) == pytest.approx(weight * expected, rel=1e-10)


def test_the_robust_cost_is_bounded_far_from_every_centre():
    prior = L2LimitsPrior(POSE_BONES, weight_pose=1.0, weight_limits=0.0, modes=MODES, scale_rad=0.5)
    far = neutral_pose(POSE_BONES).double() + 3.0
    bound = len(BODY_PARTS) * 0.25
    assert 0.9 * bound < float(prior.terms(far[None])[0]) < bound


@pytest.mark.parametrize("scale", [0.0, 0.5])
def test_the_mixture_is_differentiable_and_pulls_towards_the_nearest_centre(scale):
    prior = L2LimitsPrior(POSE_BONES, weight_pose=1.0, weight_limits=1.0, modes=MODES, scale_rad=scale)
    seated = start_pose(POSE_BONES, "seated").double()
    near = (seated + 0.05).clone().requires_grad_(True)
    prior.terms(near[None])[0].backward()
    # The gradient points away from the seated centre (descent goes back to it), not to neutral;
    # robustly it is the plain gradient times s^4 / (s^2 + d^2)^2 per part.
    plain = 2 * (near - seated).detach()
    if scale == 0:
        assert torch.allclose(near.grad, plain, atol=1e-12)
    else:
        for part in body_parts(POSE_BONES):
            d2 = float(((near.detach() - seated)[part] ** 2).sum())
            factor = scale ** 4 / (scale ** 2 + d2) ** 2
            assert torch.allclose(near.grad[part], plain[part] * factor, atol=1e-12)


def test_pose_weight_defaults_per_prior(tmp_path):
    assert FitConfig().weight_pose == POSE_WEIGHT_DEFAULTS["l2_limits"] == 0.5
    assert FitConfig(weight_pose=0.04).weight_pose == 0.04
    assert FitConfig.model_validate({"weight_pose": None}).weight_pose == 0.5
    # The stage key holds the weight the fit uses: a default and the same weight written out are
    # the same work, and another weight is not.
    assert canonical_json(FitConfig()) == canonical_json(FitConfig(weight_pose=0.5))
    assert stage_key("fit", "1", FitConfig(), []) == stage_key("fit", "1", FitConfig(weight_pose=0.5), [])
    assert stage_key("fit", "1", FitConfig(), []) != stage_key("fit", "1", FitConfig(weight_pose=0.04), [])
    assert b'"weight_pose":0.5' in canonical_json(FitConfig())
    # Stage 2's smoothness weight follows weight_smooth the same way.
    assert FitConfig(weight_smooth=3.0).weight_smooth_stage2 == 3.0 and FitConfig(weight_smooth_stage2=5.0).weight_smooth_stage2 == 5.0
    assert stage_key("fit", "1", FitConfig(), []) == stage_key("fit", "1", FitConfig(weight_smooth_stage2=1.0), [])
    # A field another's default follows, wrong: one issue, that field's (not one per follower).
    (tmp_path / "bad.toml").write_text('[fit]\npose_prior = "gmm"\nweight_smooth = -1\n')
    with pytest.raises(ConfigError) as info:
        load_pipeline(tmp_path / "bad.toml")
    assert "fit.pose_prior" in str(info.value) and "fit.weight_smooth:" in str(info.value)
    assert "weight_pose" not in str(info.value) and "weight_smooth_stage2" not in str(info.value)
    assert FitConfig().pose_prior_modes == MODES
    assert set(MODES) <= set(START_POSES)
    body = AnnyBody()
    prior = build_pose_prior(FitConfig(), body)
    assert isinstance(prior, L2LimitsPrior) and len(prior.centres) == 1 + len(MODES) and prior.weight_pose == 0.5
    assert prior.scale_rad == FitConfig().pose_prior_scale_rad == 0.5
    assert len(build_pose_prior(FitConfig(pose_prior_modes=()), body).centres) == 1


def _child_truth(body, pose: torch.Tensor, yaw: float, frames: int = 3):
    pheno = torch.tensor([[0.5, float(years_to_age_param(torch.tensor(5.0))), 0.5, 0.5, 0.5, 0.5]])
    transl = torch.tensor([[0.0, 0.2, 3.0]]).repeat(frames, 1)
    with torch.no_grad():
        joints = body.pose(pheno, turned(body, yaw, frames), transl, pose.repeat(frames, 1, 1)).keypoints
    return joints


@pytest.mark.parametrize("posture", ["seated", "arms_raised"])
def test_a_strong_mixture_prior_keeps_bent_postures(posture):
    """True 2D keypoints of a child seated, or with both arms raised (perturbed away from the
    template): the default prior fits them closely (here 5-8 mm, against 7-18 mm for the weak
    single-centre prior), where squares towards a single neutral centre at its strength pull
    the limbs back towards standing (47-55 mm)."""
    torch.manual_seed(1)
    body = AnnyBody()
    pose = start_pose(POSE_BONES, posture).clone() + 0.1 * torch.randn(len(POSE_BONES), 3).clamp(-1, 1)
    joints = _child_truth(body, pose, yaw=-0.6)
    config = FitConfig(stage1_iterations=20, stage2_iterations=40)
    camera = default_camera(640, 480, config)
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv, torch.ones(len(uv), 23, 1)], dim=-1).numpy()
    mixture = pa_mpjpe_mm(fit_track(body, camera, observed, config).joints3d, joints.numpy())
    single = pa_mpjpe_mm(fit_track(body, camera, observed, config.model_copy(update={"pose_prior_modes": (), "pose_prior_scale_rad": 0.0})).joints3d, joints.numpy())
    assert mixture < 25.0
    assert mixture < single - 5.0


def test_the_robust_prior_leaves_a_wave_to_the_keypoints():
    """A child waving (the demo's pose: an arm out and up, between the neutral and arms-raised
    centres), true 2D with 2 px noise: squares at weight 0.5 pull the arm to a centre, the
    robust cost at the same weight does not."""
    from anonymizer.demo.synth import _wave_pose

    torch.manual_seed(0)
    body = AnnyBody()
    joints = _child_truth(body, torch.tensor(_wave_pose(0.3, 0.0), dtype=torch.float32), yaw=0.0, frames=4)
    config = FitConfig()
    camera = default_camera(640, 480, config)
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv + 2.0 * torch.randn_like(uv), torch.ones(len(uv), 23, 1)], dim=-1).numpy()
    robust = pa_mpjpe_mm(fit_track(body, camera, observed, config).joints3d, joints.numpy())
    squares = pa_mpjpe_mm(fit_track(body, camera, observed, config.model_copy(update={"pose_prior_scale_rad": 0.0})).joints3d, joints.numpy())
    assert robust < 25.0
    assert robust < squares - 10.0
