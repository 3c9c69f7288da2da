"""The release gate: consent, audit and confirmed role, overrides, and the package stage under it."""

from __future__ import annotations

import datetime
import json
from dataclasses import dataclass
from pathlib import Path

import pytest
from pydantic import ValidationError

from anonymizer.audit.config import GateConfig, SwitchableGate
from anonymizer.audit.records import ClipAudit, PixelLeakAudit, PrivacyAudit, TrackAudit
from anonymizer.audit.report import build_run_report, released_subjects
from anonymizer.core.artifacts import StageStore
from anonymizer.core.errors import StageError
from anonymizer.core.stage import Unit
from anonymizer.core.records import (
    KEYPOINT_NAMES,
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
from anonymizer.audit.config import AuditConfig
from anonymizer.keypoints.config import KeypointsConfig
from anonymizer.package import stage as package_stage
from anonymizer.package.assemble import assemble_release
from anonymizer.package.config import GateCheck, PackageConfig
from anonymizer.fit.stage import ROLES_FILE, FitOutput
from anonymizer.package.gate import decide, package_decisions, release_disagreement
from anonymizer.package.release import verify_release
from anonymizer.package.signing import release_signing_key
from anonymizer.demo.sessions import synthetic_batches, synthetic_session

CHILD, ADULT = 1, 2
KEY = release_signing_key(b"steward-secret-of-the-tests-0123456789")


def _track(track_id: int, n_frames: int = 12) -> FitTrack:
    info = synthetic_session(n_frames)
    return FitTrack(
        track_id=track_id, subject_id=f"s{track_id:016d}", body_model="anny", pose_bones=list(info.pose_bones),
        phenotype=info.phenotype, age_years=6.0, height_m=1.15, height_sd_m=0.03, scale_cues=["keypoints"], first_frame=0, last_frame=n_frames - 1,
        n_frames=n_frames, mean_reprojection_error_px=1.0,
    )


def _role(track: FitTrack, role=Role.CHILD, confirmed=True, consented=True) -> TrackRole:
    basis = RoleBasis.ROSTER if confirmed else RoleBasis.PROPOSED
    return TrackRole(track_id=track.track_id, subject_id=track.subject_id, role=role, basis=basis, confirmed=confirmed, consented=consented)


def _audit(*tracks: FitTrack, passed=True, leak_passed=True) -> ClipAudit:
    """A clip audit whose tracks all pass (or all fail) the mesh-video agreement."""
    pck = 0.95 if passed else 0.2
    audits = [
        TrackAudit(
            track_id=t.track_id, subject_id=t.subject_id, frames_compared=12, redetected_fraction=1.0, pck_005=pck, pck_010=pck,
            angle_correlation={"right_elbow": 0.9}, passed=passed,
        )
        for t in tracks
    ]
    leak = PixelLeakAudit(
        frames_checked=12, source_compared=True, worst_unexplained_fraction=0.0 if leak_passed else 0.2,
        worst_unexplained_region_px=0, worst_source_similarity=0.0, failing_frames=[], failing_frame_count=0, passed=leak_passed,
    )
    return ClipAudit(
        clip_id="c0000000000000001", frames=12, tracks=audits, mesh_video_audio_streams=0, mesh_video_codec="h264",
        pixel_leak=leak, passed=passed and leak_passed,
    )


# --- decisions ------------------------------------------------------------------------------


def test_a_consented_confirmed_child_that_passed_the_audit_is_released():
    track = _track(CHILD)
    decision = decide(track, _role(track), _audit(track))
    assert decision.released and decision.failed == [] and decision.waived == []


@pytest.mark.parametrize(
    ("role", "audit_passed", "failed"),
    [
        (dict(consented=False), True, [GateCheck.CONSENT]),
        (dict(), False, [GateCheck.AUDIT]),
        (dict(confirmed=False), True, [GateCheck.ROLE]),
        (dict(role=Role.ADULT), True, [GateCheck.ROLE]),
        (dict(role=Role.UNASSIGNED, confirmed=False, consented=False), False, [GateCheck.CONSENT, GateCheck.AUDIT, GateCheck.ROLE]),
    ],
)
def test_each_failed_check_refuses_the_subject(role, audit_passed, failed):
    track = _track(CHILD)
    decision = decide(track, _role(track, **role), _audit(track, passed=audit_passed))
    assert not decision.released and decision.failed == failed and len(decision.reasons) == len(failed)


def test_a_clip_that_leaks_pixels_refuses_its_subjects():
    track = _track(CHILD)
    decision = decide(track, _role(track), _audit(track, leak_passed=False))
    assert not decision.released and decision.failed == [GateCheck.AUDIT]
    assert decision.reasons == ["the clip's mesh video failed the pixel-leak check"]


def test_a_refusal_by_the_audit_names_the_agreement_figure_that_failed():
    """A track whose PCK agrees but whose limbs do not move with the fit is told by its r, and
    neither figure is called accuracy."""
    track = _track(CHILD)
    audit = _audit(track)
    still = audit.tracks[0].model_copy(update={"angle_correlation": {"right_elbow": 0.1, "left_knee": None}, "passed": False})
    decision = decide(track, _role(track), audit.model_copy(update={"tracks": [still]}))
    assert decision.reasons == ["audit failed (mesh-video agreement with the fit, not accuracy: PCK@0.1 0.95, mean joint-angle r 0.10)"]
    unmeasured = still.model_copy(update={"angle_correlation": {"left_knee": None}, "pck_010": 0.2})
    decision = decide(track, _role(track), audit.model_copy(update={"tracks": [unmeasured]}))
    assert decision.reasons == ["audit failed (mesh-video agreement with the fit, not accuracy: PCK@0.1 0.20, joint-angle r not measured)"]


def test_missing_roles_and_audit_fail_closed():
    track = _track(CHILD)
    decision = decide(track, None, None)
    assert decision.failed == [GateCheck.CONSENT, GateCheck.AUDIT, GateCheck.ROLE] and not decision.released
    other = _track(ADULT)
    assert decide(track, _role(track), _audit(other)).failed == [GateCheck.AUDIT]
    # A role written for another subject vouches for nothing.
    stranger = TrackRole(track_id=CHILD, subject_id="s-someone-else", role=Role.CHILD, basis=RoleBasis.ROSTER, confirmed=True, consented=True)
    assert not decide(track, stranger, _audit(track)).released


def test_overrides_waive_only_what_they_name_and_never_a_confirmed_adult():
    track = _track(CHILD)
    unconfirmed = _role(track, confirmed=False)
    assert decide(track, unconfirmed, _audit(track), {GateCheck.ROLE}).released
    assert decide(track, unconfirmed, _audit(track), {GateCheck.ROLE}).waived == [GateCheck.ROLE]
    assert not decide(track, unconfirmed, _audit(track), {GateCheck.AUDIT}).released
    assert not decide(track, unconfirmed, _audit(track, passed=False), {GateCheck.ROLE}).released
    adult = _role(track, role=Role.ADULT)
    assert not decide(track, adult, _audit(track), set(GateCheck)).released


def test_overrides_need_a_written_reason():
    with pytest.raises(ValidationError, match="override_reason"):
        PackageConfig(gate_overrides=(GateCheck.ROLE,))
    with pytest.raises(ValidationError, match="override_reason"):
        PackageConfig(gate_overrides=(GateCheck.ROLE,), override_reason="  ")
    assert PackageConfig(gate_overrides=(GateCheck.ROLE,), override_reason="synthetic demo child").gate_overrides == (GateCheck.ROLE,)


def test_roles_of_the_fit_output(tmp_path):
    fit = FitOutput.open(tmp_path)
    assert fit.roles() == {}  # no roles: every track unassigned, and the gate fails closed
    track = _track(CHILD)
    FitOutput.write_roles(tmp_path, [_role(track)])
    assert fit.roles() == {CHILD: _role(track)}
    FitOutput.write_roles(tmp_path, [_role(track)] * 2)
    with pytest.raises(StageError, match="twice"):
        fit.roles()
    (tmp_path / ROLES_FILE).write_text("[not json")  # a damaged file: only the fit's own name can reach it
    with pytest.raises(StageError, match="unreadable"):
        fit.roles()


# --- the package stage under the gate -------------------------------------------------------


def _unit(config: PackageConfig, store_root: Path, inputs: dict[str, str]) -> Unit:
    """A package unit as the runner makes it."""
    from anonymizer.pipeline.config import PipelineConfig

    return Unit(
        stage="package", key="pkg", clip_id="c0000000000000001", code_version="test", config=config,
        pipeline=PipelineConfig(package=config), store_root=store_root, inputs=inputs,
    )


def _upstream(root: Path, roles: list[TrackRole] | None, audit: ClipAudit) -> dict[str, str]:
    """Fit, track, ingest and audit outputs of one clip with a child (track 1) and an adult (2),
    written by each stage's own writers."""
    from anonymizer.audit.stage import AuditOutput
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.track.stage import TrackOutput

    keys = {stage: f"{stage}-key" for stage in ("ingest", "track", "fit", "audit", "render")}
    folders = {stage: root / stage / key for stage, key in keys.items()}
    for folder in folders.values():
        folder.mkdir(parents=True)
    n = 12
    tracks = [_track(CHILD, n), _track(ADULT, n)]
    clip = ClipInfo(clip_id="c0000000000000001", kind="video", fps=30.0, width=640, height=480, n_frames=n, duration_s=n / 30)
    IngestOutput.write(folders["ingest"], clip)
    info = synthetic_session(n)
    FitOutput.write_camera(folders["fit"], info.camera)
    FitOutput.write_tracks(folders["fit"], tracks)
    batch = next(synthetic_batches(info, batch_size=n))
    records, tracked = [], []
    for i in range(n):
        persons = []
        for t in tracks:
            records.append(FitFrame(
                track_id=t.track_id, frame=i, global_orient=tuple(batch.global_orient[i]), transl=tuple(batch.transl[i]),
                body_pose=batch.body_pose[i].reshape(-1).tolist(), joints3d=[tuple(p) for p in batch.joints3d[i]],
                reprojection_error_px=float(batch.reprojection_error_px[i]), observed=bool(batch.observed[i]),
            ))
            if batch.has_keypoints[i]:
                person = Person2D(box=(0.0, 0.0, 10.0, 10.0), score=0.9, keypoints=[tuple(p) for p in batch.keypoints2d[i]])
                persons.append(TrackedPerson(track_id=t.track_id, person=person))
        tracked.append(TrackedFrame(frame=i, persons=persons))
    FitOutput.write_frames(folders["fit"], records)
    TrackOutput.write_frames(folders["track"], tracked)
    if roles is not None:
        FitOutput.write_roles(folders["fit"], roles)
    if audit is not None:
        AuditOutput.write(folders["audit"], audit)
    assert len(KEYPOINT_NAMES) == info.n_keypoints
    # The run's released shapes (the shapes stage, through its writer): the fitted ones, mitigation none.
    from anonymizer.shapes.config import Mitigation, ReidConfig
    from anonymizer.shapes.mitigation import compute_released_shapes
    from anonymizer.shapes.records import ReleasedShapes
    from anonymizer.shapes.stage import ShapesOutput

    none = ReidConfig(mitigation=Mitigation.NONE)
    keys["shapes"] = "shapes-key"
    (root / "shapes" / "shapes-key").mkdir(parents=True)
    shapes = compute_released_shapes([(clip.clip_id, t) for t in tracks], none, None)
    ShapesOutput.write(root / "shapes" / "shapes-key", ReleasedShapes(mitigation=none, fit_keys=[keys["fit"]], shapes=shapes))
    return keys


def _run_stage(tmp_path: Path, config: PackageConfig, roles, audit, monkeypatch) -> tuple[Path, dict]:
    keys = _upstream(tmp_path / "work", roles, audit)
    spec = _unit(config, tmp_path / "work", keys)
    store = StageStore(tmp_path / "work")
    with store.writing("package", "pkg", code_version="test", unit=spec.clip_id, inputs=[], config={}) as writer:
        writer.summary = package_stage.run(spec, writer.folder, lambda n: None)
    return store.path("package", "pkg"), writer.summary


def test_stage_packages_only_what_the_gate_lets_through(tmp_path, monkeypatch):
    child, adult = _track(CHILD), _track(ADULT)
    roles = [_role(child), _role(adult, role=Role.ADULT)]
    folder, summary = _run_stage(tmp_path, PackageConfig(include_mesh_video=False), roles, _audit(child, adult), monkeypatch)
    assert summary == {"subjects": [child.subject_id], "refused": 1, "waived": {}}  # no date: see test_a_release_without_...
    assert sorted(p.name for p in (folder / "subjects").iterdir()) == [child.subject_id]
    decisions = package_stage.PackageOutput.open(folder).decisions()
    assert [(d.subject_id, d.released) for d in decisions] == [(child.subject_id, True), (adult.subject_id, False)]
    formats = sorted(p.suffix for p in (folder / "subjects" / child.subject_id).iterdir())
    assert formats == [".bvh", ".glb", ".mcap", ".npz", ".usdz"]

    release = assemble_release(_PipelineStub(PackageConfig(include_mesh_video=False)), StageStore(tmp_path / "work"), {"c0000000000000001": {"package": "pkg"}}, tmp_path / "release", KEY)
    manifest = json.loads((release / "manifest.json").read_text())
    assert manifest["subjects"] == [child.subject_id] and manifest["gate"] == {"overrides": [], "reason": None, "waived": {}}
    assert verify_release(release) == []


def test_a_release_without_a_configured_date_states_the_day_it_was_first_built(tmp_path, monkeypatch, caplog):
    """No [package] date_published (the default and the demo's config): the release states the
    UTC day it is built on and keeps it while its content is unchanged; the package output holds
    no date (it lies under the run's folder, which the privacy scan reads); a day that is a
    source's date is never stated."""
    import logging

    import mlcroissant

    import anonymizer.package.release as release_module
    import anonymizer.release

    monkeypatch.setattr(release_module, "today_utc", lambda: datetime.date(2026, 12, 18))
    child, adult = _track(CHILD), _track(ADULT)
    config = PackageConfig(include_mesh_video=False, usd=False, bvh=False, gltf=False)
    assert config.date_published is None
    folder, _ = _run_stage(tmp_path, config, [_role(child), _role(adult, role=Role.ADULT)], _audit(child, adult), monkeypatch)
    assert not any(b"2026-12-18" in p.read_bytes() for p in folder.rglob("*") if p.is_file())
    keys = {"c0000000000000001": {"package": "pkg"}}
    sources = ["/archive/camera7/session.mp4", "2026-11-30", "2026-11-30T09:14:00"]
    with caplog.at_level(logging.WARNING, logger="anonymizer.package.release"):
        release = assemble_release(_PipelineStub(config), StageStore(tmp_path / "work"), keys, tmp_path / "release", KEY, withheld=sources)
    assert "publication date" not in caplog.text
    croissant = json.loads((release / "croissant.json").read_text())
    assert croissant["datePublished"] == "2026-12-18"
    issues = mlcroissant.Dataset(jsonld=str(release / "croissant.json")).metadata.issues
    assert not issues.errors and not issues.warnings, issues.report()
    assert "Published: 2026-12-18." in (release / "README.md").read_text()
    assert anonymizer.release.open(release).info()["date_published"] == "2026-12-18"
    assert verify_release(release) == []

    # Built again another day from the same outputs: nothing is touched, the date stays.
    monkeypatch.setattr(release_module, "today_utc", lambda: datetime.date(2027, 1, 2))
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in release.rglob("*") if p.is_file()}
    assert assemble_release(_PipelineStub(config), StageStore(tmp_path / "work"), keys, tmp_path / "release", KEY, withheld=sources) == release
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in release.rglob("*") if p.is_file()} == before
    # ... and a damaged file restored by a rebuild comes back with the same date.
    (release / "README.md").write_text("tampered")
    assert assemble_release(_PipelineStub(config), StageStore(tmp_path / "work"), keys, tmp_path / "release", KEY, withheld=sources) == release
    assert {p: b for p, (_, b) in before.items()} == {p: p.read_bytes() for p in release.rglob("*") if p.is_file()}
    # A fresh build on a day that is a source's date states none, and says so.
    monkeypatch.setattr(release_module, "today_utc", lambda: datetime.date(2026, 11, 30))
    with caplog.at_level(logging.WARNING, logger="anonymizer.package.release"):
        fresh = assemble_release(_PipelineStub(config), StageStore(tmp_path / "work"), keys, tmp_path / "fresh", KEY, withheld=sources)
    assert "datePublished" not in json.loads((fresh / "croissant.json").read_text())
    assert "states no publication date" in caplog.text
    # A configured date wins.
    dated = config.model_copy(update={"date_published": datetime.date(2027, 3, 1)})
    other = assemble_release(_PipelineStub(dated), StageStore(tmp_path / "work"), keys, tmp_path / "dated", KEY, withheld=sources)
    assert json.loads((other / "croissant.json").read_text())["datePublished"] == "2027-03-01"


