"""The steward's decisions on a clip's tracks, written as the override file the fit reads.

A steward looks at the overlay preview (:mod:`anonymizer.review.preview`) and decides, per
track: who it is (a roster label), its role, that it is the same person as another track (a
tracker split), that it is false (a reflection, a poster), or that the proposed role stands.
:func:`apply_decisions` merges those into the clip's existing override file, checks them against
the preview's tracks and the roster, and returns the new file's text; the format is
:mod:`anonymizer.track.roles`'s, so nobody types a clip id or edits TOML by hand.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Sequence

from anonymizer.core.errors import InputError
from anonymizer.core.sealing import sealed
from anonymizer.review.preview import PreviewTracks
from anonymizer.track.roles import ClipOverrides, Roster, TrackOverride, load_overrides, overrides_path

ROLES = ("child", "adult", "other")
OVERRIDES_DIR = "overrides"


def default_overrides_dir(private_dir: Path) -> Path:
    """Where ``anonymizer review`` writes when the run named no ``--overrides-dir``; ``anonymizer
    run`` reads it when it exists."""
    return Path(private_dir) / OVERRIDES_DIR


@dataclass(frozen=True)
class Decision:
    """One decision on one track."""

    track_id: int
    kind: Literal["subject", "role", "same_as", "drop", "confirm"]
    value: str | int | None = None


def parse_pairs(values: Sequence[str], option: str) -> list[tuple[int, str]]:
    """``["0=C01", "2=adult"]`` -> ``[(0, "C01"), (2, "adult")]``; a bad one names the option."""
    pairs = []
    for value in values:
        track, sep, rest = value.partition("=")
        if not sep or not track.strip().isdigit() or not rest.strip():
            raise InputError(option, f"{value!r} is not TRACK=VALUE (a track id, '=', then a value)")
        pairs.append((int(track), rest.strip()))
    return pairs


def parse_ids(values: Sequence[str], option: str) -> list[int]:
    ids = []
    for value in values:
        if not value.strip().isdigit():
            raise InputError(option, f"{value!r} is not a track id")
        ids.append(int(value))
    return ids


def _entry(decision: Decision, preview: PreviewTracks) -> TrackOverride:
    if decision.kind == "subject":
        return TrackOverride(id=decision.track_id, subject=str(decision.value))
    if decision.kind == "role":
        return TrackOverride(id=decision.track_id, role=str(decision.value))
    if decision.kind == "same_as":
        return TrackOverride(id=decision.track_id, same_as=int(decision.value))
    if decision.kind == "drop":
        return TrackOverride(id=decision.track_id, drop=True)
    track = next(t for t in preview.tracks if t.track_id == decision.track_id)
    return TrackOverride(id=decision.track_id, role=track.role)


def check_decisions(decisions: Sequence[Decision], preview: PreviewTracks, roster: Roster | None) -> list[str]:
    """Every problem with ``decisions``, each naming its track."""
    tracks = {t.track_id: t for t in preview.tracks}
    problems = []
    seen: dict[int, str] = {}
    for d in decisions:
        if d.track_id not in tracks:
            problems.append(f"track {d.track_id} is not a track of clip {preview.clip_id} (tracks: {sorted(tracks)})")
            continue
        if d.track_id in seen:
            problems.append(f"track {d.track_id}: two decisions ({seen[d.track_id]} and {d.kind}); give one")
        seen[d.track_id] = d.kind
        if d.kind == "role" and d.value not in ROLES:
            problems.append(f"track {d.track_id}: role {d.value!r} is not one of {', '.join(ROLES)}")
        if d.kind == "subject" and roster is not None and roster.get(str(d.value)) is None:
            problems.append(f"track {d.track_id}: subject {d.value!r} is not in the roster")
        if d.kind == "same_as" and (d.value == d.track_id or d.value not in tracks):
            problems.append(f"track {d.track_id}: same as {d.value}: name another track of the clip (tracks: {sorted(tracks)})")
        if d.kind == "confirm" and tracks[d.track_id].role not in ROLES:
            problems.append(f"track {d.track_id}: its role is {tracks[d.track_id].role}, nothing to confirm; give --role or --name")
    return problems


def to_toml(overrides: ClipOverrides) -> str:
    """The override file's text (strings written as TOML basic strings, JSON escapes)."""
    lines = [f"clip = {json.dumps(overrides.clip)}", ""] if overrides.clip else []
    for entry in sorted(overrides.track, key=lambda t: t.id):
        lines += ["[[track]]", f"id = {entry.id}"]
        if entry.subject is not None:
            lines.append(f"subject = {json.dumps(entry.subject)}")
        if entry.role is not None:
            lines.append(f"role = {json.dumps(entry.role.value)}")
        if entry.same_as is not None:
            lines.append(f"same_as = {entry.same_as}")
        if entry.drop:
            lines.append("drop = true")
        lines.append("")
    return "\n".join(lines)


def apply_decisions(overrides_dir: Path, preview: PreviewTracks, decisions: Sequence[Decision], roster: Roster | None = None) -> Path:
    """Merge ``decisions`` into ``<overrides_dir>/<clip_id>.toml`` (created when absent) and
    write it; a track's new decision replaces its old entry. Returns the file.

    Raises:
        InputError: a decision names a track the clip lacks, an unknown role or roster label,
            or the file as it stands cannot be read; nothing is written then.
    """
    problems = check_decisions(decisions, preview, roster)
    path = overrides_path(Path(overrides_dir), preview.clip_id)
    if problems:
        raise InputError(path, "; ".join(problems))
    current = load_overrides(path, preview.clip_id) if path.is_file() else ClipOverrides(clip=preview.clip_id)
    decided = {d.track_id: _entry(d, preview) for d in decisions}
    entries = [t for t in current.track if t.id not in decided] + list(decided.values())
    updated = ClipOverrides(clip=preview.clip_id, track=entries)
    text = to_toml(updated)
    with sealed(path) as partial:
        partial.write_text(text, encoding="utf-8")
        try:
            load_overrides(partial, preview.clip_id)  # the fit's own reader accepts it, or nothing is replaced
        except InputError as exc:
            raise InputError(path, exc.problem) from exc
    return path
