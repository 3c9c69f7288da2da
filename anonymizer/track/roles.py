"""Who each track is: a roster of subjects, per-clip overrides, and proposals from apparent age.

Every track ends in a :class:`~anonymizer.core.records.TrackRole`; packaging releases only a
track that is a confirmed, consented child (:func:`releasable`).

**Roster** (one per study; CSV with a header row, or TOML with one ``[[subject]]`` table each):

=============  ===========================================================================
``label``      the steward's code for the subject (``C01``); never written to any output
``role``       ``child``, ``adult`` or ``other``
``age_months`` age at the session, whole months (optional)
``sex``        ``f``, ``m`` or ``x`` (optional)
``height_cm``  measured standing height (optional)
``consent``    ``yes``/``no`` (``true``/``false``, ``1``/``0``): consent to release
=============  ===========================================================================

Missing consent means no consent. A roster that lacks the ``consent``, ``age_months`` or
``height_cm`` column altogether, or lists no subject, is read with a warning naming what it lacks.

**Override** (one per clip, ``<overrides_dir>/<clip_id>.toml``, written by the steward after
looking at the tracks; :func:`override_template` drafts one)::

    clip = "<clip_id>"          # optional; checked when given
    child_present = true        # optional: a child is in this clip, whichever track it is
    [[track]]
    id = 0
    subject = "C01"             # a roster label: role and consent come from the roster
    [[track]]
    id = 2
    role = "adult"              # or a role alone (an unlisted adult, a robot, a poster: "other")
    [[track]]
    id = 3
    same_as = 0                 # the tracker split one person in two: track 3 is merged into 0
    [[track]]
    id = 4
    drop = true                 # a false track (a reflection, a poster): not fitted, never released

Each entry gives exactly one of ``subject``, ``role``, ``same_as`` and ``drop``. ``anonymizer
review`` writes these files from the steward's overlay preview. ``child_present`` is for a clip
whose child no track shows yet (missed, or tracked too weakly to name): the clip is searched
with a confirmed child's thresholds (:func:`confirms_child`), and its tracks named on the next
look.

How a track gets its role, first rule that applies:

1. the override names it: basis ``override``, confirmed; consent only from a roster subject;
2. the roster has exactly one subject whose age (within ``roster_age_tolerance_years``) and
   measured height (within ``roster_height_tolerance_m``) fit the track, and that subject fits
   no other track: basis ``roster``. An adult or other is confirmed (leaving someone out is
   safe); a child is not: two children of one age look alike to the pipeline, and releasing the
   wrong one would breach consent, so a child needs the override;
3. otherwise a proposal from the apparent age (adult from ``adult_min_age_years``) or, without
   one, the standing height (adult from ``adult_min_height_m``): basis ``proposed``, unconfirmed;
4. with neither: ``unassigned``, basis ``none``.
"""

from __future__ import annotations

import csv
import io
import logging
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Sequence

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from anonymizer.core.errors import InputError
from anonymizer.core.records import Role, RoleBasis, TrackRole
from anonymizer.track.config import RolesConfig

logger = logging.getLogger(__name__)

_TRUE = {"yes", "y", "true", "1"}
_FALSE = {"no", "n", "false", "0", ""}
ROSTER_COLUMNS = ("label", "role", "age_months", "sex", "height_cm", "consent")
# Optional columns whose absence from a whole roster is almost always a mistake, and what it costs.
_MISSING_COLUMN_COST = {
    "consent": "no subject has consented, so nobody is released",
    "age_months": "no age prior and no matching by age",
    "height_cm": "no measured-height prior and no matching by height",
}


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class RosterSubject(_Frozen):
    label: str = Field(min_length=1)
    role: Literal[Role.CHILD, Role.ADULT, Role.OTHER]
    age_months: int | None = Field(None, ge=0, le=1500)
    sex: Literal["f", "m", "x"] | None = None
    height_cm: float | None = Field(None, gt=20, lt=260)
    consent: bool = False

    @property
    def age_years(self) -> float | None:
        return None if self.age_months is None else self.age_months / 12.0


