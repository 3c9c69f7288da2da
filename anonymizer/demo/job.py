"""The main job: synthesise a child's clip, run the whole pipeline on it, score it.

The synthetic source video and its ground truth are the steward's material, so they live in the
private folder, never in the output tree; the privacy scan then proves their names do not leak.

The demo releases its consented child. It runs no vision-language model and has one clip, so the
action-preservation and re-identification gates cannot be measured; rather than let a fake
describer score the child (a stand-in can never make a decision pass), the demo switches both
gates off with the reasons in :data:`DEMO_SWITCHED_OFF`, which the report (``report/audit.json``
and ``report/audit.html``) and the release's dataset card state.
"""

from __future__ import annotations

import logging
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from anonymizer.audit.config import SwitchableGate
from anonymizer.core.pseudonym import load_secret

logger = logging.getLogger(__name__)

DEMO_HEIGHT_Z = 1.2  # the demo child's height, in SD of the WHO reference above its age's median
KEYPOINTS_ONLY_FRAMES = 24
DEMO_RECORDED = 1714557600  # 2024-05-01 10:00 UTC: the file date of the demo's clip, as an archive recording's
HTML_REPORT_FILE = "audit.html"
DEMO_SWITCHED_OFF = {
    SwitchableGate.ACTION_PRESERVATION: (
        "the demo runs no vision-language model, so action preservation is not measured "
        "(the shipped fake describer would only pretend); this demo release is not checked for it"
    ),
    SwitchableGate.REIDENTIFICATION: (
        "the demo has one clip of one synthetic child, so there is no other clip to link it to "
        "and re-identification cannot be measured"
    ),
}


@dataclass
class DemoOutcome:
    result: object  # pipeline.runner.RunResult
    accuracy: dict[str, float]
    truth_path: Path
    html_path: Path | None = None  # report/audit.html, None when the run wrote no report


def demo_config(config):
    """``config`` with the action-preservation and re-identification gates switched off for the
    demo (:data:`DEMO_SWITCHED_OFF`); reasons the config already gives are kept."""
    gates = config.audit.gates
    switched_off = {**DEMO_SWITCHED_OFF, **gates.switched_off}
    audit = config.audit.model_copy(update={"gates": gates.model_copy(update={"switched_off": switched_off})})
    return config.model_copy(update={"audit": type(config.audit).model_validate(audit.model_dump())})


def _demo_secret(private_dir: Path) -> bytes:
    key_file = private_dir / "steward.key"
    if not key_file.is_file():
        private_dir.mkdir(parents=True, exist_ok=True)
        key_file.write_text(secrets.token_hex(32) + "\n", encoding="utf-8")
        key_file.chmod(0o600)
    return load_secret(key_file)


def write_demo_roster(private_dir: Path, video: Path, secret: bytes, spec):
    """The steward's files a real study keeps, written for the synthetic child: a roster with
    consent and the child's age, and an override naming track 0 of the clip as that child (so
    the release gate has a confirmed, consented child to release)."""
    from anonymizer.core.pseudonym import clip_pseudonym
    from anonymizer.fit.stage import make_fit_cues
    from anonymizer.pipeline.runner import source_digest

    roster = private_dir / "roster.csv"
    roster.write_text(
        f"label,role,age_months,sex,height_cm,consent\nDEMO-CHILD,child,{round(spec.age_years * 12)},,,yes\n", encoding="utf-8"
    )
    overrides = private_dir / "overrides"
    overrides.mkdir(exist_ok=True)
    clip_id = clip_pseudonym(secret, source_digest(video))
    (overrides / f"{clip_id}.toml").write_text(f'clip = "{clip_id}"\n[[track]]\nid = 0\nsubject = "DEMO-CHILD"\n', encoding="utf-8")
    return make_fit_cues(None, roster, overrides)