def test_stage_without_roles_refuses_everyone_unless_overridden(tmp_path, monkeypatch):
    child, adult = _track(CHILD), _track(ADULT)
    folder, summary = _run_stage(tmp_path / "strict", PackageConfig(include_mesh_video=False), None, _audit(child, adult), monkeypatch)
    assert summary["subjects"] == [] and summary["refused"] == 2 and not (folder / "subjects").exists()
    assert assemble_release(
        _PipelineStub(PackageConfig(include_mesh_video=False)), StageStore(tmp_path / "strict" / "work"),
        {"c0000000000000001": {"package": "pkg"}}, tmp_path / "strict" / "release", KEY,
    ) is None

    config = PackageConfig(
        include_mesh_video=False, usd=False, bvh=False, gltf=False,
        gate_overrides=(GateCheck.CONSENT, GateCheck.ROLE), override_reason="synthetic clip, no real child",
    )
    folder, summary = _run_stage(tmp_path / "waived", config, None, _audit(child, adult, passed=True), monkeypatch)
    assert summary["subjects"] == sorted([child.subject_id, adult.subject_id])
    release = assemble_release(_PipelineStub(config), StageStore(tmp_path / "waived" / "work"), {"c0000000000000001": {"package": "pkg"}}, tmp_path / "waived" / "release", KEY)
    manifest = json.loads((release / "manifest.json").read_text())
    assert manifest["gate"]["overrides"] == ["consent", "role"]
    assert manifest["gate"]["reason"] == "synthetic clip, no real child"
    assert manifest["gate"]["waived"] == {child.subject_id: ["consent", "role"], adult.subject_id: ["consent", "role"]}
    card = (release / "README.md").read_text()
    assert "waived checks" in card and "synthetic clip, no real child" in card
    assert verify_release(release) == []


