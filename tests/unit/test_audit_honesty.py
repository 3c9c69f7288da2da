"""What an ethics reviewer reads is what was measured: a fake adapter never passes, the report's
release section and the release decide alike, the mesh-video agreement is not called accuracy,
and nothing unmeasured looks measured. The HTML page is checked in headless Chromium at desktop
and phone width, with screenshots."""

from __future__ import annotations

import json
import re
from itertools import product
from pathlib import Path

import numpy as np
import pytest

from anonymizer.audit.action import ActionClip, measure_action_preservation
from anonymizer.audit.adapters import CallPolicy, FunctionDescriber, ReliableDescriber, ReliableJudge
from anonymizer.audit.adapters.base import Judgement, is_stand_in
from anonymizer.audit.adapters.fake import content_words
from anonymizer.audit.adapters.registry import load_describer, load_judge
from anonymizer.audit.config import ActionConfig, AdapterConfig, AuditConfig, GateConfig, SwitchableGate
from anonymizer.audit.html import NOT_MEASURED, action_figures, kinematic_figures, reid_figures, render_html
from anonymizer.audit.records import (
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
from anonymizer.audit.report import (
    AGREEMENT_GATE,
    ANGLE_GATE,
    REID_RISE_GATE,
    build_full_report,
    build_run_report,
    released_subjects,
    track_gates,
)
from anonymizer.audit.review import reliable_adapters
from anonymizer.package.config import GateCheck
from anonymizer.package.gate import GateDecision, release_disagreement
from anonymizer.pipeline.config import PipelineConfig, load_pipeline
from chromium import browse, filled_rows

REPO = Path(__file__).resolve().parents[2]
CONFIG = PipelineConfig()
PRIVACY = PrivacyAudit(scanned_files=3, scanned_bytes=100, findings=[], audio_streams_in_outputs=0, passed=True)
QWEN = "Qwen/Qwen2.5-VL-7B-Instruct"


def _leak():
    return PixelLeakAudit(
        frames_checked=10, source_compared=True, worst_unexplained_fraction=0.001, worst_unexplained_region_px=12,
        worst_source_similarity=0.1, failing_frames=[], failing_frame_count=0, problems=[], passed=True,
    )


def _clip(clip_id, subject, pck=0.9, angles=None, groups=None):
    angles = {"left_elbow": 0.9, "right_knee": None} if angles is None else angles
    track = TrackAudit(
        track_id=0, subject_id=subject, frames_compared=10, redetected_fraction=1.0, pck_005=max(pck - 0.1, 0.0), pck_010=pck,
        pck_010_by_group={"elbows": 0.8, "knees": None} if groups is None else groups, angle_correlation=angles, passed=pck >= 0.7,
    )
    return ClipAudit(clip_id=clip_id, frames=10, tracks=[track], mesh_video_audio_streams=0, mesh_video_codec="h264", pixel_leak=_leak(), passed=track.passed)


def _iv(m):
    return Interval(mean=m, low=m - 3, high=m + 3, n=4)


def _action(same, stand_ins=(), missing=None):
    scen = {Scenario.FLOOR: _iv(43.3), Scenario.SAME_ACTION_OTHER_CHILD: _iv(55.0), Scenario.SAME_CHILD: _iv(60.0), Scenario.CEILING: _iv(75.6)}
    if missing is not None:
        scen[missing] = None
    scores = ActionScores(scenarios=scen, normalised_preservation=Interval(mean=0.6, low=0.5, high=0.7, n=4))
    describer = stand_ins[0] if stand_ins else "openai-chat/" + QWEN
    return ActionPreservation(
        describer=describer, judge="embedding-minilm/all-MiniLM-L6-v2", clips=len(same), overall=scores,
        per_action={"wave": scores}, per_clip_same_child=same, failures=[], complete=missing is None, stand_ins=list(stand_ins),
    )


def _reid(before=1.0, after=0.5, chance=0.5, motion=None):
    rows_before = [LinkageResult(features="shape", probes=4, top1=before, chance=chance)]
    rows_after = [LinkageResult(features="shape", probes=4, top1=after, chance=chance)]
    if motion is not None:
        rows_before.append(LinkageResult(features="motion", probes=4, top1=motion, chance=chance))
        rows_after.append(LinkageResult(features="motion", probes=4, top1=motion, chance=chance))
    return ReidAudit(mitigation="age_band", before=rows_before, after=rows_after, kinematic_cost_mpjpe_mm=12.0, kinematic_cost_pck_010=-0.02, reidentified_subjects=[])


def _decision(subject, released=True):
    if released:
        return GateDecision(track_id=0, subject_id=subject, released=True, failed=[], waived=[], reasons=[])
    return GateDecision(track_id=0, subject_id=subject, released=False, failed=[GateCheck.CONSENT], waived=[], reasons=["no consent record"])


def _unmeasured(clip: ClipAudit) -> ClipAudit:
    """``clip`` with its track never seen on the mesh video (no frame compared: nothing measured)."""
    track = clip.tracks[0].model_copy(update={"frames_compared": 0, "pck_005": 0.0, "pck_010": 0.0, "redetected_fraction": 0.0,
                                              "angle_correlation": {}, "pck_010_by_group": {}, "passed": False})
    return clip.model_copy(update={"tracks": [track], "passed": False})


def _full(action, reid, subjects=("s1",), config=CONFIG, pck=None, admitted=None, unmeasured=()):
    clips = [_clip(f"c{s[1:]}", s, pck=(pck or {}).get(s, 0.9)) for s in subjects]
    clips = [_unmeasured(c) if c.tracks[0].subject_id in unmeasured else c for c in clips]
    labelled = {(f"c{s[1:]}", s): "wave" for s in subjects}
    admitted = set(subjects) if admitted is None else admitted
    decisions = [(f"c{s[1:]}", _decision(s, s in admitted)) for s in subjects]
    return build_full_report(config, clips, 0, PRIVACY, action, reid, labelled, decisions=decisions)


# --- no fake passes as real -----------------------------------------------------------------------


def test_a_fake_adapter_names_its_own_model_and_is_a_stand_in():
    describer = load_describer(AdapterConfig(adapter="fake-motion", model=QWEN))
    judge = load_judge(AdapterConfig(adapter="fake-overlap", model="gpt-4o"))
    assert describer.model == "frame-differences-v1" and judge.model == "jaccard-words-v1"
    assert is_stand_in(describer) and is_stand_in(judge) and is_stand_in(ReliableDescriber(describer, CallPolicy()))
    assert is_stand_in(FunctionDescriber(lambda f, p: "x"))
    assert not is_stand_in(_RealLookingJudge())
    # `anonymizer audit --describer fake-motion` swaps the adapter of the pipeline's describer and
    # keeps its model name (Qwen): what measures is still the fake, and it says so.
    pipeline = load_pipeline(REPO / "pipelines" / "default.toml")
    action = pipeline.audit.action
    assert action.describer.model == QWEN
    action = action.model_copy(update={"describer": action.describer.model_copy(update={"adapter": "fake-motion"})})
    config = pipeline.model_copy(update={"audit": pipeline.audit.model_copy(update={"action": action})})
    reliable, _ = reliable_adapters(config, None)
    assert f"{reliable.name}/{reliable.model}" == "fake-motion/frame-differences-v1" and is_stand_in(reliable)


class _RealLookingJudge:
    """A judge that does not say it is a fake (as a lab's model adapter would not)."""

    name = "lab-judge"
    model = "lab-v1"

    def judge(self, first: str, second: str, prompt: str) -> Judgement:
        a, b = content_words(first), content_words(second)
        return Judgement(100.0 * len(a & b) / max(len(a | b), 1), "overlap")


def _texts(frames, prompt):
    clip, kind = frames[0].decode().split("-")
    action = {"c1": "wave", "c2": "walk", "c3": "wave", "c4": "walk"}[clip]
    words = {"wave": "stands raises right arm waves hand side", "walk": "walks forward legs swing arms step"}[action]
    return f"The figure {words}{' slightly stiff' if kind == 'mesh' else ''}."


def test_scores_from_a_stand_in_never_make_the_decision_pass():
    specs = [("c1", "wave", "P1"), ("c2", "walk", "P1"), ("c3", "wave", "P2"), ("c4", "walk", "P2")]
    clips = [ActionClip(c, f"s{c[1:]}", a, p, [c.encode() + b"-orig"], [c.encode() + b"-mesh"]) for c, a, p in specs]
    config = ActionConfig(repeats=2, bootstrap_samples=200)
    judge = ReliableJudge(_RealLookingJudge(), CallPolicy())
    fake = measure_action_preservation(clips, ReliableDescriber(FunctionDescriber(_texts), CallPolicy()), judge, config)
    assert fake.complete and fake.stand_ins == ["function/function"]
    subjects = ("s1", "s2", "s3", "s4")
    real = fake.model_copy(update={"stand_ins": []})
    reid = _reid(before=0.5, after=0.5, chance=0.5)
    assert _full(real, reid, subjects).decision == "PASS"  # the same scores from a model would pass
    report = _full(fake, reid, subjects)
    assert report.decision == "DRY RUN" and not report.passed and report.stand_ins == ["function/function"]
    assert released_subjects(report) == set()  # no subject is released on a stand-in's score
    for subject in report.subjects:
        (action_gate,) = [g for g in subject.gates if g.name.startswith("normalised action preservation")]
        assert not action_gate.passed and action_gate.value is None and "stand-in" in action_gate.name
    html = render_html(report, {})
    assert html.count('class="banner"') == 2 and "<title>DRY RUN" in html
    assert re.search(r'class="decision dryrun">DRY RUN<', html) and not re.search(r'class="decision[^"]*">PASS<', html)


# --- the report says who is released, and the release obeys it -----------------------------------


@pytest.mark.parametrize("off", [frozenset(), frozenset({SwitchableGate.ACTION_PRESERVATION}), frozenset(SwitchableGate)])
def test_the_release_section_follows_every_gate_and_the_package_gate(off):
    config = PipelineConfig(audit=AuditConfig(gates=GateConfig(switched_off={g: "tested here" for g in off})))
    for admitted, pck, same, top1 in product((True, False), (0.9, 0.5), (70.0, 45.0), (0.5, 1.0)):
        report = _full(_action({"c1": same}), _reid(after=top1), ("s1",), config, {"s1": pck}, {"s1"} if admitted else set())
        (entry,) = report.release
        (subject,) = report.subjects
        action_ok = same == 70.0 or SwitchableGate.ACTION_PRESERVATION in off
        reid_ok = top1 == 0.5 or SwitchableGate.REIDENTIFICATION in off
        expected = admitted and pck == 0.9 and action_ok and reid_ok
        assert entry.released == expected, (admitted, pck, same, top1, entry)
        assert entry.released == (admitted and subject.passed)
        assert set(entry.decided_by) >= {g.name for g in subject.gates if not g.passed}
        assert report.passed == expected  # a PASS always releases someone, and a FAIL subject never is
        assert [s.gate for s in report.switched_off] == sorted(g.value for g in off)
        if entry.released:  # a release past switched-off gates says they were not checked
            html = render_html(report, {})
            cell = re.search(r'<td data-label="decided by">(.*?)</td>', html).group(1)
            names = ", ".join(g.value.replace("_", " ") for g in sorted(off, key=lambda g: g.value))
            assert cell == ("every gate passed" + (f" (switched off, not checked: {names})" if off else ""))


def test_an_unlabelled_fitted_subject_is_released_only_with_the_action_gate_off():
    clips = [_clip("c1", "s1")]
    decisions = [("c1", _decision("s1")), ("c1", _decision("s9"))]
    report = build_full_report(CONFIG, clips, 0, PRIVACY, _action({"c1": 70.0}), _reid(), {("c1", "s1"): "wave"}, decisions=decisions)
    assert released_subjects(report) == {"s1"}
    off = PipelineConfig(audit=AuditConfig(gates=GateConfig(switched_off={SwitchableGate.ACTION_PRESERVATION: "not labelled"})))
    clips = [ClipAudit.model_validate({**clips[0].model_dump(), "tracks": [clips[0].tracks[0].model_dump(), {**clips[0].tracks[0].model_dump(), "track_id": 1, "subject_id": "s9"}]})]
    report = build_full_report(off, clips, 0, PRIVACY, _action({"c1": 70.0}), _reid(), {("c1", "s1"): "wave"}, decisions=decisions)
    assert released_subjects(report) == {"s1", "s9"}


def test_a_subject_in_two_clips_is_judged_in_each_and_released_all_or_none(tmp_path):
    """A roster child keeps one pseudonym across its clips: each clip is a row of the report, and
    one failing clip (here action preservation) keeps the subject out of the release entirely,
    since the release admits subjects, not sessions."""
    clips = [_clip("c1", "s1"), _clip("c2", "s1"), _clip("c3", "s2")]
    labelled = {("c1", "s1"): "wave", ("c2", "s1"): "walk", ("c3", "s2"): "wave"}
    decisions = [("c1", _decision("s1")), ("c2", _decision("s1")), ("c3", _decision("s2"))]
    good = {"c1": 70.0, "c2": 70.0, "c3": 70.0}
    report = build_full_report(CONFIG, clips, 0, PRIVACY, _action(good), _reid(before=0.5, after=0.5), labelled, decisions=decisions)
    assert [(s.subject_id, s.clip_id, s.action) for s in report.subjects] == [("s1", "c1", "wave"), ("s1", "c2", "walk"), ("s2", "c3", "wave")]
    assert released_subjects(report) == {"s1", "s2"} and report.passed
    assert ">2 of 2 fitted subject(s) released (3 of 3 sessions).<" in render_html(report, {})

    report = build_full_report(CONFIG, clips, 0, PRIVACY, _action({**good, "c2": 45.0}), _reid(before=0.5, after=0.5), labelled, decisions=decisions)
    rows = {(s.subject_id, s.clip_id): s.passed for s in report.subjects}
    assert rows == {("s1", "c1"): True, ("s1", "c2"): False, ("s2", "c3"): True}  # the walk's failure is not hidden by the wave
    entries = {(e.subject_id, e.clip_id): e for e in report.release}
    assert not entries[("s1", "c2")].released and "normalised action preservation" in entries[("s1", "c2")].decided_by
    assert not entries[("s1", "c1")].released
    assert entries[("s1", "c1")].decided_by == ["kept out in clip c2 (a subject's sessions are released all or none)"]
    assert released_subjects(report) == {"s2"} and entries[("s2", "c3")].released
    assert ">1 of 2 fitted subject(s) released (1 of 3 sessions).<" in render_html(report, {})

    # The release is checked by session: one holding a session the report did not release disagrees.
    def release_of(held: dict[str, list[str]]) -> Path:
        folder = tmp_path / "-".join(f"{s}{len(c)}" for s, c in held.items())
        for subject, sessions in held.items():
            (folder / "subjects" / subject).mkdir(parents=True)
            document = {"subject_id": subject, "sessions": [{"session_id": c} for c in sessions]}
            (folder / "subjects" / subject / "subject.json").write_text(json.dumps(document))
        (folder / "manifest.json").write_text(json.dumps({"subjects": sorted(held)}))
        return folder

    assert release_disagreement(report, release_of({"s2": ["c3"]})) == []
    assert release_disagreement(report, release_of({"s1": ["c1", "c2"], "s2": ["c3"]})) == [
        "subject s1 is in the release, but the report does not release it"
    ]
    both = build_full_report(CONFIG, clips, 0, PRIVACY, _action(good), _reid(before=0.5, after=0.5), labelled, decisions=decisions)
    assert release_disagreement(both, release_of({"s1": ["c1"], "s2": ["c3", "c4"]})) == [
        "session c4 of subject s2 is in the release, but the report does not release it",
        "session c2 of subject s1 is released by the report, but not in the release",
    ]
    assert release_disagreement(both, None) == [
        "subject s1 is released by the report, but not in the release", "subject s2 is released by the report, but not in the release"
    ]


def test_a_subject_whose_clip_was_not_packaged_is_listed_as_not_released():
    clips = [_clip("c1", "s1"), _clip("c2", "s2")]
    labelled = {("c1", "s1"): "wave", ("c2", "s2"): "wave"}
    report = build_full_report(CONFIG, clips, 0, PRIVACY, _action({"c1": 70.0, "c2": 70.0}), _reid(before=0.5), labelled,
                               decisions=[("c1", _decision("s1"))])
    assert all(s.passed for s in report.subjects)
    assert [(e.subject_id, e.released, e.decided_by) for e in report.release] == [
        ("s1", True, []), ("s2", False, ["release gate: no decision (its clip has no complete package output)"])
    ]
    assert released_subjects(report) == {"s1"}


# --- name what is measured ------------------------------------------------------------------------


def test_the_reviewer_reads_agreement_with_the_fit_not_accuracy():
    report = _full(_action({"c1": 70.0}), _reid())
    names = [g.name for g in report.subjects[0].gates]
    assert AGREEMENT_GATE in names and ANGLE_GATE in names
    assert all("not accuracy" in n for n in names if "agreement" in n)
    html = render_html(report, {})
    assert "Mesh-video agreement with the fit (not accuracy)" in html and "<b>not accuracy</b>" in html
    assert "accuracy against ground truth is what <code>anonymizer eval</code> measures" in html
    assert "Kinematic fidelity" not in html and "PCK@0.1 of re-detected keypoints" not in html
    titles = [fig.axes[0].get_title() for _, fig in kinematic_figures(report)]
    assert all("not accuracy" in t for t in titles)
    card = (REPO / "release" / "README.md.tmpl").read_text()
    assert "this is not accuracy" in card and "kinematic-fidelity" not in card
    assert "not accuracy" in TrackAudit.model_fields["pck_010"].description


# --- nothing looks measured when it is not ------------------------------------------------------


def _texts_of(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes for t in ax.texts]


def test_plots_say_not_measured_and_tell_r_0_from_no_correlation():
    clips = [_clip("c1", "s1", angles={"left_knee": 0.0, "right_knee": None}, groups={"knees": 0.0, "elbows": None})]
    report = build_run_report(CONFIG, clips, 0, PRIVACY)
    (_, agreement), (_, angles) = kinematic_figures(report)
    assert _texts_of(angles).count(NOT_MEASURED) == 1 and _texts_of(agreement).count(NOT_MEASURED) == 1
    # r = 0 is drawn (a dot on the zero line), no correlation is not.
    dots = np.concatenate([c.get_offsets() for c in angles.axes[0].collections])
    assert len(dots) == 1 and dots[0][1] == 0.0
    empty = build_run_report(CONFIG, [_clip("c1", "s1", angles={}, groups={})], 0, PRIVACY)
    assert all(_texts_of(fig) == [NOT_MEASURED] for _, fig in kinematic_figures(empty))
    action = _action({"c1": 70.0}, missing=Scenario.SAME_ACTION_OTHER_CHILD)
    (_, scenarios), _ = action_figures(_full(action, _reid()))
    assert _texts_of(scenarios) == [NOT_MEASURED]
    unmeasured = _reid().model_copy(update={"after": [LinkageResult(features="shape", probes=0, top1=None, chance=None)]})
    ((_, linkage),) = reid_figures(_full(_action({"c1": 70.0}), unmeasured))
    assert NOT_MEASURED in _texts_of(linkage)


def _outside_slots(fig) -> list[float]:
    """x of each "not measured" slot drawn outside its axes (one written over the axis or cut off)."""
    out = []
    for ax in fig.axes:
        low, high = ax.get_xlim()
        out += [t.get_position()[0] for t in ax.texts if t.get_text() == NOT_MEASURED and t.get_transform() != ax.transAxes
                and not low < t.get_position()[0] < high]
    return out


def test_an_unmeasured_slot_at_either_end_of_a_plot_is_inside_it():
    edges = {"a_first": None, "m_middle": 0.5, "z_last": None}
    clips = [_clip("c1", "s1", angles=edges, groups=edges), _clip("c2", "s1", angles=edges, groups=edges)]
    report = build_run_report(CONFIG, clips, 0, PRIVACY)
    figures = [fig for _, fig in kinematic_figures(report)]
    assert [_texts_of(f).count(NOT_MEASURED) for f in figures] == [4, 4] and all(_outside_slots(f) == [] for f in figures)
    # One subject in two clips: the legend tells the clips apart.
    assert [t.get_text() for t in figures[0].axes[0].get_legend().get_texts()] == ["s1 (c1)", "s1 (c2)"]
    action = _action({"c1": 70.0}, missing=Scenario.FLOOR)
    action = action.model_copy(update={"overall": action.overall.model_copy(update={"scenarios": {**action.overall.scenarios, Scenario.CEILING: None}})})
    (_, scenarios), _ = action_figures(_full(action, _reid()))
    assert _texts_of(scenarios).count(NOT_MEASURED) == 2 and _outside_slots(scenarios) == []
    unmeasured = _reid().model_copy(update={"before": [LinkageResult(features="shape", probes=0, top1=None, chance=None)],
                                            "after": [LinkageResult(features="shape", probes=0, top1=None, chance=None)]})
    ((_, linkage),) = reid_figures(_full(_action({"c1": 70.0}), unmeasured))
    assert _texts_of(linkage).count(NOT_MEASURED) == 2 and _outside_slots(linkage) == []


def test_the_page_says_not_measured_where_nothing_was_measured():
    track = _clip("c1", "s1").tracks[0].model_copy(update={"frames_compared": 0, "pck_005": 0.0, "pck_010": 0.0, "redetected_fraction": 0.0,
                                                           "angle_correlation": {}, "pck_010_by_group": {}, "passed": False})
    leak = _leak().model_copy(update={"frames_checked": 0, "source_compared": False, "worst_unexplained_fraction": 0.0,
                                      "worst_unexplained_region_px": 0, "worst_source_similarity": None, "passed": False})
    clip = _clip("c1", "s1").model_copy(update={"tracks": [track], "pixel_leak": leak, "passed": False})
    unmeasured = _reid().model_copy(update={"after": [LinkageResult(features="shape", probes=0, top1=None, chance=None)], "kinematic_cost_mpjpe_mm": None})
    report = build_full_report(CONFIG, [clip], 0, PRIVACY, _action({"c1": 70.0}), unmeasured, {("c1", "s1"): "wave"}, decisions=[("c1", _decision("s1"))])
    html = render_html(report, {})
    (agreement,) = re.findall(r'<tr class="track">(.*?)</tr>', html, flags=re.S)
    (pixels,) = re.findall(r'<tr class="clip">(.*?)</tr>', html, flags=re.S)
    assert agreement.count("not measured") == 4 and "0.00" not in agreement and "0 %" not in agreement
    assert pixels.count("not measured") == 3 and "0.0000" not in pixels
    assert "n/a" not in html and "not measured mm" not in html
    empty = render_html(build_run_report(CONFIG, [clip.model_copy(update={"tracks": []})], 0, PRIVACY), {})
    assert "not measured</span>: no fitted track was audited" in empty


def test_a_limb_with_r_0_fails_the_default_gate_and_no_correlation_is_not_r_0():
    assert GateConfig().min_angle_correlation == 0.3
    assert load_pipeline(REPO / "pipelines" / "default.toml").audit.gates.min_angle_correlation == 0.3
    audit = AuditConfig()
    knee_at_zero = _clip("c1", "s1", angles={"left_knee": 0.0}).tracks[0]
    (zero,) = [g for g in track_gates(knee_at_zero, audit) if g.name == ANGLE_GATE]
    assert zero.value == 0.0 and not zero.passed
    still = _clip("c1", "s1", angles={"left_knee": None}).tracks[0]
    assert [g.name for g in track_gates(still, audit)] == [AGREEMENT_GATE]  # nothing measured: no r, no pass on r
    html = render_html(build_run_report(CONFIG, [_clip("c1", "s1", angles={"left_knee": None})], 0, PRIVACY), {})
    assert '<span class="nm">not measured</span>' in html


def test_a_mitigation_that_raises_re_identification_is_flagged_and_fails():
    # age band moved shape top-1 from 0.25 to 0.50, chance 0.33: within 0.25 of chance, yet worse.
    reid = _reid(before=0.25, after=0.50, chance=1 / 3, motion=0.25)
    report = _full(_action({"c1": 70.0}), reid)
    gates = {g.name: g for g in report.subjects[0].gates}
    assert gates["re-identification after mitigation: top-1 above chance (shape)"].passed  # the old gate alone passed it
    assert not gates[f"{REID_RISE_GATE} (shape)"].passed and gates[f"{REID_RISE_GATE} (motion)"].passed
    assert report.flags == ["the age_band mitigation raised re-identification from shape: top-1 0.25 -> 0.50, chance 0.33"]
    assert not report.passed and released_subjects(report) == set()
    assert "Flagged: the age_band mitigation raised" in render_html(report, {})
    lowered = _full(_action({"c1": 70.0}), _reid(before=0.5, after=0.25, chance=1 / 3))
    assert lowered.flags == [] and lowered.passed


# --- the page in headless Chromium ------------------------------------------------------------------


def _banner_rows(pixels: np.ndarray) -> np.ndarray:
    return filled_rows(pixels, (255, 243, 205))  # the dry-run banner's fill, #fff3cd


def _crowded_report():
    """Six subjects with real-length pseudonyms (s + 16 hex digits), failed gates, a refusal, a
    track with nothing measured, a raised re-identification, and a stand-in describer."""
    subjects = tuple(f"s{n:016x}" for n in (0x3F2A9C, 0x7D11E0, 0xA04B5F, 0x19C7D2, 0xE5B318, 0x6A0F44))
    action = _action({f"c{s[1:]}": 70.0 for s in subjects}, stand_ins=["fake-motion/frame-differences-v1"])
    report = _full(action, _reid(before=0.25, after=0.5, chance=1 / 3), subjects, pck={subjects[1]: 0.5}, admitted=set(subjects) - {subjects[2]}, unmeasured={subjects[3]})
    # One clip's agreement measured on one frame in 3 (a long clip's default): the page says so.
    return report.model_copy(update={"clips": [report.clips[0].model_copy(update={"redetect_every": 3}), *report.clips[1:]]})


def test_the_page_fits_a_phone_and_shows_the_dry_run_banner_in_chromium(tmp_path):
    frame = np.full((90, 160, 3), 235, dtype=np.uint8)
    frame[20:70, 60:100] = (200, 120, 90)
    page = tmp_path / "audit.html"
    report = _crowded_report()
    html = render_html(report, {report.clips[0].clip_id: [frame, frame]})
    assert f"Clip {report.clips[0].clip_id}: agreement measured on one frame in 3 (frames 0, 3, 6, ...; up to" in html
    assert html.count("agreement measured on one frame in") == 1
    page.write_text(html, encoding="utf-8")

    for width in (390, 360):
        phone, pixels = browse(page, tmp_path, width)
        assert phone["images-loaded"] == phone["images-expected"] >= 5
        assert phone["viewport-width"] == width
        assert phone["scroll-width"] <= width and phone["tables-right"] <= width  # nothing runs off a phone's screen
        assert phone["not-measured-shown"] == phone["not-measured"] >= 3  # every "not measured" is on screen
        rows = _banner_rows(pixels[:, :width])
        assert len(rows) > 20 and rows.min() < 60  # the banner opens the page

    # Scrolled to the end, the banner still heads the screen: it is on every screenful, not only the first.
    scrolled, pixels = browse(page, tmp_path, 390, scroll=10**6)
    assert scrolled["scroll-top"] > 3000
    rows = _banner_rows(pixels[:, :390])
    assert len(rows) > 20 and rows.min() < 10

    desktop, pixels = browse(page, tmp_path, None)
    assert desktop["images-loaded"] == desktop["images-expected"]
    banner = _banner_rows(pixels)
    assert banner.min() < 60
    flag = filled_rows(pixels, (253, 231, 234))  # the raised re-identification, flagged (#fde7ea)
    assert len(flag) > 10 and banner[banner < 200].max() < flag.min() < 400  # below the top banner
    assert len(np.unique(pixels.reshape(-1, 3)[::7], axis=0)) > 200  # plots, not a blank page