class Roster(_Frozen):
    subjects: list[RosterSubject]

    def get(self, label: str) -> RosterSubject | None:
        return next((s for s in self.subjects if s.label == label), None)


class TrackOverride(_Frozen):
    id: int = Field(ge=0)
    subject: str | None = Field(None, min_length=1)
    role: Literal[Role.CHILD, Role.ADULT, Role.OTHER] | None = None
    same_as: int | None = Field(None, ge=0, description="the same person as this track (a tracker split): merged into it before the fit")
    drop: bool = Field(False, description="a false track: not fitted, never released")

    @property
    def choices(self) -> int:
        return sum((self.subject is not None, self.role is not None, self.same_as is not None, self.drop))


class ClipOverrides(_Frozen):
    clip: str | None = None
    child_present: bool = Field(
        False, description="the steward says a child is in this clip, without naming a track: it is searched as for a confirmed child"
    )
    track: list[TrackOverride] = Field(default_factory=list)
    # The file it was read from, for messages only: private attributes join neither the dump
    # nor the fit's key, so moving the steward's folder refits nothing.
    _file: Path | None = PrivateAttr(None)

    @property
    def file(self) -> Path | None:
        return self._file

    def merged(self) -> dict[int, int]:
        """Track id -> the track it is merged into."""
        return {t.id: t.same_as for t in self.track if t.same_as is not None}

    def dropped(self) -> set[int]:
        return {t.id for t in self.track if t.drop}


@dataclass(frozen=True)
class TrackEvidence:
    """What the pipeline knows of one track when roles are given."""

    track_id: int
    subject_id: str
    apparent_age_years: float | None = None  # from the fitted body model
    height_m: float | None = None  # fitted standing height
    adult_probability: float | None = None  # the keypoint estimator's P(16 or older)


@dataclass(frozen=True)
class RoleDecision:
    """A track's role, and the roster label behind it: the label is the steward's private
    knowledge and must never reach an output (keep it beside the pseudonym map)."""

    role: TrackRole
    label: str | None


def _problems(exc: ValidationError, prefix: str) -> list[str]:
    return [f"{prefix}{'.'.join(str(p) for p in issue['loc'])}: {issue['msg']}" for issue in exc.errors()]


def _bool(value: Any) -> Any:
    if isinstance(value, str):
        lowered = value.strip().lower()
        if lowered in _TRUE:
            return True
        if lowered in _FALSE:
            return False
    return value


def _clean_row(row: dict[str, Any]) -> dict[str, Any]:
    cleaned = {k.strip() if isinstance(k, str) else k: (v.strip() if isinstance(v, str) else v) for k, v in row.items()}
    for key in ("age_months", "height_cm", "sex"):
        if cleaned.get(key) == "":
            cleaned[key] = None
    if isinstance(cleaned.get("sex"), str):
        cleaned["sex"] = cleaned["sex"].lower()
    if isinstance(cleaned.get("role"), str):
        cleaned["role"] = cleaned["role"].lower()
    if "consent" in cleaned:
        cleaned["consent"] = _bool(cleaned["consent"])
    return cleaned