@dataclass
class _PipelineStub:
    """The part of the pipeline config assemble_release and the report read."""

    package: PackageConfig
    audit: AuditConfig = AuditConfig()
    name: str = "test"
    keypoints: KeypointsConfig = KeypointsConfig()


PRIVACY = PrivacyAudit(scanned_files=1, scanned_bytes=1, findings=[], audio_streams_in_outputs=0, passed=True)
NO_MODEL = AuditConfig(gates=GateConfig(switched_off={
    SwitchableGate.ACTION_PRESERVATION: "no vision-language model in this test",
    SwitchableGate.REIDENTIFICATION: "one clip: nobody to link",
}))


def test_the_release_holds_exactly_whom_the_report_releases(tmp_path, monkeypatch):
    """One list of gates decides both: the report's release section and the release's subjects
    agree whichever gates are on, and a release built past the report is caught."""
    child, adult = _track(CHILD), _track(ADULT)
    audit = _audit(child, adult)
    package = PackageConfig(include_mesh_video=False, usd=False, bvh=False, gltf=False)
    _run_stage(tmp_path, package, [_role(child), _role(adult, role=Role.ADULT)], audit, monkeypatch)
    store = StageStore(tmp_path / "work")
    keys = {"c0000000000000001": {"package": "pkg"}}
    decisions = package_decisions(store, keys)
    assert [(c, d.subject_id, d.released) for c, d in decisions] == [
        ("c0000000000000001", child.subject_id, True), ("c0000000000000001", adult.subject_id, False)
    ]

    # Gates switched off with reasons: the child alone is released, and the card says why.
    stub = _PipelineStub(package, audit=NO_MODEL)
    report = build_run_report(stub, [audit], 0, PRIVACY, decisions)
    assert released_subjects(report) == {child.subject_id} and report.passed
    release = assemble_release(stub, store, keys, tmp_path / "off", KEY, released_subjects(report))
    assert release_disagreement(report, release) == []
    assert json.loads((release / "manifest.json").read_text())["subjects"] == [child.subject_id]
    card = (release / "README.md").read_text()
    assert "action preservation: no vision-language model in this test" in card and "reidentification: one clip" in card
    assert verify_release(release) == []

    # Every gate on: a plain run cannot measure action preservation, so it releases nobody.
    strict = _PipelineStub(package)
    report = build_run_report(strict, [audit], 0, PRIVACY, decisions)
    assert released_subjects(report) == set() and not report.passed
    assert assemble_release(strict, store, keys, tmp_path / "off", KEY, released_subjects(report)) is None
    assert list((tmp_path / "off").glob("*/*/manifest.json")) == []  # the earlier release is withdrawn
    assert release_disagreement(report, None) == []
    # A release of every packaged session, past the report, is caught.
    rogue = assemble_release(strict, store, keys, tmp_path / "rogue", KEY)
    assert release_disagreement(report, rogue) == [f"subject {child.subject_id} is in the release, but the report does not release it"]


