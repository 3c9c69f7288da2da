"""An SMPL-A fit under the default mitigation (age_band): the runner releases generalised shapes
and the render and package stages pose them (synthetic SMPL-format model, four small frames)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from anonymizer.audit.config import Mitigation
from anonymizer.shapes.mitigation import height_function, released_frames
from anonymizer.audit.records import ClipAudit, PixelLeakAudit, TrackAudit
from anonymizer.shapes.generalise import solve_alpha
from anonymizer.shapes.stage import ShapesOutput
from anonymizer.body.smpl import SMPLABody
from synthetic_smpl import write_synthetic_smpl
from anonymizer.core.artifacts import StageStore
from anonymizer.core.records import (
    Camera,
    ClipInfo,
    FitFrame,
    FitTrack,
    Person2D,
    Role,
    RoleBasis,
    TrackedFrame,
    TrackedPerson,
    TrackRole,
)
from anonymizer.core.stage import Unit
from anonymizer.fit.losses import project
from anonymizer.package import stage as package_stage
from anonymizer.package.config import PackageConfig
from anonymizer.pipeline.config import PipelineConfig
from anonymizer.pipeline.runner import NullProgress, RunResult, _run_per_run
from anonymizer.shapes import stage as shapes_stage

CLIP = "c0000000000000001"
N = 4
CAMERA = Camera(fx=200.0, fy=200.0, cx=80.0, cy=60.0, width=160, height=120)


def _unit(pipeline: PipelineConfig, stage: str, root: Path, inputs: dict[str, str]) -> Unit:
    """A render or package unit as the runner makes it."""
    return Unit(
        stage=stage, key=f"{stage}-key", clip_id=CLIP, code_version="test", config=getattr(pipeline, stage), pipeline=pipeline,
        store_root=root, inputs=inputs,
    )


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """The fit, track and ingest outputs of one clip with one SMPL-A child (written by each stage's
    writers), and the run's shapes (made by the runner's run-level step)."""
    from anonymizer.fit.stage import FitOutput
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.track.stage import TrackOutput

    root = tmp_path_factory.mktemp("smpla-release")
    files = write_synthetic_smpl(root / "smpl")
    pipeline = PipelineConfig.model_validate({
        "fit": {"body_model": "smpl-a", "model_path": str(files.model_path), "kid_template_path": str(files.kid_template_path)},
        "package": {"include_mesh_video": False},
    })
    assert pipeline.audit.reid.mitigation is Mitigation.AGE_BAND  # the default
    body = SMPLABody(files.model_path, files.kid_template_path, dtype=torch.float64)
    shape = solve_alpha({f"beta{i}": 0.4 * (-1) ** i for i in range(10)}, 1.12, height_function(body))
    track = FitTrack(
        track_id=1, subject_id="s0000000000000001", body_model="smpl-a", pose_bones=list(body.pose_bones), phenotype=shape,
        age_years=None, height_m=height_function(body)(shape), height_sd_m=0.02, scale_cues=["measured_height"],
        first_frame=0, last_frame=N - 1, n_frames=N, mean_reprojection_error_px=1.0,
    )
    orient = body.camera_facing_orient(N)
    transl = torch.tensor([[0.05 * i, 0.1, 3.5] for i in range(N)], dtype=torch.float64)
    pose = torch.tensor(np.random.default_rng(0).normal(0, 0.15, (N, 23, 3)))
    with torch.no_grad():
        joints = body.pose(torch.tensor([[shape[k] for k in body.shape_labels]], dtype=torch.float64), orient, transl, pose).keypoints
    uv = project(joints, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy).numpy()
    records = [
        FitFrame(
            track_id=1, frame=i, global_orient=tuple(orient[i].tolist()), transl=tuple(transl[i].tolist()),
            body_pose=pose[i].reshape(-1).tolist(), joints3d=[tuple(p) for p in joints[i].tolist()], reprojection_error_px=1.0, observed=True,
        )
        for i in range(N)
    ]
    keys = {"ingest": "ingest-key", "track": "track-key", "fit": "fit-key", "audit": "audit-key"}
    folders = {stage: root / "work" / stage / key for stage, key in keys.items()}
    for folder in folders.values():
        folder.mkdir(parents=True)
    IngestOutput.write(folders["ingest"], ClipInfo(clip_id=CLIP, kind="video", fps=25.0, width=160, height=120, n_frames=N, duration_s=N / 25))
    FitOutput.write_camera(folders["fit"], CAMERA)
    FitOutput.write_tracks(folders["fit"], [track])
    FitOutput.write_frames(folders["fit"], records)
    role = TrackRole(track_id=1, subject_id=track.subject_id, role=Role.CHILD, basis=RoleBasis.ROSTER, confirmed=True, consented=True)
    FitOutput.write_roles(folders["fit"], [role])
    detected = [
        TrackedFrame(frame=i, persons=[TrackedPerson(track_id=1, person=Person2D(
            box=(0.0, 0.0, 160.0, 120.0), score=0.9, keypoints=[(float(u), float(v), 0.9) for u, v in uv[i]],
        ))])
        for i in range(N)
    ]
    TrackOutput.write_frames(folders["track"], detected)

    store = StageStore(root / "work")
    result = RunResult(out_dir=root, keys={CLIP: dict(keys)})
    live = _run_per_run(shapes_stage.STAGE, pipeline, store, result, [CLIP], {CLIP: root / "clip.mp4"}, NullProgress(), {})
    shapes = shapes_stage.ShapesOutput.open(store.path("shapes", result.shapes_key)).shapes()
    keys["shapes"] = result.shapes_key
    return {"root": root / "work", "pipeline": pipeline, "keys": keys, "track": track, "records": records, "body": body,
            "shapes": shapes, "live": live, "failures": result.failures}


def test_the_runner_generalises_an_smpla_fit_under_the_default_mitigation(work):
    assert work["failures"] == [] and work["live"] == [CLIP]
    shape = work["shapes"].for_clip(CLIP)[1]
    assert shape.generalised and shape.body_model == "smpl-a" and shape.age_years is None
    assert all(shape.phenotype[f"beta{i}"] == 0.0 for i in range(10))
    assert shape.height_m == pytest.approx(1.10, abs=1e-4)  # 1.12 m rounded to 5 cm
    assert ShapesOutput.open(StageStore(work["root"]).path("shapes", work["keys"]["shapes"])).shapes() == work["shapes"]


def test_render_and_package_pose_the_released_smpla_shape(work, monkeypatch):
    from anonymizer.package.mcap_shard import read_session_mcap, read_subject_message
    from anonymizer.render import stage as render_stage

    store = StageStore(work["root"])
    with store.writing("render", "render-key", code_version="test", unit=CLIP, inputs=[], config={}) as writer:
        summary = render_stage.run(_unit(work["pipeline"], "render", work["root"], work["keys"]), writer.folder, lambda n: None)
    assert summary == {"frames": N, "tracks": 1}
    assert render_stage.RenderOutput.open(store.path("render", "render-key")).video.stat().st_size > 0

    track = work["track"]
    leak = PixelLeakAudit(
        frames_checked=N, source_compared=True, worst_unexplained_fraction=0.0, worst_unexplained_region_px=0, worst_source_similarity=0.0,
        failing_frames=[], failing_frame_count=0, passed=True,
    )  # fmt: skip
    tracks = [
        TrackAudit(
            track_id=1, subject_id=track.subject_id, frames_compared=N, redetected_fraction=1.0, pck_005=0.9, pck_010=0.95,
            angle_correlation={"right_elbow": 0.9}, passed=True,
        )
    ]  # fmt: skip
    audit = ClipAudit(clip_id=CLIP, frames=N, tracks=tracks, mesh_video_audio_streams=0, mesh_video_codec="h264", pixel_leak=leak, passed=True)
    monkeypatch.setattr(package_stage, "_load_audit", lambda folder: audit)
    keys = {**work["keys"], "render": "render-key"}
    pipeline = work["pipeline"].model_copy(update={"package": PackageConfig(include_mesh_video=False, usd=False)})
    with store.writing("package", "pkg", code_version="test", unit=CLIP, inputs=[], config={}) as writer:
        summary = package_stage.run(_unit(pipeline, "package", work["root"], keys), writer.folder, lambda n: None)
    assert summary["subjects"] == [track.subject_id]
    shape = work["shapes"].for_clip(CLIP)[1]
    subject = next(p for p in (store.path("package", "pkg") / "subjects" / track.subject_id).iterdir() if p.suffix == ".mcap")
    message = read_subject_message(subject)
    assert dict(zip(message.phenotype_labels, message.phenotype)) == pytest.approx(shape.phenotype)
    arrays = read_session_mcap(subject)
    released = np.array([r.joints3d for r in released_frames(work["body"], shape, work["records"])])  # (T, K, 3)
    np.testing.assert_allclose(arrays.joints3d, released, atol=1e-5)  # float32 in the shard
    assert not np.allclose(released, np.array([r.joints3d for r in work["records"]]), atol=1e-3)
