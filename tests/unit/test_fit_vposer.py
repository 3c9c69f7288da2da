"""VPoser as the fit's pose prior: loading a user's checkpoint, the prior term, a fit with it."""

from __future__ import annotations

import argparse
import contextlib
import logging
import pickle
import sys
import types
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from anonymizer.body.smpl import SMPLABody
from synthetic_smpl import write_synthetic_smpl
from anonymizer.core.errors import ConfigError, ModelFileError
from anonymizer.fit.aionhmr import default_camera, fit_track
from anonymizer.fit.body import build_pose_prior
from anonymizer.fit.config import POSE_WEIGHT_DEFAULTS, FitConfig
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


# A stand-in for omegaconf and for a checkpoint crafted to run code: it exists in sys.modules only
# while a test saves with it, so a loader that resolved its names would have to import it.
FAKE_LIBRARY = '''
from pathlib import Path


class DictConfig(dict):
    """Like omegaconf's: a dict subclass with state of its own, pickled by class."""

    def __init__(self, content, flags=None):
        super().__init__(content)
        self._flags = flags or {}


def leave_marker(path):
    Path(path).write_text("ran")


class Trap:
    """Unpickling it calls a function of this module that has a side effect, then hands the
    result state, list items and dict items (every use the unpickler makes of an object)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (leave_marker, (self.marker,), {"armed": True}, iter([1, 2]), iter([("key", "value")]))


class Exploit:
    """Unpickling it calls a builtin that is always importable: exec."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))
'''


@contextlib.contextmanager
def fake_library():
    library = types.ModuleType("fake_omegaconf")
    exec(compile(FAKE_LIBRARY, "fake_omegaconf.py", "exec"), library.__dict__)
    sys.modules["fake_omegaconf"] = library
    try:
        yield library
    finally:
        del sys.modules["fake_omegaconf"]


def lightning_checkpoint(state, library, folder: Path) -> dict:
    """What PyTorch Lightning writes, with pickled objects wherever it may hold them."""
    return {
        "epoch": 8,
        "global_step": 1234,
        "pytorch-lightning_version": "1.2.10",
        "state_dict": OrderedDict((f"vp_model.{k}", v) for k, v in state.items()),
        "hparams_name": "kwargs",
        "hyper_parameters": library.DictConfig({"model_params": {"latentD": 32, "num_neurons": 512}}, {"readonly": True}),
        "hparams": argparse.Namespace(lr=1e-3, work_dir=str(folder)),
        "callbacks": {
            "ModelCheckpoint{'monitor': 'val_loss'}": {"best_model_score": torch.tensor(0.03), "dirpath": str(folder)},
            "trap": library.Trap(folder / "trap_ran"),
        },
        "optimizer_states": [{"state": {0: {"step": 3, "exp_avg": torch.zeros(4)}}, "param_groups": [{"lr": 1e-3, "params": [0]}]}],
        "lr_schedulers": [{"step_size": 10, "gamma": 0.5, "_last_lr": [1e-3]}],
        "exploit": library.Exploit(folder / "exploit_ran"),
    }


@pytest.mark.parametrize("zip_format", [True, False], ids=["zip", "legacy"])
def test_official_checkpoint_loads_without_running_its_pickles(tmp_path, zip_format, caplog):
    state = random_state_dict(seed=1)
    ckpt = tmp_path / "V02_05_epoch=08_val_loss=0.03.ckpt"
    with fake_library() as library:
        torch.save(lightning_checkpoint(state, library, tmp_path), ckpt, _use_new_zipfile_serialization=zip_format)
    assert "fake_omegaconf" not in sys.modules
    with pytest.raises(pickle.UnpicklingError):  # torch's own safe mode refuses it
        torch.load(ckpt, weights_only=True)
    with caplog.at_level(logging.DEBUG, logger="anonymizer.fit.vposer"):
        vposer = read_vposer(ckpt)
    for stand_in in ("fake_omegaconf.DictConfig", "fake_omegaconf.leave_marker", "builtins.exec", "argparse.Namespace"):
        assert stand_in in caplog.text
    pose = 0.3 * torch.randn(4, 21, 3)
    assert torch.allclose(vposer.latent_mean(pose), reference_latent_mean(state, pose), atol=1e-5)
    assert not (tmp_path / "trap_ran").exists()
    assert not (tmp_path / "exploit_ran").exists()
    assert "fake_omegaconf" not in sys.modules  # never imported, nor made up