def test_the_steward_is_told_whom_the_report_releases(tmp_path, monkeypatch):
    """The per-input line counts the report's release, not the package gate's admissions."""
    from types import SimpleNamespace

    from anonymizer.pipeline import outcome as outcomes

    child, adult = _track(CHILD), _track(ADULT)
    audit = _audit(child, adult)
    package = PackageConfig(include_mesh_video=False, usd=False, bvh=False, gltf=False)
    _run_stage(tmp_path, package, [_role(child), _role(adult, role=Role.ADULT)], audit, monkeypatch)
    monkeypatch.setattr(outcomes, "_summary", lambda store, stage, key: {"tracks": 2})
    clip = "c0000000000000001"
    decisions = package_decisions(StageStore(tmp_path / "work"), {clip: {"package": "pkg"}})
    for audit_config, released in ((AuditConfig(), 0), (NO_MODEL, 1)):
        report = build_run_report(_PipelineStub(package, audit=audit_config), [audit], 0, PRIVACY, decisions)
        result = SimpleNamespace(out_dir=tmp_path, clips={clip: "child.mp4"}, keys={clip: {"track": "t", "fit": "f", "package": "pkg"}}, report=report)
        (line,) = outcomes.input_outcomes(result)
        assert (line.released, line.refused) == (released, 2 - released)
        assert any("action preservation" in r for r in line.reasons) == (released == 0)
    # Without a report, the line counts the package gate's own decisions, read through its output.
    result = SimpleNamespace(out_dir=tmp_path, clips={clip: "child.mp4"}, keys={clip: {"track": "t", "fit": "f", "package": "pkg"}})
    (line,) = outcomes.input_outcomes(result)
    assert (line.released, line.refused, line.reasons) == (1, 1, {"role adult, confirmed": 1})


