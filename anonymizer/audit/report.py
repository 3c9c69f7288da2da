"""The run report: every clip's audit, the privacy scan, gates, the release, and the decision.

``build_run_report`` makes the report ``anonymizer run`` writes (scope ``pipeline``: mesh-video
agreement, pixel leak, metadata). ``build_full_report`` adds action preservation and
re-identification (scope ``full``, written by ``anonymizer audit``). Both decide every subject
with :func:`subject_gates`, the one list of gates the release obeys too: the runner admits to
the release exactly the subjects :func:`release_entries` marks released, and the report lists
them. A report passes only when it is complete, every gate passes, at least one subject is
released, and no measurement came from a fake or dry-run adapter.

What this report calls "mesh-video agreement" (PCK@0.1, joint-angle correlation) compares
keypoints re-detected on the mesh video with the detections the fit was fitted to: it checks
that the render shows the fit, not that the fit is right. It is not accuracy.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Protocol

import numpy as np

from anonymizer.audit.action import normalised_preservation
from anonymizer.audit.config import SwitchableGate
from anonymizer.audit.records import (
    ActionPreservation,
    ClipAudit,
    Gate,
    PrivacyAudit,
    ReidAudit,
    ReleaseEntry,
    ReportScope,
    RunReport,
    Scenario,
    SubjectAudit,
    SwitchedOff,
    TrackAudit,
)

AGREEMENT_GATE = "mesh-video agreement with the fit, PCK@0.1 (not accuracy)"
ANGLE_GATE = "mesh-video agreement with the fit, mean joint-angle r (not accuracy)"
ACTION_GATE = "normalised action preservation"
REID_GATE = "re-identification after mitigation: top-1 above chance"
REID_RISE_GATE = "re-identification: rise of top-1 caused by the mitigation"
NOT_MEASURED_BY_RUN = "measured by `anonymizer audit`"


class StewardDecision(Protocol):
    """What the package stage's gate decided for a track (:class:`anonymizer.package.gate.GateDecision`)."""

    subject_id: str
    released: bool
    failed: list
    waived: list
    reasons: list[str]


def _gate(name: str, value: float | None, threshold: float, comparison: str, applies_to: str) -> Gate:
    if value is None:
        passed = False
    elif comparison == ">=":
        passed = value >= threshold
    else:
        passed = value <= threshold
    return Gate(name=name, value=value, threshold=threshold, comparison=comparison, passed=passed, applies_to=applies_to)


def clip_gates(clip: ClipAudit, audit_config, applies_to: str | None = None) -> list[Gate]:
    leak = clip.pixel_leak
    pixel = audit_config.pixel_leak
    to = applies_to or clip.clip_id
    return [
        _gate("mesh video audio streams", float(clip.mesh_video_audio_streams), 0, "<=", to),
        _gate("pixel leak: unexplained share of a frame", leak.worst_unexplained_fraction, pixel.max_unexplained_fraction, "<=", to),
        _gate("pixel leak: largest unexplained patch (px)", float(leak.worst_unexplained_region_px), pixel.max_unexplained_region_px, "<=", to),
        _gate(
            "pixel leak: similarity to the source frame",
            leak.worst_source_similarity if leak.source_compared else None,
            pixel.max_source_similarity,
            "<=",
            to,
        ),
    ]


def track_gates(track: TrackAudit, audit_config) -> list[Gate]:
    """Mesh-video agreement of one track. The angle gate is left out when no limb moved enough
    to correlate (nothing was measured, which is not r = 0)."""
    measured = [c for c in track.angle_correlation.values() if c is not None]
    gates = [_gate(AGREEMENT_GATE, track.pck_010 if track.frames_compared else None, audit_config.min_pck_010, ">=", track.subject_id)]
    if measured:
        gates.append(_gate(ANGLE_GATE, float(np.mean(measured)), audit_config.gates.min_angle_correlation, ">=", track.subject_id))
    return gates


def reid_gates(reid: ReidAudit | None, audit_config, applies_to: str) -> list[Gate]:
    """Re-identification after mitigation, per kind of feature: top-1 above chance, and the rise
    the mitigation caused (a mitigation that makes linking easier fails, whatever chance is)."""
    if reid is None:
        return [_gate(REID_GATE, None, audit_config.gates.max_reid_advantage, "<=", applies_to)]
    before = {r.features: r for r in reid.before}
    gates = []
    for result in reid.after:
        advantage = result.top1 - result.chance if result.top1 is not None and result.chance is not None else None
        gates.append(_gate(f"{REID_GATE} ({result.features})", advantage, audit_config.gates.max_reid_advantage, "<=", applies_to))
        prior = before.get(result.features)
        if prior is not None and prior.top1 is not None and result.top1 is not None:
            gates.append(_gate(f"{REID_RISE_GATE} ({result.features})", result.top1 - prior.top1, 0.0, "<=", applies_to))
    return gates


