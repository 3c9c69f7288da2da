"""The run report: every clip's audit, the privacy scan, gates, and the decision.

``build_run_report`` makes the report ``anonymizer run`` writes (scope ``pipeline``: fidelity,
pixel leak, metadata). ``build_full_report`` adds action preservation and re-identification
(scope ``full``, written by ``anonymizer audit``), with per-subject gates. A report passes only
when it is complete (nothing its scope needs is missing) and every gate passes.
"""

from __future__ import annotations

import numpy as np

from anonymizer.audit.action import normalised_preservation
from anonymizer.audit.records import (
    ActionPreservation,
    ClipAudit,
    Gate,
    PrivacyAudit,
    ReidAudit,
    ReportScope,
    RunReport,
    Scenario,
    SubjectAudit,
)


def _gate(name: str, value: float | None, threshold: float, comparison: str, applies_to: str) -> Gate:
    if value is None:
        passed = False
    elif comparison == ">=":
        passed = value >= threshold
    else:
        passed = value <= threshold
    return Gate(name=name, value=value, threshold=threshold, comparison=comparison, passed=passed, applies_to=applies_to)


def clip_gates(clip: ClipAudit, audit_config) -> list[Gate]:
    leak = clip.pixel_leak
    pixel = audit_config.pixel_leak
    return [
        _gate("mesh video audio streams", float(clip.mesh_video_audio_streams), 0, "<=", clip.clip_id),
        _gate("pixel leak: unexplained share of a frame", leak.worst_unexplained_fraction, pixel.max_unexplained_fraction, "<=", clip.clip_id),
        _gate("pixel leak: largest unexplained patch (px)", float(leak.worst_unexplained_region_px), pixel.max_unexplained_region_px, "<=", clip.clip_id),
        _gate(
            "pixel leak: similarity to the source frame",
            leak.worst_source_similarity if leak.source_compared else None,
            pixel.max_source_similarity,
            "<=",
            clip.clip_id,
        ),
    ]


def track_gates(track, clip_id: str, audit_config) -> list[Gate]:
    measured = [c for c in track.angle_correlation.values() if c is not None]
    gates = [_gate("PCK@0.1 of re-detected keypoints", track.pck_010 if track.frames_compared else None, audit_config.min_pck_010, ">=", track.subject_id)]
    if measured:
        gates.append(
            _gate("mean joint-angle correlation", float(np.mean(measured)), audit_config.gates.min_angle_correlation, ">=", track.subject_id)
        )
    return gates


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


def build_run_report(config, clips: list[ClipAudit], failed_inputs: int, privacy: PrivacyAudit) -> RunReport:
    """The pipeline-scope report: it passes when it audited at least one clip, every clip and gate
    passed, the privacy scan found nothing, no input failed, and nothing is missing."""
    missing = _missing_of_clips(clips) + ([] if clips else ["no clip was audited"])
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
        passed=complete and privacy.passed and all(c.passed for c in clips) and all(g.passed for g in gates),
    )


def build_full_report(
    config,
    clips: list[ClipAudit],
    failed_inputs: int,
    privacy: PrivacyAudit,
    action: ActionPreservation | None,
    reid: ReidAudit | None,
    labelled: dict[str, tuple[str, str]],
    extra_missing: list[str] | None = None,
) -> RunReport:
    """The full report with per-subject gates.

    Args:
        labelled: subject id -> (clip id, action) of every labelled track.
        extra_missing: measurements the caller could not make (said plainly in the report).
    """
    audit = config.audit
    missing = _missing_of_clips(clips) + list(extra_missing or [])
    if action is None:
        missing.append("action preservation")
    elif not action.complete:
        missing.append("action preservation: " + (f"{len(action.failures)} failed call(s)" if action.failures else "a scenario has no scores"))
    if reid is None:
        missing.append("re-identification")
    if not labelled:
        missing.append("no labelled clip")

    floor = ceiling = None
    if action is not None:
        f = action.overall.scenarios.get(Scenario.FLOOR)
        c = action.overall.scenarios.get(Scenario.CEILING)
        floor, ceiling = (f.mean if f else None), (c.mean if c else None)

    by_clip = {c.clip_id: c for c in clips}
    subjects = []
    for subject_id, (clip_id, label) in sorted(labelled.items()):
        clip = by_clip.get(clip_id)
        gates: list[Gate] = []
        if clip is None:
            gates.append(_gate("clip audited", None, 1, ">=", subject_id))
        else:
            gates += clip_gates(clip, audit)
            track = next((t for t in clip.tracks if t.subject_id == subject_id), None)
            gates += track_gates(track, clip_id, audit) if track is not None else [_gate("track audited", None, 1, ">=", subject_id)]
        same = action.per_clip_same_child.get(clip_id) if action is not None else None
        value = normalised_preservation(same, floor, ceiling) if None not in (same, floor, ceiling) else None
        gates.append(_gate("normalised action preservation", value, audit.gates.min_normalised_preservation, ">=", subject_id))
        subjects.append(SubjectAudit(subject_id=subject_id, clip_id=clip_id, action=label, gates=gates, passed=all(g.passed for g in gates)))

    gates = _run_gates(failed_inputs, privacy)
    if action is not None:
        norm = action.overall.normalised_preservation
        gates.append(_gate("normalised action preservation (all clips)", norm.mean if norm else None, audit.gates.min_normalised_preservation, ">=", "run"))
    if reid is not None:
        for result in reid.after:
            advantage = result.top1 - result.chance if result.top1 is not None and result.chance is not None else None
            gates.append(
                _gate(f"re-identification from {result.features} after mitigation: top-1 above chance", advantage, audit.gates.max_reid_advantage, "<=", "run")
            )
    complete = not missing
    passed = complete and privacy.passed and bool(subjects) and all(s.passed for s in subjects) and all(g.passed for g in gates)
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
        passed=passed,
    )
