"""The AionHMR-a fit on SMPL-A (the synthetic SMPL-format model), its config and its stage."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from anonymizer.body.smpl import SMPL_JOINT_NAMES, SMPLABody
from synthetic_smpl import write_synthetic_smpl
from anonymizer.core.errors import ConfigError, ModelFileError
from anonymizer.core.hashing import canonical_json, stage_key
from anonymizer.core.records import ClipInfo, FitTrack, Person2D, TrackedFrame, TrackedPerson
from anonymizer.fit.aionhmr import default_camera, fit_track
from anonymizer.fit.body import build_body
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import SubjectPrior
from anonymizer.fit.losses import project
from anonymizer.fit.shape import alpha_for_height
from anonymizer.metrics.pose import pa_mpjpe_mm
from anonymizer.pipeline.config import PipelineConfig, load_pipeline

FAST = {"stage1_iterations": 20, "stage2_iterations": 40}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return write_synthetic_smpl(tmp_path_factory.mktemp("smpl"))


@pytest.fixture(scope="module")
def body(files):
    return SMPLABody(files.model_path, files.kid_template_path)


def smpla_config(files, **overrides) -> FitConfig:
    return FitConfig(body_model="smpl-a", model_path=files.model_path, kid_template_path=files.kid_template_path, **{**FAST, **overrides})


def walking(body: SMPLABody, frames: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(shape, global_orient, transl, body_pose) of a child taking a step, 3 m from the camera."""
    bones = body.pose_bones
    shape = body.initial_shape(alpha=0.8)
    shape[0, 0], shape[0, 1] = 0.5, -0.3
    orient = body.camera_facing_orient(frames)
    transl = torch.tensor([[0.1, 0.1, 3.0]]).repeat(frames, 1)
    pose = torch.zeros(frames, len(bones), 3)
    phase = torch.linspace(0, np.pi, frames)
    pose[:, bones.index("left_hip"), 0] = -0.4 * torch.sin(phase)
    pose[:, bones.index("right_hip"), 0] = 0.4 * torch.sin(phase)
    pose[:, bones.index("left_knee"), 0] = 0.5 * torch.sin(phase) + 0.1
    pose[:, bones.index("right_knee"), 0] = 0.3
    pose[:, bones.index("left_shoulder"), 2] = -1.1
    pose[:, bones.index("right_shoulder"), 2] = 1.1
    pose[:, bones.index("left_elbow"), 1] = -0.4
    return shape, orient, transl, pose


def observe(body, camera, shape, orient, transl, pose, noise_px: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """((T, 23, 3) noisy (x, y, confidence) keypoints, (T, 23, 3) true 3D keypoints)."""
    with torch.no_grad():
        joints = body.pose(shape, orient, transl, pose).keypoints
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv + noise_px * torch.randn_like(uv), torch.full((len(uv), 23, 1), 0.9)], dim=-1)
    return observed.numpy(), joints.numpy()


def test_fit_recovers_a_known_smpla_pose(body, files):
    torch.manual_seed(0)
    config = smpla_config(files)
    camera = default_camera(640, 480, config)
    shape, orient, transl, pose = walking(body, 4)
    observed, joints = observe(body, camera, shape, orient, transl, pose)
    result = fit_track(body, camera, observed, config)
    assert result.error_px.mean() < 3.0
    assert pa_mpjpe_mm(result.joints3d, joints) < 60.0
    assert result.phenotype.shape == (11,)
    assert result.age_years is None  # SMPL-A has no age parameter
    assert np.all(np.abs(result.transl[:, 2] - 3.0) < 0.6)


def test_smpla_shape_starts_at_alpha_one_with_zero_betas(body, files):
    # Without stage 2 the shape is never moved: what comes out is where the fit started.
    config = smpla_config(files, stage1_iterations=2, stage2_iterations=0)
    camera = default_camera(640, 480, config)
    observed, _ = observe(body, camera, *walking(body, 2))
    start = fit_track(body, camera, observed, config).phenotype
    assert start[-1] == 1.0 and np.all(start[:-1] == 0.0)
    # With an expected height the start is the alpha of that height (betas still zero).
    prior = SubjectPrior(height_m=1.3)
    start = fit_track(body, camera, observed, config, prior=prior).phenotype
    assert float(body.height(torch.as_tensor(start[None], dtype=body.dtype))[0]) == pytest.approx(1.3, abs=1e-3)