def mitigation_flags(reid: ReidAudit | None) -> list[str]:
    """A line for every kind of feature whose top-1 the mitigation raised."""
    if reid is None:
        return []
    before = {r.features: r for r in reid.before}
    flags = []
    for after in reid.after:
        prior = before.get(after.features)
        if prior is None or prior.top1 is None or after.top1 is None or after.top1 <= prior.top1:
            continue
        chance = f", chance {after.chance:.2f}" if after.chance is not None else ""
        flags.append(
            f"the {reid.mitigation} mitigation raised re-identification from {after.features}: "
            f"top-1 {prior.top1:.2f} -> {after.top1:.2f}{chance}"
        )
    return flags


def subject_gates(
    config,
    subject_id: str,
    clip: ClipAudit | None,
    action_value: float | None,
    reid: ReidAudit | None,
    scope: ReportScope,
    stand_ins: list[str] | None = None,
) -> list[Gate]:
    """Every gate one subject must pass to be released, the same for report and release.

    ``action_value`` is the subject's normalised action preservation (None: not measured);
    ``stand_ins`` the fake or dry-run adapters that scored it, whose value then counts as no
    measurement. The action and re-identification gates are left out when
    ``[audit.gates.switched_off]`` names them. In the pipeline scope they are not measured, and
    fail while on.
    """
    audit = config.audit
    gates: list[Gate] = []
    if clip is None:
        gates.append(_gate("clip audited", None, 1, ">=", subject_id))
    else:
        gates += clip_gates(clip, audit, subject_id)
        track = next((t for t in clip.tracks if t.subject_id == subject_id), None)
        gates += track_gates(track, audit) if track is not None else [_gate("track audited", None, 1, ">=", subject_id)]
    if audit.gates.is_on(SwitchableGate.ACTION_PRESERVATION):
        name = ACTION_GATE if scope is ReportScope.FULL else f"{ACTION_GATE} ({NOT_MEASURED_BY_RUN})"
        if stand_ins:
            name, action_value = f"{ACTION_GATE} (scored by {', '.join(stand_ins)}: a stand-in, no measurement)", None
        gates.append(_gate(name, action_value, audit.gates.min_normalised_preservation, ">=", subject_id))
    if audit.gates.is_on(SwitchableGate.REIDENTIFICATION):
        if scope is ReportScope.FULL:
            gates += reid_gates(reid, audit, subject_id)
        else:
            gates.append(_gate(f"{REID_GATE} ({NOT_MEASURED_BY_RUN})", None, audit.gates.max_reid_advantage, "<=", subject_id))
    return gates


def release_entries(
    decisions: Iterable[tuple[str, StewardDecision]], gates_of: Mapping[tuple[str, str], list[Gate]]
) -> list[ReleaseEntry]:
    """Who is released: a subject the package stage admitted (consent, confirmed child role,
    its clip's audit; or a waiver) whose every report gate passes, in every clip it appears in.

    The release takes a subject's sessions all or none (it admits subjects, not sessions), so a
    subject kept out of one clip is kept out of all: its other clips' entries name that clip.

    A subject the report gates that has no decision (its clip was not packaged) is listed, not
    released, so the release section names everyone the Subjects table does.

    Args:
        decisions: (clip id, the package gate's decision) of every fitted track.
        gates_of: (clip id, subject id) -> :func:`subject_gates` of that subject in that clip.
    """
    kept_out_of: dict[tuple[str, str], list[str]] = {}
    for clip_id, decision in decisions:
        kept_out = [] if decision.released else [f"release gate: {r}" for r in decision.reasons]
        gates = gates_of.get((clip_id, decision.subject_id))
        if gates is None:
            kept_out.append("no gate of the report covers it")
        else:
            kept_out += [g.name for g in gates if not g.passed]
        kept_out_of[(clip_id, decision.subject_id)] = kept_out
    for key in sorted(set(gates_of) - set(kept_out_of)):  # gated by the report, never reached the package gate
        kept_out_of[key] = ["release gate: no decision (its clip has no complete package output)"]
    waived = {(c, d.subject_id): [getattr(w, "value", str(w)) for w in d.waived] for c, d in decisions}
    waived = {key: waived.get(key, []) for key in kept_out_of}
    entries = []
    for (clip_id, subject_id), kept_out in kept_out_of.items():
        elsewhere = sorted(c for (c, s), k in kept_out_of.items() if s == subject_id and c != clip_id and k)
        kept_out = kept_out + [f"kept out in clip {c} (a subject's sessions are released all or none)" for c in elsewhere]
        entries.append(
            ReleaseEntry(
                subject_id=subject_id, clip_id=clip_id, released=not kept_out, decided_by=kept_out, waived=waived[(clip_id, subject_id)]
            )
        )
    return sorted(entries, key=lambda e: (e.clip_id, e.subject_id))


