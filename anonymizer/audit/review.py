"""The full audit of a run: action preservation, re-identification, and the reviewer's report.

``run_audit`` reruns the pipeline over the labelled sources (every finished stage is reused, so
this costs nothing when ``anonymizer run`` already ran), then measures what needs several clips
at once, and writes ``report/audit-full.json`` (valid under ``schemas/audit-report``) and the
self-contained ``report/audit.html``. Both are scanned in memory for every source token and the
secret before they are written.

Labels are the steward's: a CSV file with a header ``source,action,person`` (optionally
``track``) naming each source file (relative to the CSV's folder or absolute), the action it
shows, and who the child is (any code, such as ``P07``: it is the ground truth of the linkage
attack and never reaches an output). Without ``track``, a clip's longest fitted track is used.

The linkage attack runs on the fitted shapes ("before") and on the shapes the release holds
("after"): the run's released-shapes output (:mod:`anonymizer.audit.mitigation`), read back, not
recomputed, so a k-anonymous clustering over every track of the run is measured as released.
"""

from __future__ import annotations

import csv
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from anonymizer.audit.action import ActionClip, measure_action_preservation, sample_frames, sample_indices
from anonymizer.audit.adapters.calls import CallPolicy, ReliableDescriber, ReliableJudge, ResponseCache
from anonymizer.audit.adapters.registry import load_describer, load_judge
from anonymizer.audit.html import render_html
from anonymizer.audit.privacy import scan_bytes, sensitive_tokens
from anonymizer.audit.mitigation import load_released_shapes, released_frames
from anonymizer.audit.records import ReidAudit, ReleasedShape, RunReport
from anonymizer.audit.reid import TrackFeatures, linkage_attack, reidentified, shape_vector, single_body_model
from anonymizer.audit.report import build_full_report
from anonymizer.audit.stage import load_audit, source_frames
from anonymizer.core.errors import ConfigError, PrivacyError

logger = logging.getLogger(__name__)

FULL_REPORT_FILE = "audit-full.json"
HTML_REPORT_FILE = "audit.html"
CACHE_DIR = "audit-cache"


@dataclass(frozen=True)
class Label:
    source: Path
    action: str
    person: str
    track: int | None = None


@dataclass
class AuditOutcome:
    report: RunReport
    json_path: Path
    html_path: Path
    run: object  # pipeline.runner.RunResult