def run_demo(
    out_dir: Path,
    private_dir: Path | None = None,
    *,
    action: str = "wave",
    seconds: float = 4.0,
    width: int = 1280,
    height: int = 720,
    pipeline_path: Path | None = None,
    progress=None,
    config=None,
) -> DemoOutcome:
    from anonymizer.metrics.evaluate import evaluate_synthetic
    from anonymizer.demo.synth import GroundTruth, SynthSpec, synthesize_clip
    from anonymizer.pipeline.config import PipelineConfig, load_pipeline
    from anonymizer.pipeline.runner import run_pipeline

    out_dir = Path(out_dir)
    private_dir = Path(private_dir) if private_dir is not None else out_dir.with_name(out_dir.name + "-private")
    if config is None:
        config = load_pipeline(pipeline_path) if pipeline_path is not None and Path(pipeline_path).is_file() else PipelineConfig()
    config = demo_config(config)
    secret = _demo_secret(private_dir)
    from anonymizer.body.registry import load_body_model
    from anonymizer.demo.synth import who_height_param

    # A child off the WHO median for its age (+1.2 SD): the roster's height prior expects the
    # median, so the cued fit has to find the difference and cannot flatter itself.
    spec = SynthSpec(
        action=action, seconds=seconds, width=width, height=height, height_param=round(who_height_param(load_body_model("anny"), 6.0, DEMO_HEIGHT_Z), 4)
    )
    source_dir = private_dir / "sources"
    source_dir.mkdir(parents=True, exist_ok=True)
    stem = f"demo-child-{action}-{width}x{height}-{seconds:g}s"
    video = source_dir / f"{stem}.mp4"
    truth_path = source_dir / f"{stem}.truth.json"
    truth = None
    if video.is_file() and truth_path.is_file():
        try:
            truth = GroundTruth.model_validate_json(truth_path.read_text(encoding="utf-8"))
        except ValueError:
            truth = None
        if truth is not None and truth.spec != spec:
            truth = None  # made by another version of the demo: make it again
    if truth is None:
        logger.info("synthesising the demo clip: an anny child (%.0f y) doing '%s', %g s at %dx%d", spec.age_years, action, seconds, width, height)
        truth = synthesize_clip(spec, video, truth_path)
        # The clip stands for an archive recording: dated as one made before the demo runs, so
        # the release may state the day it is built (it never states a source's date).
        os.utime(video, (DEMO_RECORDED, DEMO_RECORDED))
    cues = write_demo_roster(private_dir, video, secret, spec)
    result = run_pipeline(config, [video], out_dir, private_dir, secret, progress=progress, fit_cues=cues)
    accuracy = {}
    clip_ids = [c for c in result.keys if "fit" in result.keys[c]]
    if clip_ids and not result.failures:
        from anonymizer.core.artifacts import StageStore
        from anonymizer.pipeline.runner import WORK_DIR

        store = StageStore(out_dir / WORK_DIR)
        fit_dir = store.path("fit", result.keys[clip_ids[0]]["fit"])
        accuracy = evaluate_synthetic(fit_dir, truth)
        accuracy.update(keypoints_only_height(store.path("track", result.keys[clip_ids[0]]["track"]), store.path("ingest", result.keys[clip_ids[0]]["ingest"]), truth, config.fit))
    html_path = write_demo_html(config, result, video, secret) if result.report is not None else None
    return DemoOutcome(result=result, accuracy=accuracy, truth_path=truth_path, html_path=html_path)


def write_demo_html(config, result, video: Path, secret: bytes) -> Path:
    """``report/audit.html`` of the demo run: its report, with thumbnails of the mesh video only."""
    from anonymizer.audit.html import thumbnail_frames, write_html_report
    from anonymizer.audit.privacy import sensitive_tokens
    from anonymizer.core.artifacts import StageStore
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.pipeline.runner import REPORT_DIR, WORK_DIR
    from anonymizer.render.stage import RenderOutput

    store = StageStore(result.out_dir / WORK_DIR)
    thumbnails = {}
    for clip_id, keys in result.keys.items():
        if "render" not in keys or store.load("render", keys["render"]) is None:
            continue
        clip = IngestOutput.open(store.path("ingest", keys["ingest"])).clip()
        video = RenderOutput.open(store.path("render", keys["render"])).video
        thumbnails[clip_id] = thumbnail_frames(video, clip.n_frames, config.audit.thumbnails)
    path = result.out_dir / REPORT_DIR / HTML_REPORT_FILE
    write_html_report(result.report, thumbnails, path, sensitive_tokens(video, config.ingest), secret)
    return path


def keypoints_only_height(track_dir: Path, ingest_dir: Path, truth, fit_config) -> dict[str, float]:
    """The height the fit finds for track 0 of the demo clip with no roster and no camera (what a
    steward's first run gets), on frames spread over the clip: beside the cued fit's error."""
    import numpy as np

    from anonymizer.fit.aionhmr import default_camera, fit_sequence
    from anonymizer.fit.body import build_body
    from anonymizer.fit.stage import load_estimator
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.track.stage import TrackOutput

    observed = [np.asarray(p.person.keypoints) for f in TrackOutput.open(track_dir).frames() for p in f.persons if p.track_id == 0]
    if not observed:
        return {}
    pick = np.unique(np.linspace(0, len(observed) - 1, min(KEYPOINTS_ONLY_FRAMES, len(observed))).round().astype(int))
    keypoints = np.stack([observed[i] for i in pick])
    clip = IngestOutput.open(ingest_dir).clip()
    estimator = load_estimator(fit_config)
    estimate = estimator.estimate(keypoints) if estimator is not None else None
    body = build_body(fit_config)
    fit = next(iter(fit_sequence(body, default_camera(clip.width, clip.height, fit_config), keypoints, fit_config, estimate=estimate)))
    return {
        "keypoints_only_height_m": fit.height_m,
        "keypoints_only_height_sd_m": fit.height_sd_m,
        "keypoints_only_height_error_cm": (fit.height_m - truth.height_m) * 100,
    }