def withheld_for_privacy(entries: Iterable[ReleaseEntry], privacy: PrivacyAudit) -> list[ReleaseEntry]:
    """``entries`` with nobody released when the privacy scan found anything in the outputs: a
    source's name, path, timestamp or metadata, the secret, or audio. The scan runs over the
    release too, so a release it found anything in must not stand, whoever its gates admit."""
    entries = list(entries)
    if privacy.passed:
        return entries
    what = sorted({f.what for f in privacy.findings}) + (["audio streams"] if privacy.audio_streams_in_outputs else [])
    reason = f"privacy scan: {len(privacy.findings)} finding(s) in the outputs ({', '.join(what)})"
    return [e.model_copy(update={"released": False, "decided_by": [*e.decided_by, reason]}) for e in entries]


def released_subjects_of(entries: Iterable[ReleaseEntry]) -> set[str]:
    return {e.subject_id for e in entries if e.released}


def released_subjects(report: RunReport) -> set[str]:
    """The subjects the release may hold: exactly those the report marks released."""
    return released_subjects_of(report.release)


def pipeline_release(config, clips: list[ClipAudit], decisions: Iterable[tuple[str, StewardDecision]]) -> list[ReleaseEntry]:
    """The release section of the pipeline-scope report (what ``anonymizer run`` releases)."""
    decisions = list(decisions)
    by_clip = {c.clip_id: c for c in clips}
    gates_of = {(c, d.subject_id): subject_gates(config, d.subject_id, by_clip.get(c), None, None, ReportScope.PIPELINE) for c, d in decisions}
    return release_entries(decisions, gates_of)


def _switched_off(config) -> list[SwitchedOff]:
    return [SwitchedOff(gate=g.value, reason=r) for g, r in sorted(config.audit.gates.switched_off.items(), key=lambda i: i[0].value)]


def _run_gates(failed_inputs: int, privacy: PrivacyAudit) -> list[Gate]:
    return [
        _gate("inputs that failed a stage", float(failed_inputs), 0, "<=", "run"),
        _gate("metadata findings in outputs", float(len(privacy.findings)), 0, "<=", "run"),
        _gate("audio streams in outputs", float(privacy.audio_streams_in_outputs), 0, "<=", "run"),
    ]


def _missing_of_clips(clips: list[ClipAudit]) -> list[str]:
    missing = []
    for clip in clips:
        if not clip.pixel_leak.source_compared:
            missing.append(f"clip {clip.clip_id}: rendered frames not compared with the source")
        if not clip.tracks:
            missing.append(f"clip {clip.clip_id}: no fitted track")
    return missing


def _decided(complete: bool, privacy: PrivacyAudit, gates: list[Gate], release: list[ReleaseEntry], stand_ins: list[str], ok: bool) -> bool:
    return (
        complete
        and ok
        and privacy.passed
        and all(g.passed for g in gates)
        and any(e.released for e in release)
        and not stand_ins
    )


def build_run_report(
    config,
    clips: list[ClipAudit],
    failed_inputs: int,
    privacy: PrivacyAudit,
    decisions: Iterable[tuple[str, StewardDecision]] = (),
) -> RunReport:
    """The pipeline-scope report: it passes when it audited at least one clip, every clip and gate
    passed, the privacy scan found nothing, no input failed, nothing is missing, and it released
    someone. ``decisions``: (clip id, package gate decision) of every fitted track."""
    gates_config = config.audit.gates
    missing = _missing_of_clips(clips) + ([] if clips else ["no clip was audited"])
    for gate, what in ((SwitchableGate.ACTION_PRESERVATION, "action preservation"), (SwitchableGate.REIDENTIFICATION, "re-identification")):
        if gates_config.is_on(gate):
            missing.append(
                f"{what}: {NOT_MEASURED_BY_RUN}; the release needs it (or [audit.gates.switched_off] {gate.value} with a reason)"
            )
    release = withheld_for_privacy(pipeline_release(config, clips, decisions), privacy)
    gates = _run_gates(failed_inputs, privacy)
    complete = not missing
    return RunReport(
        pipeline=config.name,
        scope=ReportScope.PIPELINE,
        clips=clips,
        failed_inputs=failed_inputs,
        privacy=privacy,
        gates=gates,
        missing=missing,
        complete=complete,
        release=release,
        switched_off=_switched_off(config),
        passed=_decided(complete, privacy, gates, release, [], all(c.passed for c in clips)),
    )