def test_alpha_for_height_inverts_the_kid_direction(body):
    shape = body.initial_shape(alpha=0.0)
    adult, kid = float(body.height(shape)[0]), float(body.height(body.initial_shape(alpha=1.0))[0])
    assert kid < adult
    middle = (adult + kid) / 2
    alpha = alpha_for_height(body, shape, middle)
    trial = shape.clone()
    trial[0, -1] = alpha
    assert float(body.height(trial)[0]) == pytest.approx(middle, abs=1e-4)
    assert 0.0 < alpha < 1.0


def test_prone_start_lies_smpl_face_down_head_along_the_image_x():
    from anonymizer.fit.shape import SMPLAShape

    right, left = SMPLAShape().prone_rotations(torch.float64)
    for rotation, sign in ((right, 1.0), (left, -1.0)):
        assert float(torch.linalg.det(rotation)) == pytest.approx(1.0)
        up, front = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        assert torch.allclose(rotation @ up, torch.tensor([sign, 0.0, 0.0], dtype=torch.float64))  # head along image x
        assert torch.allclose(rotation @ front, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))  # belly down (camera y)


def test_smpla_height_prior_sets_the_size(body, files):
    torch.manual_seed(1)
    config = smpla_config(files)
    camera = default_camera(640, 480, config)
    shape, orient, transl, pose = walking(body, 3)
    observed, _ = observe(body, camera, shape, orient, transl, pose)
    true_height = float(body.height(shape)[0])
    result = fit_track(body, camera, observed, config, prior=SubjectPrior(age_months=60, height_m=true_height))
    assert abs(result.height_m - true_height) < 0.02
    assert result.age_years is None


def test_camera_and_floor_fix_an_smpla_childs_size_through_alpha(body, files):
    """The floor restart of SMPL-A moves alpha to the size the floor implies."""
    from anonymizer.fit.cues import CalibratedCamera, ScaleCue

    calib = CalibratedCamera(fx=600, fy=600, cx=320, cy=240, rotation=((1, 0, 0), (0, 0, -1), (0, 1, 0)), translation=(0.0, 1.0, 0.0))
    camera = calib.camera(640, 480)
    n, d = calib.floor_in_camera()
    frames = 3
    shape = body.initial_shape(alpha=0.5)  # taller than the start (alpha 1)
    orient = body.camera_facing_orient(frames)
    pose = torch.zeros(frames, 23, 3)
    pose[:, body.pose_bones.index("right_shoulder"), 2] = torch.linspace(0.0, 1.0, frames)
    up = torch.as_tensor(n, dtype=torch.float32)
    with torch.no_grad():
        rest = body.pose(shape, orient, torch.zeros(frames, 3), pose, vertices=True).vertices
        transl = up[None] * (-(rest @ up + d).min(1).values)[:, None] + torch.tensor([0.2, 0.0, 3.0])  # soles on the floor
    observed, _ = observe(body, camera, shape, orient, transl, pose, noise_px=0.0)
    result = fit_track(body, camera, observed, smpla_config(files), floor=(n, d))
    true_height = float(body.height(shape)[0])
    assert result.cues == [ScaleCue.CAMERA_FLOOR]
    assert abs(result.height_m - true_height) < 0.03 * true_height
    assert abs(result.phenotype[-1] - 0.5) < 0.1


# --- config ---------------------------------------------------------------------------------


def test_config_requires_the_model_files_of_smpla_and_none_for_anny(files, tmp_path):
    with pytest.raises(ConfigError, match="needs model_path and kid_template_path"):
        FitConfig(body_model="smpl-a")
    with pytest.raises(ConfigError, match="embedded"):
        FitConfig(model_path=files.model_path)
    with pytest.raises(ConfigError, match="vposer"):
        FitConfig(pose_prior="vposer", vposer_path=files.model_path)
    with pytest.raises(ModelFileError, match="missing.npz"):
        FitConfig(body_model="smpl-a", model_path=tmp_path / "missing.npz", kid_template_path=files.kid_template_path)
    toml = tmp_path / "p.toml"
    toml.write_text('[fit]\nbody_model = "smpl-a"\n')
    with pytest.raises(ConfigError, match="smpl-a"):
        load_pipeline(toml)
    toml.write_text(f'[fit]\nbody_model = "smpl-a"\nmodel_path = "{files.model_path.as_posix()}"\nkid_template_path = "{files.kid_template_path.as_posix()}"\n')
    assert load_pipeline(toml).fit.model_path == files.model_path