def test_the_next_step_follows_the_reason_each_subject_was_kept_out(tmp_path, monkeypatch):
    """Kept out by a gate a run cannot measure: `anonymizer audit` or the gate switched off, not a
    review; a review only where the gate did not know who the track is; a confirmed adult needs nothing."""
    from types import SimpleNamespace

    from anonymizer.pipeline import outcome as outcomes

    child, adult = _track(CHILD), _track(ADULT)
    audit = _audit(child, adult)
    package = PackageConfig(include_mesh_video=False, usd=False, bvh=False, gltf=False)
    monkeypatch.setattr(outcomes, "_summary", lambda store, stage, key: {"tracks": 2})
    clip = "c0000000000000001"

    def steps(root, child_role, audit_config):
        _run_stage(root, package, [child_role, _role(adult, role=Role.ADULT)], audit, monkeypatch)
        decisions = package_decisions(StageStore(root / "work"), {clip: {"package": "pkg"}})
        report = build_run_report(_PipelineStub(package, audit=audit_config), [audit], 0, PRIVACY, decisions)
        result = SimpleNamespace(out_dir=root, clips={clip: "child.mp4"}, keys={clip: {"track": "t", "fit": "f", "package": "pkg"}}, report=report)
        (line,) = outcomes.input_outcomes(result)
        return line.released, line.next_steps()

    # Every gate on: the consented, confirmed child is kept out by the unmeasured gates alone.
    released, (step,) = steps(tmp_path / "on", _role(child), AuditConfig())
    assert released == 0
    assert "`anonymizer audit " in step and "[audit.gates.switched_off]" in step and "anonymizer review" not in step
    assert "action preservation and re-identification risk" in step
    assert 'action_preservation = "why"' in step and 'reidentification = "why"' in step
    # Only the action gate on: only it is named.
    action_only = AuditConfig(gates=GateConfig(switched_off={SwitchableGate.REIDENTIFICATION: "one clip: nobody to link"}))
    _, (step,) = steps(tmp_path / "action", _role(child), action_only)
    assert "action preservation" in step and "re-identification" not in step and "reidentification" not in step
    # Gates switched off: the child is released and the confirmed adult needs nothing.
    assert steps(tmp_path / "off", _role(child), NO_MODEL) == (1, [])
    # A child nobody named (unconfirmed, no consent): the review, and nothing about gates that are off.
    released, (step,) = steps(tmp_path / "unnamed", _role(child, confirmed=False, consented=False), NO_MODEL)
    assert released == 0 and "`anonymizer review child.mp4 --private-dir" in step
    # Unnamed and every gate on: both steps, the review first.
    _, (review, measure) = steps(tmp_path / "both", _role(child, confirmed=False, consented=False), AuditConfig())
    assert "anonymizer review" in review and "anonymizer audit" in measure


