"""The release gate: consent, audit and confirmed role, overrides, and the package stage under it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pytest
from pydantic import ValidationError

from anonymizer.audit.records import ClipAudit, TrackAudit
from anonymizer.core.artifacts import StageStore, write_json_atomic
from anonymizer.core.errors import StageError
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
    write_jsonl,
)
from anonymizer.audit.config import AuditConfig
from anonymizer.package import stage as package_stage
from anonymizer.package.assemble import assemble_release
from anonymizer.package.config import GateCheck, PackageConfig
from anonymizer.package.gate import ROLES_FILE, decide, load_roles
from anonymizer.package.release import verify_release
from anonymizer.package.signing import release_signing_key
from anonymizer.package.synthetic import synthetic_batches, synthetic_session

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


def _audit(*tracks: FitTrack, passed=True) -> ClipAudit:
    """An audit holding what the gate reads (the audit's other fields belong to the audit stage)."""
    audits = [
        TrackAudit.model_construct(track_id=t.track_id, subject_id=t.subject_id, pck_010=0.95 if passed else 0.2, passed=passed)
        for t in tracks
    ]
    return ClipAudit.model_construct(clip_id="c1", tracks=audits, passed=passed)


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


def test_roles_file(tmp_path):
    assert load_roles(tmp_path) == {}
    track = _track(CHILD)
    (tmp_path / ROLES_FILE).write_text(json.dumps({"roles": [_role(track).model_dump(mode="json")]}))
    assert load_roles(tmp_path) == {CHILD: _role(track)}
    (tmp_path / ROLES_FILE).write_text(json.dumps({"roles": [_role(track).model_dump(mode="json")] * 2}))
    with pytest.raises(StageError, match="twice"):
        load_roles(tmp_path)
    (tmp_path / ROLES_FILE).write_text("[not json")
    with pytest.raises(StageError, match="unreadable"):
        load_roles(tmp_path)


# --- the package stage under the gate -------------------------------------------------------


@dataclass
class _Spec:
    """What a stage unit reads from its spec (see anonymizer.pipeline.units.UnitSpec)."""

    config: PackageConfig
    store_root: Path
    inputs: dict[str, str]
    clip_id: str = "c0000000000000001"

    def input_dir(self, stage: str) -> Path:
        return StageStore(self.store_root).path(stage, self.inputs[stage])


def _upstream(root: Path, roles: list[TrackRole] | None, audit: ClipAudit) -> dict[str, str]:
    """Fit, track, ingest and audit outputs of one clip with a child (track 1) and an adult (2)."""
    from anonymizer.fit.stage import CAMERA_FILE, FRAMES_FILE, TRACKS_JSON
    from anonymizer.ingest.stage import CLIP_FILE
    from anonymizer.track.stage import TRACKS_FILE

    keys = {stage: f"{stage}-key" for stage in ("ingest", "track", "fit", "audit", "render")}
    folders = {stage: root / stage / key for stage, key in keys.items()}
    for folder in folders.values():
        folder.mkdir(parents=True)
    n = 12
    tracks = [_track(CHILD, n), _track(ADULT, n)]
    clip = ClipInfo(clip_id="c0000000000000001", kind="video", fps=30.0, width=640, height=480, n_frames=n, duration_s=n / 30)
    write_json_atomic(folders["ingest"] / CLIP_FILE, clip)
    info = synthetic_session(n)
    write_json_atomic(folders["fit"] / CAMERA_FILE, info.camera)
    write_json_atomic(folders["fit"] / TRACKS_JSON, {"tracks": [t.model_dump(mode="json") for t in tracks]})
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
    write_jsonl(folders["fit"] / FRAMES_FILE, records)
    write_jsonl(folders["track"] / TRACKS_FILE, tracked)
    if roles is not None:
        (folders["fit"] / ROLES_FILE).write_text(json.dumps({"roles": [r.model_dump(mode="json") for r in roles]}))
    assert len(KEYPOINT_NAMES) == info.n_keypoints
    # The run's released shapes (anonymizer.audit.mitigation): the fitted ones, mitigation none.
    from anonymizer.audit.config import Mitigation, ReidConfig
    from anonymizer.audit.mitigation import SHAPES_FILE, compute_released_shapes
    from anonymizer.audit.records import ReleasedShapes

    none = ReidConfig(mitigation=Mitigation.NONE)
    keys["shapes"] = "shapes-key"
    (root / "shapes" / "shapes-key").mkdir(parents=True)
    shapes = compute_released_shapes([(clip.clip_id, t) for t in tracks], none, None)
    write_json_atomic(root / "shapes" / "shapes-key" / SHAPES_FILE, ReleasedShapes(mitigation=none, fit_keys=[keys["fit"]], shapes=shapes))
    return keys


def _run_stage(tmp_path: Path, config: PackageConfig, roles, audit, monkeypatch) -> tuple[Path, dict]:
    keys = _upstream(tmp_path / "work", roles, audit)
    monkeypatch.setattr(package_stage, "_load_audit", lambda folder: audit)
    spec = _Spec(config=config, store_root=tmp_path / "work", inputs=keys)
    store = StageStore(tmp_path / "work")
    with store.writing("package", "pkg", code_version="test", unit=spec.clip_id, inputs=[], config={}) as writer:
        writer.summary = package_stage.run(spec, writer.folder, lambda n: None)
    return store.path("package", "pkg"), writer.summary


def test_stage_packages_only_what_the_gate_lets_through(tmp_path, monkeypatch):
    child, adult = _track(CHILD), _track(ADULT)
    roles = [_role(child), _role(adult, role=Role.ADULT)]
    folder, summary = _run_stage(tmp_path, PackageConfig(include_mesh_video=False), roles, _audit(child, adult), monkeypatch)
    assert summary == {"subjects": [child.subject_id], "refused": 1, "waived": {}}
    assert sorted(p.name for p in (folder / "subjects").iterdir()) == [child.subject_id]
    decisions = json.loads((folder / "gate.json").read_text())["decisions"]
    assert [(d["subject_id"], d["released"]) for d in decisions] == [(child.subject_id, True), (adult.subject_id, False)]
    formats = sorted(p.suffix for p in (folder / "subjects" / child.subject_id).iterdir())
    assert formats == [".bvh", ".glb", ".mcap", ".usdz"]

    release = assemble_release(_PipelineStub(PackageConfig(include_mesh_video=False)), StageStore(tmp_path / "work"), {"c0000000000000001": {"package": "pkg"}}, tmp_path / "release", KEY)
    manifest = json.loads((release / "manifest.json").read_text())
    assert manifest["subjects"] == [child.subject_id] and manifest["gate"] == {"overrides": [], "reason": None, "waived": {}}
    assert verify_release(release) == []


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
    """The part of the pipeline config assemble_release reads."""

    package: PackageConfig
    audit: AuditConfig = AuditConfig()