def load_roster(path: str | Path) -> Roster:
    """Read a CSV or TOML roster (by suffix); every problem is reported with its row and field.

    Raises:
        InputError: unreadable, malformed, or a duplicate label.
    """
    path = Path(path)
    if path.suffix.lower() not in (".csv", ".toml"):
        raise InputError(path, "a roster is a .csv or .toml file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, f"cannot read the roster ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise InputError(path, "the roster is not UTF-8 text") from exc
    problems: list[str] = []
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise InputError(path, f"not valid TOML ({exc})") from exc
        rows = data.get("subject")
        if not isinstance(rows, list) or set(data) - {"subject"}:
            raise InputError(path, "a TOML roster holds only [[subject]] tables")
        where = [f"subject[{i}]." for i in range(len(rows))]
        columns = {k for row in rows if isinstance(row, dict) for k in row}
    else:
        reader = csv.DictReader(io.StringIO(text))
        header = [h.strip() for h in (reader.fieldnames or [])]
        unknown = sorted(set(header) - set(ROSTER_COLUMNS))
        if "label" not in header or "role" not in header or unknown:
            raise InputError(path, f"the header must name label and role and only {', '.join(ROSTER_COLUMNS)}" + (f" (unknown: {', '.join(unknown)})" if unknown else ""))
        rows = list(reader)
        where = [f"row {i + 2} " for i in range(len(rows))]
        columns = set(header)
    subjects = []
    for prefix, row in zip(where, rows):
        if not isinstance(row, dict):
            problems.append(f"{prefix}: expected a table")
            continue
        try:
            subjects.append(RosterSubject.model_validate(_clean_row(row)))
        except ValidationError as exc:
            problems.extend(_problems(exc, prefix))
    labels = [str(row.get("label", "")).strip() for row in rows if isinstance(row, dict)]
    problems.extend(f"label {label!r} appears more than once" for label in sorted({l for l in labels if labels.count(l) > 1}))
    if problems:
        raise InputError(path, "; ".join(problems))
    _warn_what_is_missing(path, columns, subjects)
    return Roster(subjects=subjects)


def _warn_what_is_missing(path: Path, columns: set[str], subjects: list[RosterSubject]) -> None:
    if not subjects:
        logger.warning("%s: the roster lists no subject: no track can be named as a roster subject, so nobody is released", path)
        return
    missing = [c for c in _MISSING_COLUMN_COST if c not in columns]
    if missing:
        logger.warning(
            "%s: the roster has no %s column%s: %s", path, ", ".join(missing), "s" if len(missing) > 1 else "",
            "; ".join(_MISSING_COLUMN_COST[c] for c in missing),
        )


def overrides_path(overrides_dir: Path, clip_id: str) -> Path:
    return Path(overrides_dir) / f"{clip_id}.toml"


def load_overrides(path: str | Path, clip_id: str | None = None) -> ClipOverrides:
    """Read one clip's override file.

    Raises:
        InputError: unreadable or malformed, a track named twice, an entry with both or neither
            of ``subject`` and ``role``, or ``clip`` naming another clip.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(path, f"cannot read the override file ({exc.strerror or exc})") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid TOML ({exc})") from exc
    try:
        overrides = ClipOverrides.model_validate(data)
    except ValidationError as exc:
        raise InputError(path, "; ".join(_problems(exc, ""))) from exc
    problems = []
    if clip_id is not None and overrides.clip is not None and overrides.clip != clip_id:
        problems.append(f"clip: names {overrides.clip!r}, the file is for {clip_id!r}")
    ids = [t.id for t in overrides.track]
    problems.extend(f"track {i} is named more than once" for i in sorted({i for i in ids if ids.count(i) > 1}))
    merged, dropped = overrides.merged(), overrides.dropped()
    for index, entry in enumerate(overrides.track):
        if entry.choices != 1:
            problems.append(f"track[{index}]: give exactly one of subject and role (or same_as, or drop = true, alone)")
        elif entry.same_as is not None and (entry.same_as == entry.id or entry.same_as in merged or entry.same_as in dropped):
            problems.append(f"track {entry.id}: same_as must name another track that is neither merged nor dropped")
    if problems:
        raise InputError(path, "; ".join(problems))
    overrides._file = path
    return overrides


def propose_role(evidence: TrackEvidence, config: RolesConfig) -> Role:
    """Child or adult from the keypoint estimator's probability, else apparent age, else height;
    unassigned with none of them."""
    if evidence.adult_probability is not None:
        return Role.ADULT if evidence.adult_probability >= 0.5 else Role.CHILD
    if evidence.apparent_age_years is not None:
        return Role.ADULT if evidence.apparent_age_years >= config.adult_min_age_years else Role.CHILD
    if evidence.height_m is not None:
        return Role.ADULT if evidence.height_m >= config.adult_min_height_m else Role.CHILD
    return Role.UNASSIGNED


def _fits(subject: RosterSubject, evidence: TrackEvidence, config: RolesConfig) -> bool:
    checked = False
    if subject.age_years is not None and evidence.apparent_age_years is not None:
        if abs(subject.age_years - evidence.apparent_age_years) > config.roster_age_tolerance_years:
            return False
        checked = True
    if subject.height_cm is not None and evidence.height_m is not None:
        if abs(subject.height_cm / 100.0 - evidence.height_m) > config.roster_height_tolerance_m:
            return False
        checked = True
    if not checked and subject.role == Role.ADULT and evidence.adult_probability is not None:
        # A roster adult without age or height: the estimator's verdict is what there is.
        return evidence.adult_probability >= 0.5
    return checked


def assign_roles(
    evidence: Sequence[TrackEvidence],
    config: RolesConfig,
    roster: Roster | None = None,
    overrides: ClipOverrides | None = None,
    *,
    overrides_file: Path | None = None,
) -> list[RoleDecision]:
    """A role for every track, by the rules of the module docstring, in ``evidence`` order.

    Raises:
        InputError: the override names a track the clip lacks or a label the roster lacks
            (the message names the file ``overrides`` was read from, else ``overrides_file``).
    """
    by_track = {e.track_id: e for e in evidence}
    decided: dict[int, RoleDecision] = {}
    problems = []
    merged = overrides.merged() if overrides else {}
    for entry in overrides.track if overrides else []:
        if entry.same_as is not None:
            # A merged track is part of its target now (merge_tracks); only the target is a track.
            if entry.same_as not in by_track:
                problems.append(f"track {entry.id}: same_as names track {entry.same_as}, not a track of this clip (tracks: {sorted(set(by_track) | set(merged))})")
            continue
        if entry.id not in by_track:
            problems.append(f"track {entry.id} is not a track of this clip (tracks: {sorted(by_track)})")
            continue
        track = by_track[entry.id]
        if entry.drop:
            role, consented, label = Role.OTHER, False, None
        elif entry.subject is not None:
            subject = roster.get(entry.subject) if roster else None
            if subject is None:
                problems.append(f"track {entry.id}: subject {entry.subject!r} is not in the roster")
                continue
            role, consented, label = subject.role, subject.consent, subject.label
        else:
            role, consented, label = entry.role, False, None
        decided[entry.id] = RoleDecision(
            TrackRole(track_id=entry.id, subject_id=track.subject_id, role=role, basis=RoleBasis.OVERRIDE, confirmed=True, consented=consented, apparent_age_years=track.apparent_age_years),
            label,
        )
    if problems:
        raise InputError((overrides.file if overrides else None) or overrides_file or "override file", "; ".join(problems))
    if roster is not None:
        open_tracks = [e for e in evidence if e.track_id not in decided]
        taken = {d.label for d in decided.values() if d.label}
        free = [s for s in roster.subjects if s.label not in taken]
        fits = {e.track_id: [s for s in free if _fits(s, e, config)] for e in open_tracks}
        for track in open_tracks:
            candidates = fits[track.track_id]
            if len(candidates) != 1:
                continue
            subject = candidates[0]
            if sum(subject in c for c in fits.values()) != 1:
                continue
            confirmed = subject.role != Role.CHILD
            decided[track.track_id] = RoleDecision(
                TrackRole(track_id=track.track_id, subject_id=track.subject_id, role=subject.role, basis=RoleBasis.ROSTER, confirmed=confirmed, consented=subject.consent and confirmed, apparent_age_years=track.apparent_age_years),
                subject.label,
            )
    out = []
    for track in evidence:
        if track.track_id not in decided:
            role = propose_role(track, config)
            basis = RoleBasis.NONE if role == Role.UNASSIGNED else RoleBasis.PROPOSED
            p = track.adult_probability
            confidence = None if p is None or role == Role.UNASSIGNED else (p if role == Role.ADULT else 1.0 - p)
            decided[track.track_id] = RoleDecision(
                TrackRole(
                    track_id=track.track_id, subject_id=track.subject_id, role=role, basis=basis, confirmed=False, consented=False,
                    apparent_age_years=track.apparent_age_years, role_confidence=confidence,
                ),  # fmt: skip
                None,
            )
        out.append(decided[track.track_id])
    return out


def merge_tracks(per_track: dict[int, dict[int, Any]], overrides: ClipOverrides | None, *, overrides_file: Path | None = None) -> dict[int, dict[int, Any]]:
    """``per_track`` (track id -> {frame: observation}) with every ``same_as`` track merged into
    its target; the input is left as it is.

    Raises:
        InputError: a merged track or its target is not in the clip, or both hold the same
            frame (one person is not in two places at once).
    """
    merged = overrides.merged() if overrides else {}
    if not merged:
        return per_track
    out = {t: dict(frames) for t, frames in per_track.items() if t not in merged}
    problems = []
    for source, target in sorted(merged.items()):
        if source not in per_track or target not in per_track:
            missing = source if source not in per_track else target
            problems.append(f"track {source}: same_as {target}: track {missing} is not a track of this clip (tracks: {sorted(per_track)})")
            continue
        shared = sorted(set(per_track[source]) & set(out[target]))
        if shared:
            problems.append(f"tracks {source} and {target} both appear in frame {shared[0]} ({len(shared)} frame(s)): they cannot be one person")
            continue
        out[target].update(per_track[source])
    if problems:
        raise InputError((overrides.file if overrides else None) or overrides_file or "override file", "; ".join(problems))
    return {t: dict(sorted(frames.items())) for t, frames in sorted(out.items())}


def releasable(role: TrackRole) -> bool:
    """Only a confirmed, consented child is released."""
    return role.role == Role.CHILD and role.confirmed and role.consented


def override_template(clip_id: str, roles: Sequence[TrackRole]) -> str:
    """A draft override file for a clip, one entry per track, for the steward to edit.

    Confirmed roles are written as they stand; every other entry is commented out, so that
    nothing is confirmed until the steward has looked and uncommented it.
    """
    lines = [f'clip = "{clip_id}"', ""]
    for role in roles:
        age = f", apparent age {role.apparent_age_years:.1f} y" if role.apparent_age_years is not None else ""
        state = "confirmed" if role.confirmed else "unconfirmed"
        lines.append(f"# track {role.track_id}: {role.role.value} ({role.basis.value}, {state}{age})")
        entry = ["[[track]]", f"id = {role.track_id}", f'role = "{role.role.value}"  # or: subject = "<roster label>"']
        if not role.confirmed or role.role == Role.UNASSIGNED:
            entry = ["# " + line for line in entry]
        lines += entry + [""]
    return "\n".join(lines)


def load_clip_overrides(overrides_dir: Path | None, clip_id: str) -> ClipOverrides | None:
    """The override file of one clip in the steward's folder, or None when it has none."""
    if overrides_dir is None:
        return None
    path = overrides_path(Path(overrides_dir), clip_id)
    return load_overrides(path, clip_id) if path.is_file() else None


def confirms_child(roster: Roster | None, overrides: ClipOverrides | None) -> bool:
    """Whether the steward confirms a child in this clip's session: its override file says a
    child is present (``child_present``), names a track as a roster subject whose role is
    child, or gives a track the role child. The
    detector and tracker then search with lower thresholds there
    (:meth:`~anonymizer.keypoints.config.KeypointsConfig.for_confirmed_child`,
    :meth:`~anonymizer.track.config.TrackConfig.for_confirmed_child`); a roster alone lists a
    study's children, not who is in which session, so it confirms nobody."""
    if overrides is not None and overrides.child_present:
        return True
    for entry in overrides.track if overrides is not None else []:
        if entry.role == Role.CHILD:
            return True
        subject = roster.get(entry.subject) if (roster is not None and entry.subject is not None) else None
        if subject is not None and subject.role == Role.CHILD:
            return True
    return False
