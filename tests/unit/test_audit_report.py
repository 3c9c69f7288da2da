"""Reports: gates, completeness, per-subject decisions, the release section, the JSON schema and
the HTML page (also in headless Chromium, desktop and phone width); and the mesh-video agreement
helpers behind them."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from anonymizer.audit.fidelity import angle_correlation, group_hits, limb_angles
from anonymizer.audit.html import render_html
from anonymizer.audit.records import (
    REPORT_VERSION,
    ActionPreservation,
    ActionScores,
    ClipAudit,
    Interval,
    LinkageResult,
    PixelLeakAudit,
    PrivacyAudit,
    ReidAudit,
    Scenario,
    TrackAudit,
)
from anonymizer.audit.config import AuditConfig, GateConfig, SwitchableGate
from anonymizer.audit.report import AGREEMENT_GATE, ANGLE_GATE, build_full_report, build_run_report, released_subjects
from anonymizer.core.records import NUM_KEYPOINTS, Person2D
from anonymizer.package.config import GateCheck
from anonymizer.package.gate import GateDecision
from anonymizer.pipeline.config import PipelineConfig

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"


def validate_record(name: str, payload: dict, folder: Path) -> list[str]:
    """Problems of ``payload`` under the committed schema of this report version."""
    import json

    import jsonschema

    schema = json.loads((folder / f"{name}-{REPORT_VERSION}.schema.json").read_text(encoding="utf-8"))
    return [e.message for e in jsonschema.Draft202012Validator(schema).iter_errors(payload)]
CONFIG = PipelineConfig()
RUN_ONLY = PipelineConfig(audit=AuditConfig(gates=GateConfig(switched_off={
    SwitchableGate.ACTION_PRESERVATION: "tested elsewhere", SwitchableGate.REIDENTIFICATION: "one clip"
})))


def _admitted(*subjects, refused=()):
    """(clip id, package gate decision) per subject: clip c<n> for subject s<n>."""
    out = [(f"c{s[1:]}", GateDecision(track_id=0, subject_id=s, released=True, failed=[], waived=[], reasons=[])) for s in subjects]
    out += [
        (f"c{s[1:]}", GateDecision(track_id=0, subject_id=s, released=False, failed=[GateCheck.CONSENT], waived=[], reasons=["no consent record"]))
        for s in refused
    ]
    return out


def _leak(compared=True, passed=True):
    return PixelLeakAudit(
        frames_checked=10, source_compared=compared, worst_unexplained_fraction=0.001, worst_unexplained_region_px=12,
        worst_source_similarity=0.1 if compared else None, failing_frames=[], failing_frame_count=0,
        problems=[] if compared else ["10 of 10 frame(s) not compared with a source frame"], passed=passed and compared,
    )


def _clip(clip_id, subject, pck=0.9, compared=True):
    track = TrackAudit(
        track_id=0, subject_id=subject, frames_compared=10, redetected_fraction=1.0, pck_005=pck - 0.1, pck_010=pck,
        pck_010_by_group={"elbows": 0.8, "knees": 1.0}, angle_correlation={"left_elbow": 0.9, "right_knee": None},
        passed=pck >= 0.7,
    )
    leak = _leak(compared)
    return ClipAudit(clip_id=clip_id, frames=10, tracks=[track], mesh_video_audio_streams=0, mesh_video_codec="h264", pixel_leak=leak, passed=track.passed and leak.passed)


PRIVACY = PrivacyAudit(scanned_files=3, scanned_bytes=100, findings=[], audio_streams_in_outputs=0, passed=True)


def _iv(m):
    return Interval(mean=m, low=m - 3, high=m + 3, n=4)


def _action(same=None, real=True):
    """Scores as a real describer and judge gave them (``real=False``: as the shipped fakes did)."""
    scen = {Scenario.FLOOR: _iv(43.3), Scenario.SAME_ACTION_OTHER_CHILD: _iv(55.0), Scenario.SAME_CHILD: _iv(60.0), Scenario.CEILING: _iv(75.6)}
    scores = ActionScores(scenarios=scen, normalised_preservation=Interval(mean=0.517, low=0.4, high=0.6, n=4))
    names = ("openai-chat/Qwen/Qwen2.5-VL-7B-Instruct", "embedding-minilm/all-MiniLM-L6-v2") if real else ("fake-motion/frame-differences-v1", "fake-overlap/jaccard-words-v1")
    return ActionPreservation(
        describer=names[0], judge=names[1], clips=2, overall=scores, per_action={"wave": scores},
        per_clip_same_child=same or {"c1": 70.0, "c2": 45.0}, failures=[], complete=True, stand_ins=[] if real else list(names),
    )


def _reid(top1_after=0.5):
    return ReidAudit(
        mitigation="age_band",
        before=[LinkageResult(features="shape", probes=2, top1=1.0, chance=0.5)],
        after=[LinkageResult(features="shape", probes=2, top1=top1_after, chance=0.5)],
        kinematic_cost_mpjpe_mm=12.0, kinematic_cost_pck_010=-0.02, reidentified_subjects=[],
    )


def test_pipeline_report_is_incomplete_without_the_source_comparison():
    report = build_run_report(RUN_ONLY, [_clip("c1", "s1", compared=False)], 0, PRIVACY, _admitted("s1"))
    assert not report.complete and not report.passed
    assert report.missing == ["clip c1: rendered frames not compared with the source"]
    ok = build_run_report(RUN_ONLY, [_clip("c1", "s1")], 0, PRIVACY, _admitted("s1"))
    assert ok.complete and ok.passed and released_subjects(ok) == {"s1"}
    assert not build_run_report(RUN_ONLY, [], 0, PRIVACY).passed


def test_a_report_that_releases_nobody_does_not_pass():
    nobody = build_run_report(RUN_ONLY, [_clip("c1", "s1")], 0, PRIVACY, _admitted(refused=["s1"]))
    assert nobody.complete and not nobody.passed and released_subjects(nobody) == set()
    (entry,) = nobody.release
    assert not entry.released and entry.decided_by == ["release gate: no consent record"]
    assert not build_run_report(RUN_ONLY, [_clip("c1", "s1")], 0, PRIVACY).passed  # no decision at all


def test_a_privacy_finding_releases_nobody_in_either_report():
    from anonymizer.audit.records import LeakFinding

    leaked = PRIVACY.model_copy(update={"findings": [LeakFinding(file="release/x/README.md", what="source name")], "passed": False})
    audio = PRIVACY.model_copy(update={"audio_streams_in_outputs": 1, "passed": False})
    for privacy, what in ((leaked, "source name"), (audio, "audio streams")):
        report = build_run_report(RUN_ONLY, [_clip("c1", "s1")], 0, privacy, _admitted("s1"))
        assert not report.passed and released_subjects(report) == set()
        (entry,) = report.release
        assert not entry.released and entry.decided_by[-1].startswith("privacy scan:") and what in entry.decided_by[-1]
    # Nothing found: the same subject is released.
    assert released_subjects(build_run_report(RUN_ONLY, [_clip("c1", "s1")], 0, PRIVACY, _admitted("s1"))) == {"s1"}
    # The full report too: a subject every gate passes is kept out by the scan.
    labelled = {("c1", "s1"): "wave"}
    full = build_full_report(CONFIG, [_clip("c1", "s1")], 0, PRIVACY, _action({"c1": 70.0}), _reid(0.5), labelled, decisions=_admitted("s1"))
    assert released_subjects(full) == {"s1"}
    full = build_full_report(CONFIG, [_clip("c1", "s1")], 0, leaked, _action({"c1": 70.0}), _reid(0.5), labelled, decisions=_admitted("s1"))
    assert released_subjects(full) == set() and not full.passed


def test_a_run_with_the_action_and_reid_gates_on_releases_nobody_and_says_why():
    report = build_run_report(CONFIG, [_clip("c1", "s1")], 0, PRIVACY, _admitted("s1"))
    assert not report.passed and not report.complete and released_subjects(report) == set()
    (entry,) = report.release
    assert any(d.startswith("normalised action preservation") for d in entry.decided_by)
    assert any(d.startswith("re-identification") for d in entry.decided_by)
    assert any("anonymizer audit" in m for m in report.missing)
    one_off = PipelineConfig(audit=AuditConfig(gates=GateConfig(switched_off={SwitchableGate.ACTION_PRESERVATION: "no model here"})))
    (entry,) = build_run_report(one_off, [_clip("c1", "s1")], 0, PRIVACY, _admitted("s1")).release
    assert not entry.released and [d for d in entry.decided_by if "action" in d] == []
    assert build_run_report(one_off, [_clip("c1", "s1")], 0, PRIVACY).switched_off[0].reason == "no model here"
    html = render_html(build_run_report(one_off, [_clip("c1", "s1")], 0, PRIVACY, _admitted("s1")), {})
    assert '<p class="off">Action preservation was not measured: its gate is switched off (no model here).</p>' in html
    assert '<p class="fail">Re-identification was not measured in this report.</p>' in html  # on, and unmeasured


def test_switching_a_gate_off_needs_a_reason():
    with pytest.raises(ValueError, match="need a reason"):
        GateConfig(switched_off={SwitchableGate.REIDENTIFICATION: "  "})


def test_full_report_decides_per_subject():
    clips = [_clip("c1", "s1"), _clip("c2", "s2", pck=0.5)]
    report = build_full_report(
        CONFIG, clips, 0, PRIVACY, _action(), _reid(), {("c1", "s1"): "wave", ("c2", "s2"): "wave"}, decisions=_admitted("s1", "s2")
    )
    by_subject = {s.subject_id: s for s in report.subjects}
    assert by_subject["s1"].passed
    failed = {g.name for g in by_subject["s2"].gates if not g.passed}
    # s2: agreement 0.5 < 0.7, and (45 - 43.3) / (75.6 - 43.3) = 0.05 < 0.5
    assert failed == {AGREEMENT_GATE, "normalised action preservation"}
    # The release section: s1 released, s2 kept out by exactly its failed gates.
    release = {e.subject_id: e for e in report.release}
    assert release["s1"].released and release["s1"].decided_by == []
    assert not release["s2"].released and set(release["s2"].decided_by) == failed
    preservation = next(g for g in by_subject["s1"].gates if g.name == "normalised action preservation")
    assert preservation.value == pytest.approx((70 - 43.3) / (75.6 - 43.3))
    assert report.complete and not report.passed


def test_full_report_fails_on_re_identification_above_chance_and_on_missing_scores():
    clips = [_clip("c1", "s1")]
    labelled = {("c1", "s1"): "wave"}
    assert build_full_report(CONFIG, clips, 0, PRIVACY, _action({"c1": 70.0}), _reid(0.5), labelled, decisions=_admitted("s1")).passed
    linked = build_full_report(CONFIG, clips, 0, PRIVACY, _action({"c1": 70.0}), _reid(1.0), labelled, decisions=_admitted("s1"))
    assert not linked.passed and any(not g.passed and "re-identification" in g.name for g in linked.gates)
    assert released_subjects(linked) == set()  # the re-identification gate keeps the subject out of the release
    incomplete = build_full_report(CONFIG, clips, 0, PRIVACY, None, _reid(), labelled)
    assert not incomplete.complete and not incomplete.passed and "action preservation" in incomplete.missing


def test_reports_validate_under_the_committed_schema():
    full = build_full_report(CONFIG, [_clip("c1", "s1")], 0, PRIVACY, _action({"c1": 70.0}), _reid(), {("c1", "s1"): "wave"})
    assert validate_record("audit-report", full.model_dump(mode="json"), SCHEMAS) == []
    pipeline = build_run_report(CONFIG, [_clip("c1", "s1")], 0, PRIVACY).model_dump(mode="json")
    assert validate_record("audit-report", pipeline, SCHEMAS) == []
    assert validate_record("clip-audit", pipeline["clips"][0], SCHEMAS) == []
    pipeline["clips"][0]["pixel_leak"]["passed"] = "yes"
    assert validate_record("audit-report", pipeline, SCHEMAS)


def test_html_is_self_contained_with_plots_and_mesh_thumbnails():
    report = build_full_report(
        CONFIG, [_clip("c1", "s1")], 0, PRIVACY, _action({"c1": 70.0}, real=True), _reid(), {("c1", "s1"): "wave"}, decisions=_admitted("s1")
    )
    mesh_frame = np.full((90, 160, 3), 235, dtype=np.uint8)
    html = render_html(report, {"c1": [mesh_frame, mesh_frame]})
    images = re.findall(r'<img [^>]*src="([^"]+)"', html)
    plots = [s for s in images if s.startswith("data:image/png;base64,")]
    thumbs = [s for s in images if s.startswith("data:image/jpeg;base64,")]
    assert len(plots) == 5 and len(thumbs) == 2 and len(images) == 7
    assert f'data-images-expected="{len(images)}"' in html
    assert not re.search(r'(src|href)="(https?:|//|file:)', html)
    assert "PASS" in html and "s1" in html


def _person(points):
    kp = [(0.0, 0.0, 0.0)] * NUM_KEYPOINTS
    for index, (x, y) in points.items():
        kp[index] = (x, y, 1.0)
    return Person2D(box=(0, 0, 100, 100), score=1.0, keypoints=kp)


def test_group_hits_and_limb_angles():
    straight = _person({5: (0, 0), 7: (0, 10), 9: (0, 20), 11: (0, 30)})
    bent = _person({5: (0, 0), 7: (0, 10), 9: (10, 10), 11: (0, 30)})
    assert limb_angles(straight, 0.3)["left_elbow"] == pytest.approx(np.pi)
    assert limb_angles(bent, 0.3)["left_elbow"] == pytest.approx(np.pi / 2)
    assert np.isnan(limb_angles(straight, 0.3)["right_elbow"])
    hits = group_hits(straight, bent, 0.1, 0.3)
    assert hits["shoulders"] == (1, 1) and hits["wrists"] == (1, 0)
    assert group_hits(straight, None, 0.1, 0.3)["elbows"] == (1, 0)


def test_angle_correlation_needs_motion_and_frames():
    t = np.linspace(0, 2 * np.pi, 30)
    assert angle_correlation(np.sin(t), np.sin(t) * 0.8 + 0.1) == pytest.approx(1.0)
    assert angle_correlation(np.sin(t), -np.sin(t)) == pytest.approx(-1.0)
    assert angle_correlation(np.full(30, 1.0), np.sin(t)) is None
    assert angle_correlation(np.sin(t[:3]), np.sin(t[:3])) is None


@pytest.mark.parametrize("n_frames,stride", [(0, 1), (20, 1), (119, 1), (120, 2), (179, 2), (180, 3), (135_000, 3)])
def test_the_re_detection_stride_keeps_a_short_clip_whole(n_frames, stride):
    from anonymizer.audit.stage import redetect_stride

    config = AuditConfig()
    assert (config.redetect_every, config.redetect_min_frames) == (3, 60)
    assert redetect_stride(n_frames, config) == stride
    assert redetect_stride(n_frames, config.model_copy(update={"redetect_every": 1})) == 1
