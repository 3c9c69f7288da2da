"""The release gate: which fitted subjects may be packaged, and why the others may not.

A subject is released only when every check passes:

- ``consent``: the steward's roster records consent for it (``TrackRole.consented``);
- ``audit``: its track passed the audit (``TrackAudit.passed`` of the clip's audit: mesh-video
  agreement with the fit) and its clip passed the pixel-leak check, with no audio stream;
- ``role``: its role is ``child`` and confirmed by the roster or an override file.

This is the package stage's part, per clip. The release holds only the subjects the run's
report marks released (:func:`anonymizer.audit.report.release_entries`): those this gate
admitted *and* whose every report gate passes, action preservation and re-identification
included unless ``[audit.gates.switched_off]`` names them. :func:`package_decisions` reads this
gate's verdicts back for it, and :func:`release_disagreement` proves a built release holds
exactly the report's released subjects and sessions.

A check fails closed: no roles file, no role for a track, or no audit entry for it counts as a
failure. ``PackageConfig.gate_overrides`` may waive ``consent``, ``audit`` or ``role`` with a
written ``override_reason``; every waiver used is recorded per subject and ends up in the release
manifest. The ``role`` waiver admits unconfirmed or unassigned roles, never a confirmed adult or
other: a steward's decision is not overridden.

Roles: one :class:`~anonymizer.core.records.TrackRole` per fitted track, read from the fit
stage's output by :meth:`~anonymizer.fit.stage.FitOutput.roles`. Without them, every track is
unassigned and unconfirmed, without consent.
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.audit.records import ClipAudit
from anonymizer.core.errors import StageError
from anonymizer.core.records import FitTrack, Role, RoleBasis, TrackRole
from anonymizer.package.config import GateCheck

GATE_FILE = "gate.json"  # in each package output: the decision on every fitted track of its clip


class GateDecision(BaseModel):
    """The gate's verdict on one fitted track."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    track_id: int
    subject_id: str
    released: bool
    failed: list[GateCheck] = Field(description="checks that failed, waived or not")
    waived: list[GateCheck] = Field(description="failed checks an override waived")
    reasons: list[str] = Field(description="why each check failed")


def unassigned(track: FitTrack) -> TrackRole:
    """The role of a track nobody has assigned: fails every role and consent check."""
    return TrackRole(
        track_id=track.track_id,
        subject_id=track.subject_id,
        role=Role.UNASSIGNED,
        basis=RoleBasis.NONE,
        confirmed=False,
        consented=False,
    )


def decide(
    track: FitTrack,
    role: TrackRole | None,
    audit: ClipAudit | None,
    overrides: frozenset[GateCheck] | set[GateCheck] = frozenset(),
) -> GateDecision:
    """The gate's verdict on one track; see the module docstring for the rules."""
    role = role or unassigned(track)
    failed: list[GateCheck] = []
    reasons: list[str] = []
    if role.subject_id != track.subject_id:
        # A roles file for another fit: nothing in it can vouch for this track.
        role = unassigned(track)
        reasons.append("the roles file names another subject for this track")
    if not role.consented:
        failed.append(GateCheck.CONSENT)
        reasons.append("no consent record")
    track_audit = next((a for a in (audit.tracks if audit else []) if a.track_id == track.track_id), None)
    if track_audit is None or track_audit.subject_id != track.subject_id:
        failed.append(GateCheck.AUDIT)
        reasons.append("no audit of this track")
    elif not track_audit.passed:
        failed.append(GateCheck.AUDIT)
        reasons.append(f"audit failed (mesh-video agreement with the fit, not accuracy: {_agreement(track_audit)})")
    elif not audit.pixel_leak.passed:
        failed.append(GateCheck.AUDIT)
        reasons.append("the clip's mesh video failed the pixel-leak check")
    elif audit.mesh_video_audio_streams:
        failed.append(GateCheck.AUDIT)
        reasons.append("the clip's mesh video has an audio stream")
    decided_other = role.confirmed and role.role in (Role.ADULT, Role.OTHER)
    if role.role != Role.CHILD or not role.confirmed:
        failed.append(GateCheck.ROLE)
        reasons.append(f"role {role.role.value}, {'confirmed' if role.confirmed else 'unconfirmed'}")
    waivable = set(overrides) - ({GateCheck.ROLE} if decided_other else set())
    waived = [check for check in failed if check in waivable]
    return GateDecision(
        track_id=track.track_id,
        subject_id=track.subject_id,
        released=len(waived) == len(failed),
        failed=failed,
        waived=waived,
        reasons=reasons,
    )


def _agreement(track_audit) -> str:
    """The agreement figures of a track's audit, as the report names them."""
    measured = [r for r in track_audit.angle_correlation.values() if r is not None]
    angles = f"mean joint-angle r {sum(measured) / len(measured):.2f}" if measured else "joint-angle r not measured"
    return f"PCK@0.1 {track_audit.pck_010:.2f}, {angles}"


def package_decisions(store, keys: dict[str, dict[str, str]]) -> list[tuple[str, GateDecision]]:
    """(clip id, decision) of every fitted track of the clips in ``keys`` (clip -> stage -> key),
    read from each package output's ``gate.json``; a clip without a complete package output has
    none (nobody of it can be released)."""
    decisions = []
    for clip_id, clip_keys in sorted(keys.items()):
        key = clip_keys.get("package")
        if key is None or store.load("package", key) is None:
            continue
        path = store.path("package", key) / GATE_FILE
        try:
            payload = json.loads(path.read_text(encoding="utf-8"))
            decisions += [(clip_id, GateDecision.model_validate(d)) for d in payload["decisions"]]
        except (OSError, ValueError, KeyError, TypeError, ValidationError) as exc:
            raise StageError("package", GATE_FILE, f"unreadable gate decisions of clip {clip_id} ({exc})") from exc
    return decisions


def release_disagreement(report, release: Path | None) -> list[str]:
    """How a built release differs from its report's release section (empty: they agree), by
    subject and by session: each released entry (subject, clip) is a session of the release, and
    the release holds no other.

    ``release`` is the release folder (None: none was built, as when nobody is released)."""
    from anonymizer.core.artifacts import MANIFEST_NAME
    from anonymizer.release.layout import SUBJECT_FILE

    wanted = {(e.subject_id, e.clip_id) for e in report.release if e.released}
    held: set[tuple[str, str]] = set()
    problems: list[str] = []
    if release is not None and (Path(release) / MANIFEST_NAME).is_file():
        for subject in json.loads((Path(release) / MANIFEST_NAME).read_text(encoding="utf-8"))["subjects"]:
            document = Path(release) / "subjects" / subject / SUBJECT_FILE
            try:
                sessions = [s["session_id"] for s in json.loads(document.read_text(encoding="utf-8"))["sessions"]]
            except (OSError, ValueError, KeyError, TypeError) as exc:
                problems.append(f"subject {subject} is in the release without a readable {SUBJECT_FILE} ({exc})")
                continue
            held |= {(subject, session) for session in sessions}
    problems += [f"subject {s} is in the release, but the report does not release it" for s in sorted({s for s, _ in held} - {s for s, _ in wanted})]
    problems += [f"subject {s} is released by the report, but not in the release" for s in sorted({s for s, _ in wanted} - {s for s, _ in held})]
    problems += [
        f"session {c} of subject {s} is in the release, but the report does not release it"
        for s, c in sorted(held - wanted) if s in {w for w, _ in wanted}
    ]
    problems += [
        f"session {c} of subject {s} is released by the report, but not in the release"
        for s, c in sorted(wanted - held) if s in {h for h, _ in held}
    ]
    return problems
