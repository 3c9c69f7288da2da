"""The demo job end to end on a short clip: it releases its consented child, writes the HTML report
the README promises, and says in report and card which gates it switched off and why."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from anonymizer.audit.config import SwitchableGate
from anonymizer.audit.report import released_subjects
from anonymizer.demo.job import DEMO_SWITCHED_OFF, run_demo
from anonymizer.package.release import verify_release
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from chromium import browse  # noqa: E402

pytestmark = pytest.mark.slow


def test_the_demo_releases_its_child_and_writes_the_html_report(tmp_path):
    config = PipelineConfig(executor=ExecutorConfig(kind="inline"))
    outcome = run_demo(tmp_path / "out", tmp_path / "private", seconds=0.8, width=480, height=360, config=config)
    report = outcome.result.report
    assert outcome.result.ok and report.decision == "PASS" and not report.stand_ins
    (entry,) = report.release
    assert entry.released and released_subjects(report) == {entry.subject_id}
    assert {s.gate: s.reason for s in report.switched_off} == {g.value: r for g, r in DEMO_SWITCHED_OFF.items()}

    html = outcome.html_path.read_text(encoding="utf-8")
    assert outcome.html_path == tmp_path / "out" / "report" / "audit.html"
    assert "Gates switched off" in html and DEMO_SWITCHED_OFF[SwitchableGate.ACTION_PRESERVATION] in html
    assert f"<td data-label=\"subject\">{entry.subject_id}</td>" in html and ">released<" in html
    assert "demo-child" not in html and str(tmp_path / "private") not in html  # the source's name stays private
    assert 'class="thumb" alt="mesh frame of' in html  # the mesh video's frames, read through the render's output
    assert "every gate passed (switched off, not checked: action preservation, reidentification)" in html
    reason = DEMO_SWITCHED_OFF[SwitchableGate.REIDENTIFICATION]
    assert f'<p class="off">Re-identification was not measured: its gate is switched off ({reason}).</p>' in html
    # The demo's own page on a phone: it loads with its plots and thumbnails, and nothing runs off the screen.
    phone, pixels = browse(outcome.html_path, tmp_path, 390)
    assert phone["images-loaded"] == phone["images-expected"] >= 2 + 4 and phone["viewport-width"] == 390
    assert phone["scroll-width"] <= 390 and phone["tables-right"] <= 390
    assert len(np.unique(pixels[:, :390].reshape(-1, 3)[::7], axis=0)) > 100  # plots and thumbnails, not a blank page
    # The keypoints-only fit beside the cued one, from the track stage's frames.
    assert 0.5 < outcome.accuracy["keypoints_only_height_m"] < 2.0 and outcome.accuracy["keypoints_only_height_sd_m"] > 0

    (release,) = (tmp_path / "out" / "release").glob("*/*")
    assert json.loads((release / "manifest.json").read_text())["subjects"] == [entry.subject_id]
    card = (release / "README.md").read_text(encoding="utf-8")
    assert "Release gates switched off" in card and DEMO_SWITCHED_OFF[SwitchableGate.REIDENTIFICATION] in card
    assert verify_release(release) == []