def _card_section(card: str, title: str) -> str:
    return card.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0].strip()


def test_the_card_lists_the_audit_reports_flags_and_the_gates_switched_off(tmp_path, monkeypatch):
    """A flag of the report (a shape mitigation that raised re-identification, with its gate
    switched off) reaches the card's known risks and the Croissant limitations, and rebuilds a
    release whose card said none (keeping its publication date: the data is the same); a report
    without flags says none, a release no full audit built says none are known. Each release
    verifies and its card is huggingface_hub's."""
    from huggingface_hub import DatasetCard

    from anonymizer.audit.records import LinkageResult, ReidAudit
    from anonymizer.audit.report import mitigation_flags

    child, adult = _track(CHILD), _track(ADULT)
    audit = _audit(child, adult)
    package = PackageConfig(include_mesh_video=False, usd=False, bvh=False, gltf=False)
    _run_stage(tmp_path, package, [_role(child), _role(adult, role=Role.ADULT)], audit, monkeypatch)
    store, keys = StageStore(tmp_path / "work"), {"c0000000000000001": {"package": "pkg"}}
    stub = _PipelineStub(package, audit=NO_MODEL)
    report = build_run_report(stub, [audit], 0, PRIVACY, package_decisions(store, keys))
    assert report.flags == []
    raised = ReidAudit(
        mitigation="age_band", before=[LinkageResult(features="shape", probes=4, top1=0.75, chance=0.25)],
        after=[LinkageResult(features="shape", probes=4, top1=1.0, chance=0.25)],
        kinematic_cost_mpjpe_mm=None, kinematic_cost_pck_010=None, reidentified_subjects=[child.subject_id],
    )
    import anonymizer.package.release as release_module

    days = iter(datetime.date(2026, 12, d) for d in range(18, 31))
    monkeypatch.setattr(release_module, "today_utc", lambda: next(days))
    (flag,) = mitigation_flags(raised)
    assert flag == "the age_band mitigation raised re-identification from shape: top-1 0.75 -> 1.00, chance 0.25"
    flagged = report.model_copy(update={"flags": [flag]})

    def build(flags):
        release = assemble_release(stub, store, keys, tmp_path / "release", KEY, released_subjects(report), flags=flags)
        assert verify_release(release) == []
        card = DatasetCard.load(release / "README.md")
        assert card.data.to_dict()["license"] == "other"
        manifest = json.loads((release / "manifest.json").read_text())
        croissant = json.loads((release / "croissant.json").read_text())
        assert croissant["datePublished"] == "2026-12-18"  # the data is unchanged: so is its date
        return _card_section(card.text, "Known risks flagged by the audit"), croissant["rai:dataLimitations"], manifest["build"]

    risks, limitations, build_none = build(report.flags)
    assert risks.startswith("None: the audit report") and "flagged nothing" in risks and "raised" not in risks
    assert "Known risks flagged by the audit: none;" in limitations
    risks, limitations, build_flagged = build(flagged.flags)
    assert build_flagged != build_none and build_flagged[:16] == build_none[:16]  # the card changed: the release was rebuilt
    assert f"- {flag}" in risks and "None" not in risks
    assert "reidentification: one clip: nobody to link" in risks and "action preservation: no vision-language model" in risks
    assert flag in limitations
    risks, _, build_unknown = build(None)
    assert risks.startswith("None known") and "anonymizer audit" in risks and build_unknown not in (build_none, build_flagged)
    # A run whose gates are all on states no switched-off gate.
    strict = _PipelineStub(package)
    release = assemble_release(strict, store, keys, tmp_path / "strict", KEY, flags=[flag])
    risks = _card_section((release / "README.md").read_text(), "Known risks flagged by the audit")
    assert f"- {flag}" in risks and "switched off" not in risks


