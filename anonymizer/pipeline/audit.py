"""The full audit of a run: action preservation, re-identification, and the reviewer's report.

``run_audit`` reruns the pipeline over the labelled sources (every finished stage is reused, so
this costs nothing when ``anonymizer run`` already ran), then measures what needs several clips
at once (:mod:`anonymizer.audit.review`), and writes ``report/audit-full.json`` (valid under
``schemas/audit-report``) and the self-contained ``report/audit.html``. Both are scanned in
memory for every source token and the secret before they are written. It lives with the
pipeline, not the audit, because it runs the pipeline and rebuilds the release.

The linkage attack runs on the fitted shapes ("before") and on the shapes the release holds
("after"): the run's released-shapes output (:mod:`anonymizer.shapes`), read back, not
recomputed, so a k-anonymous clustering over every track of the run is measured as released.

Past the pipeline's stages, the audit's own steps count on the same progress sink as a stage
does (``progress.start(step, total)``, ``advance``, ``finish``): the labels read (sampled frames
of each labelled original and mesh video), the action-preservation model calls
(:func:`~anonymizer.audit.action.planned_calls`) and the re-identification's tracks (the
kinematic cost poses each one's released frames); :data:`PROGRESS_UNITS` names their units.

The release obeys the full report: after it is built, the release is rebuilt with exactly the
subjects its release section marks released (:func:`anonymizer.audit.report.release_entries`),
and the audit fails if the two ever differ.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from anonymizer.audit.action import ActionClip, measure_action_preservation, planned_calls, sample_frames, sample_indices
from anonymizer.audit.html import render_html, thumbnail_frames
from anonymizer.audit.privacy import SensitiveToken, scan_bytes, scan_outputs, sensitive_tokens
from anonymizer.audit.records import ReleasedShape, RunReport
from anonymizer.audit.reid import TrackFeatures
from anonymizer.audit.report import build_full_report, released_subjects
from anonymizer.audit.review import Label, measure_reidentification, reliable_adapters
from anonymizer.audit.stage import AuditOutput, source_frames
from anonymizer.core.errors import PrivacyError, StageError
from anonymizer.core.sealing import write_text_sealed
from anonymizer.package.assemble import assemble_release
from anonymizer.package.gate import package_decisions, release_disagreement
from anonymizer.package.signing import release_signing_key
from anonymizer.shapes.stage import ShapesOutput

logger = logging.getLogger(__name__)

FULL_REPORT_FILE = "audit-full.json"
HTML_REPORT_FILE = "audit.html"
CACHE_DIR = "audit-cache"
# The audit's own steps on the progress sink, after the pipeline's stages, and what each counts.
LABELS_STEP = "labels"
ACTION_STEP = "action"
REID_STEP = "reid"
PROGRESS_UNITS = {LABELS_STEP: "labelled clips", ACTION_STEP: "model calls", REID_STEP: "tracks"}


@dataclass
class AuditOutcome:
    report: RunReport
    json_path: Path
    html_path: Path
    run: object  # pipeline.runner.RunResult


@dataclass
class _Labelled:
    """What the labelled clips give the run-level measures, one entry per usable label."""

    action_clips: list[ActionClip] = field(default_factory=list)
    features: list[TrackFeatures] = field(default_factory=list)
    entries: list = field(default_factory=list)  # (track, its fit records, its detections by frame, camera)
    released: list[ReleasedShape] = field(default_factory=list)
    thumbnails: dict[str, list[np.ndarray]] = field(default_factory=dict)
    labelled: dict[tuple[str, str], str] = field(default_factory=dict)  # (clip, subject) -> action; a subject may be in several clips
    missing: list[str] = field(default_factory=list)  # why a label could not be measured


def run_audit(
    config,
    labels: Sequence[Label],
    out_dir: Path,
    private_dir: Path,
    secret: bytes,
    *,
    describer=None,
    judge=None,
    body=None,
    progress=None,
    executor=None,
    cache_dir: Path | None = None,
    private_cache_dir: Path | None = None,
    fit_cues=None,
) -> AuditOutcome:
    """Run (or reuse) the pipeline over the labelled sources and write the full audit report.

    Args:
        config: the :class:`~anonymizer.pipeline.config.PipelineConfig`.
        labels: the steward's labels (see the module docstring).
        describer, judge: adapters to use instead of the configured ones; bare adapters are
            put behind the response cache, retries and limits of the config.
        body: the body model for the kinematic cost of mitigation (built from ``config.fit``
            when None, as the render and package stages build theirs: anny or SMPL-A).
        cache_dir: the response cache of the mesh videos' descriptions (default ``<out>/work/audit-cache``).
        private_cache_dir: the response cache of what was said about the originals, text derived
            from source pixels (default ``<private_dir>/audit-cache``, never in the output tree).
    """
    from anonymizer.core.artifacts import StageStore
    from anonymizer.pipeline.runner import WORK_DIR, NullProgress, run_pipeline

    out_dir = Path(out_dir)
    sink = progress if progress is not None else NullProgress()
    sources = list(dict.fromkeys(Path(l.source) for l in labels))
    run = run_pipeline(config, sources, out_dir, private_dir, secret, progress=progress, executor=executor, fit_cues=fit_cues)
    store = StageStore(out_dir / WORK_DIR)
    audits = {
        clip_id: AuditOutput.open(store.path("audit", keys["audit"])).audit()
        for clip_id, keys in run.keys.items()
        if "audit" in keys and store.load("audit", keys["audit"]) is not None
    }
    release_shapes = ShapesOutput.open(store.path("shapes", run.shapes_key)).shapes() if run.shapes_key else None
    with _counted(sink, LABELS_STEP, len(labels)) as count:
        evidence = _labelled_evidence(config, labels, run, store, audits, release_shapes, count)

    action = None
    if evidence.action_clips:
        with _counted(sink, ACTION_STEP, planned_calls(evidence.action_clips, config.audit.action)) as count:
            describer, judge = reliable_adapters(
                config,
                Path(cache_dir) if cache_dir else out_dir / WORK_DIR / CACHE_DIR,
                describer,
                judge,
                private_cache_dir=Path(private_cache_dir) if private_cache_dir else Path(private_dir) / CACHE_DIR,
            )
            action = measure_action_preservation(evidence.action_clips, describer, judge, config.audit.action, progress=count)

    reid = None
    if len(evidence.features) >= 2:
        with _counted(sink, REID_STEP, len(evidence.entries)) as count:
            if body is None:
                from anonymizer.fit.body import build_body

                body = build_body(config.fit)
            assert release_shapes is not None
            reid = measure_reidentification(
                evidence.features, evidence.entries, evidence.released, release_shapes.mitigation.mitigation.value, body,
                config.audit.min_keypoint_confidence, progress=count,
            )  # fmt: skip
        if all(r.probes == 0 for r in reid.before):
            evidence.missing.append("re-identification: no child appears in two labelled clips")

    packaged = {c: k for c, k in run.keys.items() if "package" in k and store.load("package", k["package"]) is not None}
    decisions = package_decisions(store, packaged)
    tokens = [t for s in sources for t in sensitive_tokens(s, config.ingest)]

    def report_with(privacy) -> RunReport:
        return build_full_report(
            config, [audits[c] for c in sorted(audits)], len(run.failures), privacy, action, reid, evidence.labelled, evidence.missing, decisions
        )  # fmt: skip

    def release_of(report: RunReport):
        """The release rebuilt with exactly the subjects ``report`` releases, stating its flags."""
        return assemble_release(
            config, store, packaged, run.release_dir, release_signing_key(secret), released_subjects(report), [t.text for t in tokens], report.flags
        )  # fmt: skip

    report = report_with(run.report.privacy)
    released = release_of(report)
    if released is not None:
        # The release is rebuilt for other subjects than the run's: scanned again, and withdrawn
        # (with the report releasing nobody) where the scan finds anything in it.
        privacy = scan_outputs(run.out_dir, tokens, secret)
        if not privacy.passed:
            report = report_with(privacy)
            released = release_of(report)
    disagreement = release_disagreement(report, released)
    if disagreement:
        raise StageError("package", "release", "the release disagrees with the audit report: " + "; ".join(disagreement))
    json_path, html_path = _write_report(report, render_html(report, evidence.thumbnails), out_dir, tokens, secret)
    logger.info("audit report: %s (%s)", html_path, "pass" if report.passed else "incomplete" if not report.complete else "FAIL")
    return AuditOutcome(report=report, json_path=json_path, html_path=html_path, run=run)


@contextmanager
def _counted(progress, step: str, total: int):
    """One of the audit's steps on the progress sink: started with its total, finished however
    it ends (a failure leaves its count short); yields the counter to advance it by n."""
    progress.start(step, total)
    try:
        yield lambda n: progress.advance(step, n)
    finally:
        progress.finish(step)


def _labelled_evidence(config, labels: Sequence[Label], run, store, audits: dict, release_shapes, count=lambda n: None) -> _Labelled:
    """Each label's track (the labelled one, else the clip's longest) read through the stages'
    outputs: its sampled original and mesh frames, shape and poses, detections, released shape
    and thumbnails; a label whose clip did not finish or has no such track is named in ``missing``.
    ``count(1)`` as each label is settled."""
    from anonymizer.fit.stage import FitOutput
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.render.stage import RenderOutput
    from anonymizer.render.video import read_video_frames
    from anonymizer.track.stage import TrackOutput

    clip_of = {str(Path(p).resolve()): c for c, p in run.clips.items()}
    failed_sources = {str(Path(f.source).resolve()) for f in run.failures}
    action_config = config.audit.action
    out = _Labelled()

    def read(n: int, label: Label) -> None:
        resolved = str(Path(label.source).resolve())
        clip_id = clip_of.get(resolved)
        if clip_id is None or resolved in failed_sources or clip_id not in audits:
            out.missing.append(f"labelled clip {n} did not finish the pipeline")  # the steward's terminal names it
            return
        keys = run.keys[clip_id]
        fit = FitOutput.open(store.path("fit", keys["fit"]))
        tracks = fit.tracks()
        if not tracks:
            out.missing.append(f"clip {clip_id}: no fitted track")
            return
        if label.track is not None:
            track = next((t for t in tracks if t.track_id == label.track), None)
            if track is None:
                out.missing.append(f"clip {clip_id}: labelled track {label.track} was not fitted")
                return
        else:
            track = max(tracks, key=lambda t: (t.n_frames, -t.track_id))
        records = [r for r in fit.frames() if r.track_id == track.track_id]
        camera = fit.camera()
        originals = {
            f.frame: p.person
            for f in TrackOutput.open(store.path("track", keys["track"])).frames()
            for p in f.persons
            if p.track_id == track.track_id
        }
        clip = IngestOutput.open(store.path("ingest", keys["ingest"])).clip()
        video = RenderOutput.open(store.path("render", keys["render"])).video
        indices = sample_indices(clip.n_frames, action_config.frames_per_clip)
        out.action_clips.append(
            ActionClip(
                clip_id=clip_id,
                subject_id=track.subject_id,
                action=label.action,
                person=label.person,
                original_frames=sample_frames(source_frames(Path(label.source), config.ingest), indices, action_config.frame_max_side_px),
                mesh_frames=sample_frames(read_video_frames(video), indices, action_config.frame_max_side_px),
            )
        )
        out.features.append(
            TrackFeatures(
                subject_id=track.subject_id,
                clip_id=clip_id,
                person=label.person,
                phenotype=dict(track.phenotype),
                height_m=track.height_m,
                age_years=track.age_years,
                body_pose=np.array([r.body_pose for r in records]),
                body_model=track.body_model,
            )
        )
        out.entries.append((track, records, originals, camera))
        assert release_shapes is not None  # the clip finished, so the run released its shapes
        out.released.append(release_shapes.for_clip(clip_id)[track.track_id])
        out.thumbnails[clip_id] = thumbnail_frames(video, clip.n_frames, config.audit.thumbnails)
        out.labelled[(clip_id, track.subject_id)] = label.action

    for n, label in enumerate(labels, start=1):
        read(n, label)
        count(1)
    return out


def _write_report(report: RunReport, html: str, out_dir: Path, tokens: list[SensitiveToken], secret: bytes) -> tuple[Path, Path]:
    """Write ``report/audit-full.json`` and ``report/audit.html``, after scanning both in memory
    for every source token (``tokens``) and the secret: a finding writes neither (:class:`PrivacyError`).

    The run's ``report/audit.json`` is replaced by the same report: the release now obeys this
    one, and the run's pipeline-scope report (which releases nobody while action preservation and
    re-identification are on) would say otherwise about who is released."""
    from anonymizer.core.artifacts import write_json_atomic
    from anonymizer.pipeline.runner import REPORT_DIR, REPORT_FILE

    findings = scan_bytes(FULL_REPORT_FILE, report.model_dump_json().encode("utf-8"), tokens, secret)
    findings += scan_bytes(HTML_REPORT_FILE, html.encode("utf-8"), tokens, secret)
    if findings:
        raise PrivacyError("the audit report would hold " + ", ".join(sorted({f.what for f in findings})) + "; nothing was written")
    report_dir = out_dir / REPORT_DIR
    report_dir.mkdir(parents=True, exist_ok=True)
    json_path = report_dir / FULL_REPORT_FILE
    html_path = report_dir / HTML_REPORT_FILE
    write_json_atomic(json_path, report)
    write_json_atomic(report_dir / REPORT_FILE, report)
    write_text_sealed(html_path, html)
    return json_path, html_path
