"""The main job: synthesise a child's clip, run the whole pipeline on it, score it.

The synthetic source video and its ground truth are the steward's material, so they live in the
private folder, never in the output tree; the privacy scan then proves their names do not leak.
"""

from __future__ import annotations

import logging
import secrets
from dataclasses import dataclass
from pathlib import Path

from anonymizer.core.pseudonym import load_secret

logger = logging.getLogger(__name__)


@dataclass
class DemoOutcome:
    result: object  # pipeline.runner.RunResult
    accuracy: dict[str, float]
    truth_path: Path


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
    secret = _demo_secret(private_dir)
    from anonymizer.body.anny_model import AnnyBody
    from anonymizer.demo.synth import who_height_param

    # A child as tall as the WHO median for its age, like the roster's height prior expects.
    spec = SynthSpec(action=action, seconds=seconds, width=width, height=height, height_param=round(who_height_param(AnnyBody(), 6.0), 4))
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
    cues = write_demo_roster(private_dir, video, secret, spec)
    result = run_pipeline(config, [video], out_dir, private_dir, secret, progress=progress, fit_cues=cues)
    accuracy = {}
    clip_ids = [c for c in result.keys if "fit" in result.keys[c]]
    if clip_ids and not result.failures:
        from anonymizer.core.artifacts import StageStore
        from anonymizer.pipeline.runner import WORK_DIR

        fit_dir = StageStore(out_dir / WORK_DIR).path("fit", result.keys[clip_ids[0]]["fit"])
        accuracy = evaluate_synthetic(fit_dir, truth)
    return DemoOutcome(result=result, accuracy=accuracy, truth_path=truth_path)