def test_the_documents_name_the_detector_the_run_used(tmp_path, monkeypatch):
    """The card and Croissant's preprocessing text name the [keypoints] detector, and for
    onnx-topdown the models' names without their folders; a change of detector rebuilds."""
    from anonymizer.detect.config import DetectorKind, OnnxTopDownConfig
    from anonymizer.package.assemble import model_name

    child = _track(CHILD)
    package = PackageConfig(include_mesh_video=False, usd=False, bvh=False, gltf=False)
    _run_stage(tmp_path, package, [_role(child)], _audit(child), monkeypatch)
    store, keys = StageStore(tmp_path / "work"), {"c0000000000000001": {"package": "pkg"}}
    onnx = KeypointsConfig(
        detector=DetectorKind.ONNX_TOPDOWN,
        onnx=OnnxTopDownConfig(detector_model=Path("/home/jane.doe/models/yolox_s.onnx"), pose_model=Path("/srv/lab 7/rtmpose-m body7.onnx")),
    )
    documents = {}
    for name, keypoints in (("multipose", KeypointsConfig()), ("onnx", onnx)):
        release = assemble_release(_PipelineStub(package, keypoints=keypoints), store, keys, tmp_path / name, KEY)
        assert verify_release(release) == []
        croissant = json.loads((release / "croissant.json").read_text())
        documents[name] = ((release / "README.md").read_text(), croissant["rai:dataPreprocessingProtocol"], croissant)
    card, protocol, _ = documents["multipose"]
    assert "MediaPipe PoseLandmarker" in card and "MediaPipe PoseLandmarker" in protocol and "BlazePose" not in card + protocol
    card, protocol, croissant = documents["onnx"]
    assert "person detector `yolox_s`, pose model `rtmpose-m_body7`" in card
    assert "person detector yolox_s, pose model rtmpose-m_body7" in protocol and "MediaPipe" not in card + protocol
    assert not any(part in card + json.dumps(croissant) for part in ("jane.doe", "/srv", "lab 7", ".onnx"))
    assert model_name(Path("/a/b/c.onnx")) == "c" and model_name(Path("x/ü y.onnx")) == "__y"