def read_labels(path: Path) -> list[Label]:
    """Labels from a CSV file; every problem is reported with its line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ConfigError(f"cannot read the labels file ({exc.strerror})", path) from exc
    reader = csv.DictReader(text.splitlines())
    required = {"source", "action", "person"}
    if reader.fieldnames is None or not required <= {f.strip() for f in reader.fieldnames}:
        raise ConfigError("the labels file needs a header with source,action,person (and optionally track)", path)
    labels, problems = [], []
    for line, row in enumerate(reader, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
        if not row.get("source") or not row.get("action") or not row.get("person"):
            problems.append(f"line {line}: source, action and person are required")
            continue
        track = None
        if row.get("track"):
            try:
                track = int(row["track"])
            except ValueError:
                problems.append(f"line {line}: track must be a whole number")
                continue
        source = Path(row["source"])
        labels.append(Label(source if source.is_absolute() else path.parent / source, row["action"], row["person"], track))
    if problems:
        raise ConfigError("; ".join(problems), path)
    if not labels:
        raise ConfigError("the labels file lists no clip", path)
    return labels


def _project(joints: np.ndarray, camera) -> np.ndarray:
    """(T, K, 3) camera-frame metres -> (T, K, 2) pixels."""
    z = np.maximum(joints[..., 2], 1e-6)
    return np.stack([camera.fx * joints[..., 0] / z + camera.cx, camera.fy * joints[..., 1] / z + camera.cy], axis=-1)


def kinematic_cost(entries, released: Sequence[ReleasedShape], body, min_confidence: float) -> tuple[float | None, float | None]:
    """(mean joint displacement in mm, change of PCK@0.1) of the released joints against the fitted ones.

    The released joints are posed exactly as the package stage releases them
    (:func:`~anonymizer.audit.mitigation.released_frames`: released shape, feet kept in place);
    the fitted ones are the fit's ``joints3d``. PCK counts the body joints' projections against
    the original detections.

    Args:
        entries: per track (FitTrack, its FitFrame records, {frame: Person2D} of the original, camera).
        released: per track, the shape the release holds.
        body: the run's body model (:func:`~anonymizer.fit.body.build_body` of its fit config).
    """
    from anonymizer.metrics.pose import BODY_JOINTS, pck

    displacement, pck_before, pck_after = [], [], []
    for (_track, frames, originals, camera), shape in zip(entries, released):
        if not frames:
            continue
        fitted = np.array([f.joints3d for f in frames], dtype=np.float64)  # (T, K, 3) metres
        mitigated = np.array([f.joints3d for f in released_frames(body, shape, frames)], dtype=np.float64)
        idx = list(BODY_JOINTS)
        displacement.append(float(np.linalg.norm(fitted[:, idx] - mitigated[:, idx], axis=-1).mean() * 1000))
        seen = [i for i, f in enumerate(frames) if f.frame in originals]
        if not seen:
            continue
        truth = np.array([originals[frames[i].frame].keypoints for i in seen])  # (T, K, 3)
        boxes = np.array([originals[frames[i].frame].box for i in seen])
        valid = np.zeros(truth.shape[:2], dtype=bool)
        valid[:, idx] = truth[:, idx, 2] >= min_confidence
        if not valid.any():
            continue
        pck_before.append(pck(_project(fitted[seen], camera), truth[..., :2], boxes, 0.1, valid))
        pck_after.append(pck(_project(mitigated[seen], camera), truth[..., :2], boxes, 0.1, valid))
    mpjpe = float(np.mean(displacement)) if displacement else None
    delta = float(np.mean(pck_after) - np.mean(pck_before)) if pck_before else None
    return mpjpe, delta


def measure_reidentification(
    features: Sequence[TrackFeatures], entries, released: Sequence[ReleasedShape], mitigation: str, body, min_confidence: float
) -> ReidAudit:
    """Linkage attack on shape, motion and both, on the fitted shapes and on the released ones,
    with the kinematic cost of releasing the latter.

    Args:
        features: per labelled track, what the fit shows of it.
        entries: per track, as :func:`kinematic_cost` takes them.
        released: per track, the shape the release holds (the run's released-shapes output).
        mitigation: the mitigation those shapes underwent.
        body: the body model for the kinematic cost (None: not measured).
    """
    # Shape vectors are in the body model's own parameters; a mix of models would not compare.
    single_body_model([f.body_model for f in features] + [s.body_model for s in released])
    persons = [f.person for f in features]
    clips = [f.clip_id for f in features]
    shape_before = [f.shape_vector() for f in features]
    motion = [f.motion_vector() for f in features]
    shape_after = [shape_vector(s.phenotype, s.height_m, s.body_model) for s in released]

    def attacks(shape_vecs):
        both = [np.concatenate([s, m]) for s, m in zip(shape_vecs, motion)]
        return [
            linkage_attack(shape_vecs, persons, clips, "shape"),
            linkage_attack(motion, persons, clips, "motion"),
            linkage_attack(both, persons, clips, "shape+motion"),
        ]

    linked = [False] * len(features)
    if len(features) >= 2:
        for vecs in (shape_after, motion, [np.concatenate([s, m]) for s, m in zip(shape_after, motion)]):
            linked = [a or b for a, b in zip(linked, reidentified(vecs, persons, clips))]
    mpjpe, pck_delta = kinematic_cost(entries, released, body, min_confidence) if body is not None else (None, None)
    return ReidAudit(
        mitigation=mitigation,
        before=attacks(shape_before),
        after=attacks(shape_after),
        kinematic_cost_mpjpe_mm=mpjpe,
        kinematic_cost_pck_010=pck_delta,
        reidentified_subjects=sorted(f.subject_id for f, hit in zip(features, linked) if hit),
    )


def reliable_adapters(
    config, cache_dir: Path | None, describer=None, judge=None, private_cache_dir: Path | None = None
) -> tuple[ReliableDescriber, ReliableJudge]:
    """The configured (or given) describer and judge behind the response caches, retries and limits.

    ``cache_dir`` keeps what may lie beside the outputs (descriptions of mesh videos);
    ``private_cache_dir`` what was said about the originals (None: no cache for it).
    """
    action = config.audit.action

    def cache(folder: Path | None) -> ResponseCache:
        return ResponseCache(folder, max_entries=action.cache_max_entries, max_bytes=action.cache_max_bytes)

    public, private = cache(cache_dir), cache(private_cache_dir)
    describer = describer if describer is not None else load_describer(action.describer)
    judge = judge if judge is not None else load_judge(action.judge)
    if not isinstance(describer, ReliableDescriber):
        describer = ReliableDescriber(
            describer,
            CallPolicy.from_config(action.describer),
            public,
            settings={"frames": action.frames_per_clip, "max_side": action.frame_max_side_px, "temperature": action.describer.temperature},
            private_cache=private,
        )
    if not isinstance(judge, ReliableJudge):
        judge = ReliableJudge(
            judge, CallPolicy.from_config(action.judge), public, settings={"temperature": action.judge.temperature}, private_cache=private
        )
    return describer, judge


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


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
    from anonymizer.core.artifacts import StageStore, write_json_atomic
    from anonymizer.core.records import Camera, TrackedFrame, read_jsonl
    from anonymizer.fit.stage import CAMERA_FILE, load_fit
    from anonymizer.ingest.stage import load_clip
    from anonymizer.pipeline.runner import REPORT_DIR, WORK_DIR, run_pipeline
    from anonymizer.render.stage import VIDEO_FILE
    from anonymizer.render.video import read_video_frames
    from anonymizer.track.stage import TRACKS_FILE

    out_dir = Path(out_dir)
    sources = list(dict.fromkeys(Path(l.source) for l in labels))
    run = run_pipeline(config, sources, out_dir, private_dir, secret, progress=progress, executor=executor, fit_cues=fit_cues)
    store = StageStore(out_dir / WORK_DIR)
    clip_of = {str(Path(p).resolve()): c for c, p in run.clips.items()}
    failed_sources = {str(Path(f.source).resolve()) for f in run.failures}
    action_config = config.audit.action

    extra_missing: list[str] = []
    audits = {}
    for clip_id, keys in run.keys.items():
        if "audit" in keys and store.load("audit", keys["audit"]) is not None:
            audits[clip_id] = load_audit(store.path("audit", keys["audit"]))
    action_clips: list[ActionClip] = []
    features: list[TrackFeatures] = []
    entries = []
    released: list[ReleasedShape] = []
    release_shapes = load_released_shapes(store.path("shapes", run.shapes_key)) if run.shapes_key else None
    thumbnails: dict[str, list[np.ndarray]] = {}
    labelled: dict[str, tuple[str, str]] = {}
    for n, label in enumerate(labels, start=1):
        resolved = str(Path(label.source).resolve())
        clip_id = clip_of.get(resolved)
        if clip_id is None or resolved in failed_sources or clip_id not in audits:
            extra_missing.append(f"labelled clip {n} did not finish the pipeline")  # the steward's terminal names it
            continue
        keys = run.keys[clip_id]
        _, tracks, frames = load_fit(store.path("fit", keys["fit"]))
        if not tracks:
            extra_missing.append(f"clip {clip_id}: no fitted track")
            continue
        if label.track is not None:
            track = next((t for t in tracks if t.track_id == label.track), None)
            if track is None:
                extra_missing.append(f"clip {clip_id}: labelled track {label.track} was not fitted")
                continue
        else:
            track = max(tracks, key=lambda t: (t.n_frames, -t.track_id))
        records = [r for r in frames if r.track_id == track.track_id]
        camera = Camera.model_validate_json((store.path("fit", keys["fit"]) / CAMERA_FILE).read_text(encoding="utf-8"))
        originals = {
            f.frame: p.person
            for f in read_jsonl(store.path("track", keys["track"]) / TRACKS_FILE, TrackedFrame)
            for p in f.persons
            if p.track_id == track.track_id
        }
        clip = load_clip(store.path("ingest", keys["ingest"]))
        video = store.path("render", keys["render"]) / VIDEO_FILE
        indices = sample_indices(clip.n_frames, action_config.frames_per_clip)
        action_clips.append(
            ActionClip(
                clip_id=clip_id,
                subject_id=track.subject_id,
                action=label.action,
                person=label.person,
                original_frames=sample_frames(source_frames(Path(label.source), config.ingest), indices, action_config.frame_max_side_px),
                mesh_frames=sample_frames(read_video_frames(video), indices, action_config.frame_max_side_px),
            )
        )
        features.append(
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
        entries.append((track, records, originals, camera))
        assert release_shapes is not None  # the clip finished, so the run released its shapes
        released.append(release_shapes.for_clip(clip_id)[track.track_id])
        wanted = set(sample_indices(clip.n_frames, config.audit.thumbnails))
        thumbnails[clip_id] = [f for i, f in enumerate(read_video_frames(video)) if i in wanted]
        labelled[track.subject_id] = (clip_id, label.action)

    describer, judge = reliable_adapters(
        config,
        Path(cache_dir) if cache_dir else out_dir / WORK_DIR / CACHE_DIR,
        describer,
        judge,
        private_cache_dir=Path(private_cache_dir) if private_cache_dir else Path(private_dir) / CACHE_DIR,
    )
    action = measure_action_preservation(action_clips, describer, judge, action_config) if action_clips else None

    reid = None
    if len(features) >= 2:
        if body is None:
            from anonymizer.fit.body import build_body

            body = build_body(config.fit)
        assert release_shapes is not None
        reid = measure_reidentification(
            features, entries, released, release_shapes.mitigation.mitigation.value, body, config.audit.min_keypoint_confidence
        )
        if all(r.probes == 0 for r in reid.before):
            extra_missing.append("re-identification: no child appears in two labelled clips")

    privacy = run.report.privacy
    report = build_full_report(
        config,
        [audits[c] for c in sorted(audits)],
        len(run.failures),
        privacy,
        action,
        reid,
        labelled,
        extra_missing,
    )
    html = render_html(report, thumbnails)
    report_dir = out_dir / REPORT_DIR
    report_dir.mkdir(parents=True, exist_ok=True)
    tokens = [t for s in sources for t in sensitive_tokens(s, config.ingest)]
    findings = scan_bytes(FULL_REPORT_FILE, report.model_dump_json().encode("utf-8"), tokens, secret)
    findings += scan_bytes(HTML_REPORT_FILE, html.encode("utf-8"), tokens, secret)
    if findings:
        raise PrivacyError("the audit report would hold " + ", ".join(sorted({f.what for f in findings})) + "; nothing was written")
    json_path = report_dir / FULL_REPORT_FILE
    html_path = report_dir / HTML_REPORT_FILE
    write_json_atomic(json_path, report)
    _write_text_atomic(html_path, html)
    logger.info("audit report: %s (%s)", html_path, "pass" if report.passed else "incomplete" if not report.complete else "FAIL")
    return AuditOutcome(report=report, json_path=json_path, html_path=html_path, run=run)