def build_full_report(
    config,
    clips: list[ClipAudit],
    failed_inputs: int,
    privacy: PrivacyAudit,
    action: ActionPreservation | None,
    reid: ReidAudit | None,
    labelled: Mapping[tuple[str, str], str],
    extra_missing: list[str] | None = None,
    decisions: Iterable[tuple[str, StewardDecision]] = (),
) -> RunReport:
    """The full report with per-subject gates and the release.

    Args:
        labelled: (clip id, subject id) -> action of every labelled track; a subject in several
            clips has an entry (and a row of gates) for each.
        extra_missing: measurements the caller could not make (said plainly in the report).
        decisions: (clip id, package gate decision) of every fitted track; a fitted subject
            that is not labelled has no action measured, so it is released only with the
            action gate switched off.
    """
    audit = config.audit
    action_on = audit.gates.is_on(SwitchableGate.ACTION_PRESERVATION)
    reid_on = audit.gates.is_on(SwitchableGate.REIDENTIFICATION)
    missing = _missing_of_clips(clips) + list(extra_missing or [])
    if action is None:
        missing.append("action preservation")
    elif not action.complete:
        missing.append("action preservation: " + (f"{len(action.failures)} failed call(s)" if action.failures else "a scenario has no scores"))
    if reid is None:
        missing.append("re-identification")
    if not labelled:
        missing.append("no labelled clip")
    if not reid_on:
        missing = [m for m in missing if not m.startswith("re-identification")]
    if not action_on:
        missing = [m for m in missing if not m.startswith("action preservation")]

    floor = ceiling = None
    if action is not None:
        f = action.overall.scenarios.get(Scenario.FLOOR)
        c = action.overall.scenarios.get(Scenario.CEILING)
        floor, ceiling = (f.mean if f else None), (c.mean if c else None)

    def action_value(clip_id: str) -> float | None:
        same = action.per_clip_same_child.get(clip_id) if action is not None else None
        return normalised_preservation(same, floor, ceiling) if None not in (same, floor, ceiling) else None

    stand_ins = list(action.stand_ins) if action is not None else []
    by_clip = {c.clip_id: c for c in clips}
    subjects = []
    for (clip_id, subject_id), label in sorted(labelled.items(), key=lambda item: (item[0][1], item[0][0])):
        gates = subject_gates(config, subject_id, by_clip.get(clip_id), action_value(clip_id), reid, ReportScope.FULL, stand_ins)
        subjects.append(SubjectAudit(subject_id=subject_id, clip_id=clip_id, action=label, gates=gates, passed=all(g.passed for g in gates)))

    decisions = list(decisions)
    gates_of = {(s.clip_id, s.subject_id): s.gates for s in subjects}
    for clip_id, decision in decisions:
        if (clip_id, decision.subject_id) not in gates_of:  # fitted, not labelled: no action measured for it
            gates_of[(clip_id, decision.subject_id)] = subject_gates(config, decision.subject_id, by_clip.get(clip_id), None, reid, ReportScope.FULL)
    release = withheld_for_privacy(release_entries(decisions, gates_of), privacy)

    gates = _run_gates(failed_inputs, privacy)
    if action is not None and action_on:
        norm = action.overall.normalised_preservation
        name, value = f"{ACTION_GATE} (all clips)", (norm.mean if norm else None)
        if stand_ins:
            name, value = f"{name} (scored by a stand-in: no measurement)", None
        gates.append(_gate(name, value, audit.gates.min_normalised_preservation, ">=", "run"))
    if reid is not None and reid_on:
        gates += reid_gates(reid, audit, "run")
    complete = not missing
    ok = bool(subjects) and all(s.passed for s in subjects)
    return RunReport(
        pipeline=config.name,
        scope=ReportScope.FULL,
        clips=clips,
        failed_inputs=failed_inputs,
        privacy=privacy,
        action_preservation=action,
        reidentification=reid,
        subjects=subjects,
        gates=gates,
        missing=missing,
        complete=complete,
        release=release,
        switched_off=_switched_off(config),
        stand_ins=stand_ins,
        flags=mitigation_flags(reid),
        passed=_decided(complete, privacy, gates, release, stand_ins, ok),
    )
