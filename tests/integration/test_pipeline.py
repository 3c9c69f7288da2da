"""The whole pipeline on a short synthetic clip of an anny child, with real components."""

from __future__ import annotations

import datetime
import json
import os
import shutil
from pathlib import Path

import pytest

from anonymizer.core.artifacts import MANIFEST_NAME
from anonymizer.core.records import FitFrame, FrameDetections, TrackedFrame
from anonymizer.metrics.evaluate import evaluate_synthetic
from anonymizer.demo.job import demo_config, write_demo_roster
from anonymizer.demo.synth import SynthSpec, synthesize_clip
from anonymizer.package.release import verify_release
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.pipeline.runner import WORK_DIR, run_pipeline
from anonymizer.pipeline.schemas import validate_record

REPO = Path(__file__).resolve().parents[2]
SCHEMAS = REPO / "schemas"
SECRET = b"integration-test-secret-0123456789"
SOURCE_NAME = "alice-birthday-2024"
RECORDED = 1714557600  # 2024-05-01 10:00 UTC

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    private = root / "private"
    source = private / "camera7-lab-sessions" / f"{SOURCE_NAME}.mp4"
    source.parent.mkdir(parents=True)
    spec = SynthSpec(action="wave", seconds=0.8, fps=25, width=480, height=360)
    truth = synthesize_clip(spec, source, private / "truth.json")
    os.utime(source, (RECORDED, RECORDED))  # an archive recording's file date, as the demo's
    # As the demo: no vision-language model and one clip, so action preservation and
    # re-identification are switched off with its reasons, and the child is released.
    config = demo_config(PipelineConfig(executor=ExecutorConfig(kind="inline")))
    out = root / "out"
    cues = write_demo_roster(private, source, SECRET, spec)
    days = {datetime.datetime.now(datetime.timezone.utc).date()}
    result = run_pipeline(config, [source], out, private, SECRET, fit_cues=cues)
    days.add(datetime.datetime.now(datetime.timezone.utc).date())
    return {"days": days, "root": root, "out": out, "private": private, "source": source, "truth": truth, "config": config, "result": result, "cues": cues}


def _clip_keys(result):
    (clip_id,) = result.keys
    return clip_id, result.keys[clip_id]


def test_run_succeeds_and_report_passes(workspace):
    result = workspace["result"]
    assert result.failures == []
    assert all(s.ran == 1 and s.failed == 0 for s in result.stages.values())
    assert result.report is not None and result.report.privacy.passed
    report = json.loads(result.report_path.read_text())
    assert validate_record("audit-report", report, SCHEMAS) == []
    (clip,) = report["clips"]
    assert clip["mesh_video_audio_streams"] == 0 and clip["mesh_video_codec"] == "h264"
    assert clip["tracks"] and clip["tracks"][0]["pck_010"] > 0.5


def test_every_output_validates_against_its_schema(workspace):
    out = workspace["out"]
    _, keys = _clip_keys(workspace["result"])
    work = out / WORK_DIR
    for stage, key in keys.items():
        manifest = json.loads((work / stage / key / MANIFEST_NAME).read_text())
        assert validate_record("stage-manifest", manifest, SCHEMAS) == [], stage
    assert validate_record("clip-info", json.loads((work / "ingest" / keys["ingest"] / "clip.json").read_text()), SCHEMAS) == []
    for name, path, model in (
        ("frame-detections", work / "keypoints" / keys["keypoints"] / "detections.jsonl", FrameDetections),
        ("tracked-frame", work / "track" / keys["track"] / "tracks.jsonl", TrackedFrame),
        ("fit-frame", work / "fit" / keys["fit"] / "frames.jsonl", FitFrame),
    ):
        lines = path.read_text().splitlines()
        assert lines, name
        for line in lines:
            assert validate_record(name, json.loads(line), SCHEMAS) == [], name
    for track in json.loads((work / "fit" / keys["fit"] / "tracks.json").read_text())["tracks"]:
        assert validate_record("fit-track", track, SCHEMAS) == []
    assert validate_record("clip-audit", json.loads((work / "audit" / keys["audit"] / "audit.json").read_text()), SCHEMAS) == []
    (manifest_path,) = (out / "release").glob("*/*/manifest.json")
    release_manifest = json.loads(manifest_path.read_text())
    assert validate_record("release-manifest", release_manifest, SCHEMAS) == []


