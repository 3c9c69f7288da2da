"""The whole audit on synthetic clips of two children doing two actions: real pipeline, the
shipped fake describer, the offline embedding judge, the body model for the mitigation's cost,
and the HTML report opened in headless Chromium."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from PIL import Image

from anonymizer.audit.adapters import MotionDescriber
from anonymizer.audit.adapters.embedding import EmbeddingJudge
from anonymizer.audit.pixels import check_pixel_leak
from anonymizer.audit.records import REPORT_VERSION, Scenario
from anonymizer.audit.review import read_labels
from anonymizer.audit import stage as audit_stage
from anonymizer.audit.stage import background_rgb8, source_frames
from anonymizer.demo.synth import SynthSpec, synthesize_clip
from anonymizer.package.gate import release_disagreement
from anonymizer.pipeline.audit import run_audit
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
from anonymizer.render.stage import mesh_colours
from anonymizer.render.video import read_video_frames

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from chromium import chromium  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SECRET = b"audit-integration-secret-0123456789"
CLIPS = [
    ("maya-wave-garden", "wave", "child-alpha", dict(age_years=6.0, gender=0.2, seed=1)),
    ("maya-walk-garden", "walk", "child-alpha", dict(age_years=6.0, gender=0.2, seed=1)),
    ("theo-wave-kitchen", "wave", "child-beta", dict(age_years=9.0, gender=0.8, seed=2)),
    ("theo-walk-kitchen", "walk", "child-beta", dict(age_years=9.0, gender=0.8, seed=2)),
]

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def audited(tmp_path_factory):
    root = tmp_path_factory.mktemp("audit")
    private = root / "private"
    sources = private / "sources"
    sources.mkdir(parents=True)
    rows = ["source,action,person"]
    for name, action, person, kw in CLIPS:
        synthesize_clip(SynthSpec(action=action, seconds=0.8, fps=25, width=480, height=360, **kw), sources / f"{name}.mp4", private / f"{name}.json")
        rows.append(f"sources/{name}.mp4,{action},{person}")
    labels = private / "labels.csv"
    labels.write_text("\n".join(rows) + "\n")
    config = PipelineConfig(executor=ExecutorConfig(kind="inline"))
    out = root / "out"
    # The audit stage compares rendered frames with their source: it declares that it reads it.
    assert audit_stage.STAGE.reads_source
    outcome = run_audit(config, read_labels(labels), out, private, SECRET, describer=MotionDescriber(), judge=EmbeddingJudge())
    again = run_audit(config, read_labels(labels), out, private, SECRET, describer=MotionDescriber(), judge=EmbeddingJudge())
    return {"root": root, "out": out, "private": private, "config": config, "outcome": outcome, "again": again}


def test_full_report_is_complete_and_valid(audited):
    report = audited["outcome"].report
    payload = json.loads(audited["outcome"].json_path.read_text())
    schema = json.loads((REPO / "schemas" / f"audit-report-{REPORT_VERSION}.schema.json").read_text())
    assert list(jsonschema.Draft202012Validator(schema).iter_errors(payload)) == []
    assert report.scope.value == "full" and report.missing == [] and report.complete
    assert len(report.subjects) == 4 and {s.action for s in report.subjects} == {"wave", "walk"}
    # The describer is the shipped fake: its scores are no measurement, so each subject's action
    # gate holds none, the report is a dry run and releases nobody; every other gate was measured.
    assert report.decision == "DRY RUN" and report.stand_ins == ["fake-motion/frame-differences-v1"] and not report.passed
    assert all(g.value is not None for s in report.subjects for g in s.gates if "stand-in" not in g.name)
    assert all(any("stand-in" in g.name and g.value is None for g in s.gates) for s in report.subjects)
    assert [e.released for e in report.release] == [False] * len(report.release) and len(report.release) >= 4
    # What a reviewer reads: the fake names itself, a banner heads and ends the page, no PASS, and
    # the release (none) is what the report's release section says.
    html = audited["outcome"].html_path.read_text()
    assert "Describer fake-motion/frame-differences-v1," in html and "Qwen" not in html
    assert html.count('class="banner"') == 2 and 'class="decision dryrun">DRY RUN<' in html and ">PASS<" not in html
    assert list((audited["out"] / "release").glob("*/*/manifest.json")) == [] and release_disagreement(report, None) == []
    # The run's own report is replaced by this one, which the release obeys: no second account of who is released.
    assert (audited["out"] / "report" / "audit.json").read_text() == audited["outcome"].json_path.read_text()


def test_every_rendered_frame_was_checked_against_its_source(audited):
    for clip in audited["outcome"].report.clips:
        assert clip.pixel_leak.source_compared and clip.pixel_leak.frames_checked == clip.frames == 20
        assert clip.pixel_leak.passed, clip.pixel_leak


def test_a_re_detection_stride_is_recorded_and_estimates_the_every_frame_agreement(audited, tmp_path):
    """[audit] redetect_every = 2 on these 20-frame clips (with redetect_min_frames low enough to
    allow it): the agreement is measured on frames 0, 2, 4, ..., the clip audit and the page say
    so, the pixel check still sees every frame, and PCK stays close to the every-frame figure."""
    import shutil

    from anonymizer.audit.html import render_html
    from anonymizer.pipeline.runner import run_pipeline

    out = tmp_path / "out"
    shutil.copytree(audited["out"], out)
    config = audited["config"]
    strided = config.model_copy(update={"audit": config.audit.model_copy(update={"redetect_every": 2, "redetect_min_frames": 8})})
    run = audited["outcome"].run
    result = run_pipeline(strided, [Path(s) for s in run.clips.values()], out, audited["private"], SECRET)
    assert result.stages["audit"].ran == len(CLIPS) and result.stages["fit"].ran == 0
    every = {c.clip_id: c for c in audited["outcome"].report.clips}
    for clip in result.report.clips:
        assert clip.redetect_every == 2 and every[clip.clip_id].redetect_every == 1
        assert clip.pixel_leak.frames_checked == clip.frames == 20
        for track, full in zip(clip.tracks, every[clip.clip_id].tracks):
            assert full.frames_compared == 20 and track.frames_compared == 10
            assert abs(track.pck_010 - full.pck_010) <= 0.1 and abs(track.redetected_fraction - full.redetected_fraction) <= 0.15
    html = render_html(result.report, {})
    assert "agreement measured on one frame in 2 (frames 0, 2, 4, ...; up to 10 frames per track)" in html


def test_action_scenarios_order_as_expected(audited):
    action = audited["outcome"].report.action_preservation
    s = action.overall.scenarios
    assert action.complete and action.failures == []
    assert s[Scenario.CEILING].mean == 100.0  # the fake describer repeats itself exactly
    assert s[Scenario.SAME_ACTION_OTHER_CHILD].mean > s[Scenario.FLOOR].mean + 20
    assert s[Scenario.SAME_CHILD].mean > s[Scenario.FLOOR].mean
    assert set(action.per_action) == {"wave", "walk"}


def test_re_identification_is_measured_before_and_after_mitigation(audited):
    reid = audited["outcome"].report.reidentification
    assert [r.features for r in reid.before] == ["shape", "motion", "shape+motion"]
    shape_before, shape_after = reid.before[0], reid.after[0]
    assert shape_before.probes == shape_after.probes == 4 and shape_before.chance == pytest.approx(1 / 3)
    assert all(0.0 <= r.top1 <= 1.0 for r in reid.before + reid.after)
    assert reid.mitigation == "age_band"
    assert reid.kinematic_cost_mpjpe_mm is not None and reid.kinematic_cost_mpjpe_mm > 0
    assert reid.kinematic_cost_pck_010 is not None


def test_a_rerun_costs_no_model_call(audited):
    again = audited["again"]
    assert all(s.ran == 0 for s in again.run.stages.values())
    # Same figures; only the scan's file count grows (the cache and the reports are new files).
    assert again.report.model_dump(exclude={"privacy"}) == audited["outcome"].report.model_dump(exclude={"privacy"})
    cache = audited["out"] / "work" / "audit-cache"
    assert len(list(cache.rglob("*.json"))) > 0


def test_only_mesh_descriptions_are_cached_beside_the_outputs(audited):
    public = [json.loads(p.read_text()) for p in (audited["out"] / "work" / "audit-cache").rglob("*.json")]
    private = [json.loads(p.read_text()) for p in (audited["private"] / "audit-cache").rglob("*.json")]
    assert len(public) == len(CLIPS) and all(set(e) == {"text"} for e in public)  # one per mesh video
    repeats = audited["config"].audit.action.repeats
    assert sum(set(e) == {"text"} for e in private) == repeats * len(CLIPS)  # the originals'
    assert any("similarity_pct" in e for e in private)  # and every judgement


def test_reports_hold_no_source_name_path_person_label_or_secret(audited):
    out = audited["outcome"]
    for path in (out.json_path, out.html_path):
        text = path.read_text()
        # Needles long enough, or with characters base64 lacks, not to occur by chance in embedded images.
        needles = [name for name, *_ in CLIPS] + ["sources/", str(audited["private"]), SECRET.decode(), "child-alpha", "child-beta"]
        for needle in needles:
            assert needle not in text, (path.name, needle)


def test_a_deliberately_leaking_render_fails_the_pixel_check(audited):
    config = audited["config"]
    run = audited["outcome"].run
    clip_id, source = next(iter(run.clips.items()))
    video = audited["out"] / "work" / "render" / run.keys[clip_id]["render"] / "mesh.mp4"
    renders = list(read_video_frames(video))
    originals = list(source_frames(Path(source), config.ingest))
    bg = background_rgb8(config.render)
    honest = check_pixel_leak(renders, originals, bg, mesh_colours(config.render), config.audit.pixel_leak)
    assert honest.passed
    leaking = [np.where((np.abs(r.astype(int) - bg).max(-1) <= 6)[..., None], s, r) for r, s in zip(renders, originals)]
    result = check_pixel_leak(leaking, originals, bg, mesh_colours(config.render), config.audit.pixel_leak)
    assert not result.passed and result.failing_frame_count == len(renders)


def test_the_html_report_renders_with_its_plots_in_headless_chromium(audited, tmp_path):
    browser = chromium()
    html = audited["outcome"].html_path
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
    ]
    dom = subprocess.run([browser, *flags, "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    expected = int(dom.stdout.split('data-images-expected="')[1].split('"')[0])
    loaded = int(dom.stdout.split('data-images-loaded="')[1].split('"')[0])
    assert expected >= 5 + 4 and loaded == expected
    shot = tmp_path / "report.png"
    run = subprocess.run([browser, *flags, "--window-size=1200,2400", f"--screenshot={shot}", html.as_uri()], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape[:2] == (2400, 1200)
    assert len(np.unique(pixels.reshape(-1, 3)[::7], axis=0)) > 200  # plots and thumbnails, not a blank page