def test_the_exploit_is_live_under_a_plain_unpickler(tmp_path):
    """The control for the test above: a loader that trusted the file would run the payload."""
    with fake_library() as library:
        evil = tmp_path / "evil.ckpt"
        torch.save({"exploit": library.Exploit(tmp_path / "exploit_ran")}, evil)
    torch.load(evil, weights_only=False)
    assert (tmp_path / "exploit_ran").read_text() == "ran"


def test_vposer_prior_is_differentiable(checkpoints):
    _, _, plain = checkpoints
    vposer = read_vposer(plain).double()
    bones = SMPLABody.pose_bones
    prior = VPoserPrior(vposer, bones, weight_pose=0.04, weight_limits=1.0)
    pose = (0.2 * torch.randn(1, 23, 3, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: sum(prior.terms(p)), (pose,))
    mu = vposer.latent_mean(pose[:, :21].detach())
    assert float(prior.terms(pose.detach())[0]) == pytest.approx(0.04 * float((mu ** 2).sum()))
    assert len(prior.term_names) == len(prior.terms(pose.detach())) and prior.term_names[0] == "pose_prior"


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
    with fake_library() as library:
        pickled = tmp_path / "object_weight.ckpt"
        torch.save({"state_dict": {**state, "encoder_net.2.weight": library.DictConfig({"a": 1})}}, pickled)
    with pytest.raises(ModelFileError, match=r"object_weight\.ckpt.*encoder_net\.2\.weight is a fake_omegaconf\.DictConfig \(a pickled object, not loaded\)"):
        read_vposer(pickled)
    script = tmp_path / "script.pt"
    torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), script)
    with pytest.raises(ModelFileError, match=r"script\.pt: is a TorchScript archive"):
        read_vposer(script)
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
        joints = body.pose(body.initial_shape(), body.camera_facing_orient(frames), torch.tensor([[0.0, 0.1, 3.0]]).repeat(frames, 1), pose).keypoints
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv, torch.full((frames, 23, 1), 0.9)], dim=-1).numpy()
    result = fit_track(body, camera, observed, config)
    assert np.isfinite(result.body_pose).all()
    assert result.error_px.mean() < 10.0


def test_cli_vposer_takes_its_own_pose_weight_unless_one_is_given(checkpoints, tmp_path):
    from anonymizer.cli import _with_model_files
    from anonymizer.pipeline.config import PipelineConfig

    _, lightning, _ = checkpoints
    files = write_synthetic_smpl(tmp_path / "smpl")
    default = _with_model_files(PipelineConfig(), files.model_path, files.kid_template_path, lightning)
    assert default.fit.pose_prior == "vposer" and default.fit.weight_pose == POSE_WEIGHT_DEFAULTS["vposer"] == 0.04
    given = PipelineConfig.model_validate({"fit": {"weight_pose": 0.3, "weight_smooth": 2.0}})
    chosen = _with_model_files(given, files.model_path, files.kid_template_path, lightning)
    assert chosen.fit.weight_pose == 0.3 and chosen.fit.weight_smooth_stage2 == 2.0


def test_vposer_is_refused_for_anny(checkpoints):
    _, lightning, _ = checkpoints
    with pytest.raises(ConfigError, match="prior over SMPL body poses"):
        FitConfig(pose_prior="vposer", vposer_path=lightning)