def test_release_verifies_and_detects_a_flipped_byte(workspace, tmp_path):
    release = workspace["out"] / "release"
    assert verify_release(release) == []
    copy = tmp_path / "release"
    shutil.copytree(release, copy)
    shard = next(copy.rglob("*.mcap"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = verify_release(copy)
    assert any(shard.name in p for p in problems)


def test_the_demo_config_release_states_the_day_it_was_built(workspace):
    """No [package] date_published (the demo's and the default config): the Croissant states the
    UTC day the release was built, no output of the run holds that day otherwise, and mlcroissant
    has no remark."""
    import mlcroissant

    assert workspace["config"].package.date_published is None
    (croissant,) = (workspace["out"] / "release").glob("*/*/croissant.json")
    stated = json.loads(croissant.read_text())["datePublished"]
    assert stated in {d.isoformat() for d in workspace["days"]}
    issues = mlcroissant.Dataset(jsonld=str(croissant)).metadata.issues
    assert not issues.errors and not issues.warnings, issues.report()
    assert f"Published: {stated}." in (croissant.parent / "README.md").read_text()
    assert not [p for p in (workspace["out"] / WORK_DIR).rglob("*.json") if stated.encode() in p.read_bytes()]


def test_rerun_is_a_noop(workspace):
    out = workspace["out"]
    before = {p: p.stat().st_mtime_ns for p in (out / WORK_DIR).rglob("*")}
    release_before = {p: p.stat().st_mtime_ns for p in (out / "release").rglob("*")}
    again = run_pipeline(workspace["config"], [workspace["source"]], out, workspace["private"], SECRET, fit_cues=workspace["cues"])
    assert all(s.ran == 0 and s.cached == 1 for s in again.stages.values())
    assert {p: p.stat().st_mtime_ns for p in (out / WORK_DIR).rglob("*")} == before
    assert {p: p.stat().st_mtime_ns for p in (out / "release").rglob("*")} == release_before


def test_deleting_one_stage_reruns_it_and_later_stages_only(workspace):
    out = workspace["out"]
    _, keys = _clip_keys(workspace["result"])
    shutil.rmtree(out / WORK_DIR / "render" / keys["render"])
    again = run_pipeline(workspace["config"], [workspace["source"]], out, workspace["private"], SECRET, fit_cues=workspace["cues"])
    ran = {stage: stats.ran for stage, stats in again.stages.items()}
    assert ran == {"ingest": 0, "keypoints": 0, "track": 0, "fit": 0, "shapes": 0, "render": 1, "audit": 0, "package": 0}
    # Audit and package are keyed on the render's key, which did not change: their outputs stand.
    assert verify_release(out / "release") == []


def test_changing_one_stage_config_reruns_that_stage_and_later(workspace, tmp_path):
    out = tmp_path / "out2"
    shutil.copytree(workspace["out"], out)
    config = workspace["config"].model_copy(update={"audit": workspace["config"].audit.model_copy(update={"min_pck_010": 0.5})})
    again = run_pipeline(config, [workspace["source"]], out, workspace["private"], SECRET, fit_cues=workspace["cues"])
    ran = {stage: stats.ran for stage, stats in again.stages.items()}
    assert ran == {"ingest": 0, "keypoints": 0, "track": 0, "fit": 0, "shapes": 0, "render": 0, "audit": 1, "package": 1}


def test_no_output_holds_the_source_name_path_or_secret(workspace):
    out = workspace["out"]
    needles = [SOURCE_NAME.encode(), str(workspace["source"]).encode(), SECRET, b"camera7-lab-sessions", b"DEMO-CHILD"]
    for path in out.rglob("*"):
        if path.is_file():
            data = path.read_bytes()
            for needle in needles:
                assert needle not in data, (path, needle)
            assert SOURCE_NAME not in str(path)
    private_map = json.loads((workspace["private"] / "pseudonym-map.json").read_text())
    assert str(workspace["source"].resolve()) in private_map["clips"].values()


def test_fit_accuracy_against_ground_truth(workspace):
    _, keys = _clip_keys(workspace["result"])
    accuracy = evaluate_synthetic(workspace["out"] / WORK_DIR / "fit" / keys["fit"], workspace["truth"])
    assert accuracy["frames"] >= 15
    # Measured 40-60 mm on this 20-frame clip; 90 mm leaves room for CPU-to-CPU differences in
    # L-BFGS while still failing a broken fit (an unfitted T-pose scores well over 100 mm).
    assert accuracy["pa_mpjpe_mm"] < 90.0


def test_cli_reports_bad_inputs_and_finishes_the_good_ones(workspace, tmp_path):
    """One clear line per bad input naming the file; the still image and the video finish."""
    from typer.testing import CliRunner

    from anonymizer.cli import app
    from anonymizer.demo.synth import iter_frames
    from PIL import Image

    key = tmp_path / "steward.key"
    key.write_bytes(SECRET)
    still = workspace["private"] / "camera7-lab-sessions" / "still-frame.png"
    image, _ = next(iter_frames(workspace["truth"].spec, [5]))
    Image.fromarray(image).save(still)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    notes = tmp_path / "notes.mp4"
    notes.write_text("not a video at all\n" * 20)
    truncated = tmp_path / "truncated.mp4"
    truncated.write_bytes(workspace["source"].read_bytes()[: workspace["source"].stat().st_size // 2])
    private = workspace["private"]
    args = ["run", str(REPO / "pipelines" / "default.toml"), "--out", str(workspace["out"]), "--private-dir", str(private),
            "--key-file", str(key), "--roster", str(private / "roster.csv"), "--overrides-dir", str(private / "overrides"), "--quiet"]
    for path in (workspace["source"], still, empty, notes, truncated):
        args += ["--input", str(path)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 1, result.output
    output = " ".join(result.output.split())
    assert "3 input(s) failed" in output
    for bad, problem in ((empty, "empty"), (notes, "not a readable video"), (truncated, "truncated")):
        line = next(l for l in result.output.splitlines() if bad.name in l)
        assert problem in line.lower(), line
    assert "Traceback" not in result.output
    # The still image was fitted as one frame.
    from anonymizer.core.pseudonym import clip_pseudonym
    from anonymizer.fit.stage import load_fit
    from anonymizer.metrics.evaluate import find_fit_dirs
    from anonymizer.pipeline.runner import source_digest

    (fit_dir, *_) = find_fit_dirs(workspace["out"] / WORK_DIR, clip_pseudonym(SECRET, source_digest(still)))
    _, tracks, frames = load_fit(fit_dir)
    assert len(tracks) == 1 and [f.frame for f in frames] == [0]


def test_cli_eval_prints_the_metrics(workspace, tmp_path):
    from typer.testing import CliRunner

    from anonymizer.cli import app

    key = tmp_path / "steward.key"
    key.write_bytes(SECRET)
    truth = workspace["private"] / "truth.json"
    result = CliRunner().invoke(app, ["eval", str(workspace["out"]), "--source", str(workspace["source"]), "--truth", str(truth), "--key-file", str(key)])
    assert result.exit_code == 0, result.output
    metrics = json.loads(result.output.strip().splitlines()[-1])
    assert metrics["frames"] >= 15 and metrics["pa_mpjpe_mm"] < 90.0 and "roster_age" in metrics["scale_cues"]


def test_a_release_the_privacy_scan_finds_a_source_in_is_withdrawn(workspace, tmp_path):
    """A card text naming the source (a steward's slip) puts the source's name in the release:
    the scan finds it, the report releases nobody, naming the scan, and no release stands."""
    out = tmp_path / "out-leak"
    shutil.copytree(workspace["out"], out)
    config = workspace["config"]
    card = config.package.card.model_copy(update={"description": f"Sessions recorded as {SOURCE_NAME}."})
    leaky = config.model_copy(update={"package": config.package.model_copy(update={"card": card})})
    result = run_pipeline(leaky, [workspace["source"]], out, workspace["private"], SECRET, fit_cues=workspace["cues"])
    report = result.report
    assert not report.privacy.passed and report.decision != "PASS"
    assert report.release and not any(e.released for e in report.release)
    assert all(any(r.startswith("privacy scan:") for r in e.decided_by) for e in report.release)
    assert result.released is None
    assert not any((out / "release").rglob("README.md"))
    # The findings name the release's card where the scan found the name (it was built, then withdrawn).
    assert any(f.file.startswith("release/") and f.file.endswith("README.md") for f in report.privacy.findings)
