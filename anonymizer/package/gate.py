"""The release gate: which fitted subjects may be packaged, and why the others may not.

A subject is released only when every check passes:

- ``consent``: the steward's roster records consent for it (``TrackRole.consented``);
- ``audit``: its track passed the audit (``TrackAudit.passed`` of the clip's audit);
- ``role``: its role is ``child`` and confirmed by the roster or an override file.

A check fails closed: no roles file, no role for a track, or no audit entry for it counts as a
failure. ``PackageConfig.gate_overrides`` may waive ``consent``, ``audit`` or ``role`` with a
written ``override_reason``; every waiver used is recorded per subject and ends up in the release
manifest. The ``role`` waiver admits unconfirmed or unassigned roles, never a confirmed adult or
other: a steward's decision is not overridden.

Roles file: ``roles.json`` in the fit stage's output folder, ``{"roles": [TrackRole, ...]}``
(one entry per fitted track, see :class:`~anonymizer.core.records.TrackRole`). Absent, every
track is unassigned and unconfirmed, without consent.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.audit.records import ClipAudit
from anonymizer.core.errors import StageError
from anonymizer.core.records import FitTrack, Role, RoleBasis, TrackRole
from anonymizer.package.config import GateCheck

logger = logging.getLogger(__name__)

ROLES_FILE = "roles.json"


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


def load_roles(fit_dir: Path) -> dict[int, TrackRole]:
    """Track id -> role from ``<fit_dir>/roles.json``; empty when the file is absent.

    Raises :class:`StageError` when the file exists but is malformed or lists a track twice.
    """
    path = Path(fit_dir) / ROLES_FILE
    if not path.is_file():
        logger.warning("no %s in the fit output: every track counts as unassigned", ROLES_FILE)
        return {}
    try:
        payload = json.loads(path.read_text(encoding="utf-8"))
        roles = [TrackRole.model_validate(r) for r in payload["roles"]]
    except (OSError, ValueError, KeyError, TypeError, ValidationError) as exc:
        raise StageError("package", ROLES_FILE, f"unreadable roles file ({exc})") from exc
    by_track: dict[int, TrackRole] = {}
    for role in roles:
        if role.track_id in by_track:
            raise StageError("package", ROLES_FILE, f"track {role.track_id} listed twice")
        by_track[role.track_id] = role
    return by_track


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
        reasons.append(f"audit failed (PCK@0.1 {track_audit.pck_010:.2f})")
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