def test_stage_key_follows_model_content_not_its_path(files, tmp_path):
    config = smpla_config(files)
    dumped = canonical_json(config).decode()
    assert str(files.model_path.parent) not in dumped and "model_path" not in json.loads(dumped)
    assert set(config.model_files) == {"model_path", "kid_template_path"}
    key = stage_key("fit", "v", config, ["up"])
    moved = tmp_path / "moved"
    moved.mkdir()
    shutil.copy(files.model_path, moved / "m.npz")
    shutil.copy(files.kid_template_path, moved / "k.npy")
    same = FitConfig(body_model="smpl-a", model_path=moved / "m.npz", kid_template_path=moved / "k.npy", **FAST)
    assert stage_key("fit", "v", same, ["up"]) == key
    kid = np.load(moved / "k.npy")
    np.save(moved / "k.npy", kid * 1.01)
    changed = FitConfig(body_model="smpl-a", model_path=moved / "m.npz", kid_template_path=moved / "k.npy", **FAST)
    assert stage_key("fit", "v", changed, ["up"]) != key
    assert build_body(config).name == "smpl-a"


# --- the fit stage --------------------------------------------------------------------------


def _unit(pipeline: PipelineConfig, root: Path, inputs: dict[str, str]):
    """A fit unit as the runner makes it (anonymizer.core.stage.Unit)."""
    from anonymizer.core.stage import Unit

    return Unit(
        stage="fit", key="fit-key", clip_id="c0000000000000001", code_version="test", config=pipeline.fit, pipeline=pipeline,
        store_root=root, inputs=inputs, secret=b"s" * 32,
    )


def test_fit_stage_runs_smpla_from_config(body, files, tmp_path):
    from anonymizer.fit import stage as fit_stage
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.track.stage import TrackOutput

    torch.manual_seed(2)
    frames = 4
    pipeline = PipelineConfig.model_validate({
        "fit": {"body_model": "smpl-a", "model_path": str(files.model_path), "kid_template_path": str(files.kid_template_path), **FAST},
        "track": {"min_track_frames": 2},
    })
    root = tmp_path / "work"
    inputs = {"ingest": "ingest-key", "track": "track-key"}
    for stage, key in inputs.items():
        (root / stage / key).mkdir(parents=True)
    IngestOutput.write(root / "ingest" / "ingest-key", ClipInfo(clip_id="c0000000000000001", kind="video", fps=30.0, width=640, height=480, n_frames=frames, duration_s=frames / 30))
    camera = default_camera(640, 480, pipeline.fit)
    observed, _ = observe(body, camera, *walking(body, frames))
    tracked = [
        TrackedFrame(frame=i, persons=[TrackedPerson(track_id=1, person=Person2D(box=(200.0, 100.0, 400.0, 400.0), score=0.9, keypoints=[tuple(p) for p in observed[i]]))])
        for i in range(frames)
    ]
    TrackOutput.write_frames(root / "track" / "track-key", tracked)
    out = tmp_path / "out"
    out.mkdir()
    counts: list[int] = []
    summary = fit_stage.run(_unit(pipeline, root, inputs), out, counts.append)
    assert summary["tracks"] == 1 and summary["mean_reprojection_error_px"] < 5.0
    # Progress: the fit's own counts as its stages finish, each frame once, ending at the total.
    # (The stage's first count is the track's unusable frames: none here.)
    assert sum(counts) == frames and len([n for n in counts if n]) >= 2 and all(n >= 0 for n in counts)
    _, tracks, records = fit_stage.load_fit(out)
    track: FitTrack = tracks[0]
    assert track.body_model == "smpl-a"
    assert set(track.phenotype) == {f"beta{i}" for i in range(10)} | {"alpha"}  # (tracks.json sorts keys)
    assert track.pose_bones == list(SMPL_JOINT_NAMES[1:])
    assert track.age_years is None
    records = list(records)
    assert len(records) == frames and len(records[0].body_pose) == 23 * 3
    # The render stage rebuilds the meshes from these records with the same model.
    from anonymizer.render.stage import posed_vertices

    verts = posed_vertices(build_body(pipeline.fit), track.phenotype, records[:2])
    assert verts.shape == (2, 6890, 3) and np.isfinite(verts).all()
    assert {"head", "hands", "feet", "trunk", "upper_arms"} <= set(body.vertex_regions())


def test_cli_model_files_select_smpla(files):
    from anonymizer.cli import _with_model_files

    config = _with_model_files(PipelineConfig(), files.model_path, files.kid_template_path, None)
    assert config.fit.body_model == "smpl-a" and config.fit.model_path == files.model_path
    assert _with_model_files(PipelineConfig(), None, None, None) == PipelineConfig()
    with pytest.raises(ConfigError, match="kid_template_path"):
        _with_model_files(PipelineConfig(), files.model_path, None, None)
