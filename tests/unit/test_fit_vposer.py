"""VPoser as the fit's pose prior: loading a user's checkpoint, the prior term, a fit with it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from anonymizer.body.smpl import SMPLABody
from anonymizer.body.synthetic import write_synthetic_smpl
from anonymizer.core.errors import ConfigError, ModelFileError
from anonymizer.fit.aionhmr import default_camera, fit_track
from anonymizer.fit.body import build_pose_prior
from anonymizer.fit.config import FitConfig
from anonymizer.fit.losses import project
from anonymizer.fit.priors import L2LimitsPrior, VPoserPrior
from anonymizer.fit.vposer import read_vposer

# VPoser v2's layers as its state dict names them, written out here rather than taken from our
# module, so a mismatch with the official layout fails this test.
LAYERS = {
    "encoder_net.1": ("bn", 63),
    "encoder_net.2": ("linear", (512, 63)),
    "encoder_net.4": ("bn", 512),
    "encoder_net.6": ("linear", (512, 512)),
    "encoder_net.7": ("linear", (512, 512)),
    "encoder_net.8.mu": ("linear", (32, 512)),
    "encoder_net.8.logvar": ("linear", (32, 512)),
    "decoder_net.0": ("linear", (512, 32)),
    "decoder_net.3": ("linear", (512, 512)),
    "decoder_net.5": ("linear", (126, 512)),
}


def random_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for name, (kind, size) in LAYERS.items():
        if kind == "bn":
            state[f"{name}.weight"] = 1 + 0.1 * torch.randn(size, generator=g)
            state[f"{name}.bias"] = 0.1 * torch.randn(size, generator=g)
            state[f"{name}.running_mean"] = 0.2 * torch.randn(size, generator=g)
            state[f"{name}.running_var"] = 0.5 + torch.rand(size, generator=g)
            state[f"{name}.num_batches_tracked"] = torch.tensor(1000)
        else:
            state[f"{name}.weight"] = torch.randn(size, generator=g) / size[1] ** 0.5
            state[f"{name}.bias"] = 0.1 * torch.randn(size[0], generator=g)
    return state


def reference_latent_mean(state: dict[str, torch.Tensor], pose: torch.Tensor) -> torch.Tensor:
    """VPoser v2's encoder mean in eval mode, in plain tensor operations."""

    def bn(x, name):
        return (x - state[f"{name}.running_mean"]) / torch.sqrt(state[f"{name}.running_var"] + 1e-5) * state[f"{name}.weight"] + state[f"{name}.bias"]

    def linear(x, name):
        return x @ state[f"{name}.weight"].T + state[f"{name}.bias"]

    x = pose.reshape(pose.shape[0], -1)
    x = linear(bn(x, "encoder_net.1"), "encoder_net.2")
    x = torch.where(x > 0, x, 0.01 * x)  # LeakyReLU, slope 0.01
    x = bn(x, "encoder_net.4")  # dropout is the identity in eval mode
    x = linear(linear(x, "encoder_net.6"), "encoder_net.7")
    return linear(x, "encoder_net.8.mu")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    folder = tmp_path_factory.mktemp("vposer")
    state = random_state_dict()
    lightning = folder / "V02_05_epoch=13_val_loss=0.03.ckpt"
    body_buffers = {"vp_model.bm_train.v_template": torch.zeros(2, 3)}  # what the trainer also keeps
    torch.save(
        {"epoch": 13, "global_step": 1, "state_dict": {**{f"vp_model.{k}": v for k, v in state.items()}, **body_buffers}, "hyper_parameters": {"lr": 1e-3}},
        lightning,
    )
    plain = folder / "vposer_state.pt"
    torch.save(state, plain)
    return state, lightning, plain


def test_lightning_and_plain_files_load_the_same_encoder(checkpoints):
    state, lightning, plain = checkpoints
    pose = 0.3 * torch.randn(5, 21, 3)
    expected = reference_latent_mean(state, pose)
    for path in (lightning, plain):
        vposer = read_vposer(path)
        assert not vposer.training
        assert torch.allclose(vposer.latent_mean(pose), expected, atol=1e-5)
    decoded = read_vposer(plain).decode(torch.randn(3, 32))
    assert decoded.shape == (3, 21, 3, 3)
    eye = torch.eye(3).expand(3, 21, 3, 3)
    assert torch.allclose(decoded.transpose(-1, -2) @ decoded, eye, atol=1e-5)  # rotations


def test_vposer_prior_is_differentiable(checkpoints):
    _, _, plain = checkpoints
    vposer = read_vposer(plain).double()
    bones = SMPLABody.pose_bones
    prior = VPoserPrior(vposer, bones, weight_pose=0.04, weight_limits=1.0)
    pose = (0.2 * torch.randn(1, 23, 3, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: sum(prior.terms(p)), (pose,))
    mu = vposer.latent_mean(pose[:, :21].detach())
    assert float(prior.terms(pose.detach())[0]) == pytest.approx(0.04 * float((mu ** 2).sum()))


def test_malformed_files_name_the_file_and_the_problem(checkpoints, tmp_path):
    state, _, _ = checkpoints
    missing = tmp_path / "missing_key.pt"
    torch.save({k: v for k, v in state.items() if k != "encoder_net.8.mu.weight"}, missing)
    with pytest.raises(ModelFileError, match=r"missing_key\.pt.*encoder_net\.8\.mu\.weight") as info:
        read_vposer(missing)
    assert info.value.file == str(missing)
    wrong = tmp_path / "wrong_shape.ckpt"
    torch.save({"state_dict": {f"vp_model.{k}": (v[:10] if k == "encoder_net.2.weight" else v) for k, v in state.items()}}, wrong)
    with pytest.raises(ModelFileError, match=r"wrong_shape\.ckpt.*encoder_net\.2\.weight has shape \(10, 63\)"):
        read_vposer(wrong)
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(ModelFileError, match="garbage.ckpt"):
        read_vposer(garbage)
    pickled = tmp_path / "code.ckpt"
    torch.save({"state_dict": state, "config": Path("x")}, pickled)  # a non-tensor object
    with pytest.raises(ModelFileError, match="code.ckpt"):
        read_vposer(pickled)
    with pytest.raises(ModelFileError, match="absent.ckpt"):
        read_vposer(tmp_path / "absent.ckpt")


def test_fit_with_vposer_runs_on_smpla(checkpoints, tmp_path):
    _, lightning, _ = checkpoints
    files = write_synthetic_smpl(tmp_path / "smpl")
    body = SMPLABody(files.model_path, files.kid_template_path)
    config = FitConfig(
        body_model="smpl-a", model_path=files.model_path, kid_template_path=files.kid_template_path,
        pose_prior="vposer", vposer_path=lightning, stage1_iterations=10, stage2_iterations=20,
    )
    assert isinstance(build_pose_prior(config, body), VPoserPrior)
    assert isinstance(build_pose_prior(config.model_copy(update={"pose_prior": "l2_limits"}), body), L2LimitsPrior)
    assert set(config.model_files) == {"model_path", "kid_template_path", "vposer_path"}
    torch.manual_seed(0)
    camera = default_camera(640, 480, config)
    frames = 3
    pose = torch.zeros(frames, 23, 3)
    pose[:, body.pose_bones.index("left_knee"), 0] = torch.linspace(0.1, 0.6, frames)
    with torch.no_grad():
        joints = body(body.initial_shape(), body.camera_facing_orient(frames), torch.tensor([[0.0, 0.1, 3.0]]).repeat(frames, 1), pose)["keypoints"]
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv, torch.full((frames, 23, 1), 0.9)], dim=-1).numpy()
    result = fit_track(body, camera, observed, config)
    assert np.isfinite(result.body_pose).all()
    assert result.error_px.mean() < 10.0


def test_vposer_is_refused_for_anny(checkpoints):
    _, lightning, _ = checkpoints
    with pytest.raises(ConfigError, match="prior over SMPL body poses"):
        FitConfig(pose_prior="vposer", vposer_path=lightning)
