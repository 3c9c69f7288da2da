"""Command line: ``anonymizer run | demo | verify | schemas``.

This is the edge of the library: logging, progress bars and exit codes live here, never in the
stages. Every :class:`AnonymizerError` becomes one clear line and a non-zero exit; Ctrl-C says
what was kept and exits 130.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from anonymizer.core.errors import AnonymizerError, InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Anonymize videos of people into a 3D body-mesh dataset.")
console = Console(stderr=True)
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PIPELINE = REPO_ROOT / "pipelines" / "default.toml"


class RichProgress:
    """Progress bars, one per stage."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._bars = Progress(
            TextColumn("[bold]{task.description:<10}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            disable=not enabled,
        )
        self._tasks: dict[str, int] = {}

    def __enter__(self):
        self._bars.__enter__()
        return self

    def __exit__(self, *exc):
        self._bars.__exit__(*exc)

    def start(self, stage: str, total: int) -> None:
        self._tasks[stage] = self._bars.add_task(stage, total=max(total, 1), completed=0 if total else 1)

    def advance(self, stage: str, n: int) -> None:
        self._bars.advance(self._tasks[stage], n)

    def finish(self, stage: str) -> None:
        task = self._tasks[stage]
        self._bars.update(task, completed=self._bars.tasks[task].total)


def _setup_logging(quiet: bool) -> None:
    from rich.logging import RichHandler

    logging.basicConfig(
        level=logging.WARNING if quiet else logging.INFO,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False, show_time=False)],
    )
    for noisy in ("anny", "matplotlib", "PIL", "absl", "OpenGL", "trimesh"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")


def _fail(exc: AnonymizerError) -> None:
    console.print(f"[bold red]error:[/] {exc}", soft_wrap=True)
    raise typer.Exit(2)


def _interrupted(out: Path) -> None:
    """Ctrl-C during a run: what is kept and how to go on, then the shell's exit status for SIGINT."""
    from anonymizer.pipeline.config import STAGE_ORDER
    from anonymizer.pipeline.runner import WORK_DIR

    work = out / WORK_DIR
    # A sealed output has its manifest; an interrupted unit left only a .incomplete folder.
    kept: dict[str, int] = {}
    for manifest in sorted(work.glob("*/*/manifest.json")) if work.is_dir() else []:
        stage = manifest.parent.parent.name
        kept[stage] = kept.get(stage, 0) + 1
    order = [s.value for s in STAGE_ORDER]
    stages = sorted(kept, key=lambda stage: (order.index(stage) if stage in order else len(order), stage))
    per_stage = f" ({', '.join(f'{stage} {kept[stage]}' for stage in stages)})" if kept else ""
    console.print(
        f"[bold red]interrupted:[/] {sum(kept.values())} finished stage output(s){per_stage} kept under {work}. "
        "Run the same command again to resume: finished outputs are reused, the rest is redone.",
        soft_wrap=True,
    )
    raise typer.Exit(130)


def _print_run(result) -> None:
    for stage, stats in result.stages.items():
        console.print(f"  {stage:<10} ran {stats.ran}, cached {stats.cached}, failed {stats.failed}")
    if result.report is not None:
        report = result.report
        for clip in report.clips:
            for track in clip.tracks:
                console.print(
                    f"  audit {clip.clip_id}/{track.subject_id}: PCK@0.05 {track.pck_005:.2f}, PCK@0.1 {track.pck_010:.2f}, "
                    f"re-detected {track.redetected_fraction:.0%} -> {'pass' if track.passed else 'FAIL'}"
                )
        privacy = report.privacy
        console.print(
            f"  privacy: {privacy.scanned_files} files scanned, {len(privacy.findings)} finding(s), "
            f"{privacy.audio_streams_in_outputs} audio stream(s) -> {'pass' if privacy.passed else 'FAIL'}"
        )
    for notice in result.notices:
        console.print(f"  {notice.text}", soft_wrap=True)
    if result.failures:
        console.print(f"[bold red]{len(result.failures)} input(s) failed:[/]")
        for failure in result.failures:
            # One line per input, never wrapped: a steward greps and copies these.
            console.print(f"  [red]{failure.source}[/] ({failure.stage}): {failure.problem}", soft_wrap=True)


def _with_model_files(config, model_path: Path | None, kid_template: Path | None, vposer: Path | None):
    """The pipeline config with the user's model files from the command line: paths are
    machine-specific, so a shared TOML need not name them. Giving SMPL files selects SMPL-A,
    giving VPoser selects it as the pose prior; the fit config is validated again."""
    if model_path is None and kid_template is None and vposer is None:
        return config
    from anonymizer.fit.config import FitConfig

    fields = dict(config.fit)  # every field, the paths included (a dump leaves them out)
    if model_path is not None or kid_template is not None:
        fields.update(body_model="smpl-a", model_path=model_path or fields["model_path"], kid_template_path=kid_template or fields["kid_template_path"])
    if vposer is not None:
        fields.update(pose_prior="vposer", vposer_path=vposer)
    return config.model_copy(update={"fit": FitConfig(**fields)})


@app.command()
def run(
    pipeline: Path = typer.Argument(..., help="pipeline TOML file"),
    input: List[Path] = typer.Option(..., "--input", "-i", help="video, image or image folder (repeat)"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder"),
    private_dir: Path = typer.Option(..., "--private-dir", help="steward-only folder for the pseudonym map, outside --out"),
    key_file: Optional[Path] = typer.Option(None, "--key-file", help="steward secret (else $ANONYMIZER_SECRET)"),
    camera: Optional[Path] = typer.Option(None, "--camera", help="calibrated camera with floor plane (TOML/JSON): a scale cue"),
    roster: Optional[Path] = typer.Option(None, "--roster", help="steward's roster (CSV/TOML): roles, consent, age, sex, height"),
    overrides_dir: Optional[Path] = typer.Option(None, "--overrides-dir", help="steward's <clip_id>.toml files naming each track"),
    body_model_path: Optional[Path] = typer.Option(None, "--body-model-path", help="SMPL-format .pkl/.npz: fit SMPL-A (fit.model_path in the TOML)"),
    kid_template: Optional[Path] = typer.Option(None, "--kid-template", help="AGORA kid template .npy for SMPL-A (fit.kid_template_path)"),
    vposer: Optional[Path] = typer.Option(None, "--vposer", help="VPoser v2 checkpoint: use it as the pose prior (fit.vposer_path)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bars"),
) -> None:
    """Run a pipeline over the inputs."""
    _setup_logging(quiet)
    from anonymizer.core.pseudonym import load_secret
    from anonymizer.pipeline.config import load_pipeline
    from anonymizer.pipeline.runner import run_pipeline

    try:
        config = _with_model_files(load_pipeline(pipeline), body_model_path, kid_template, vposer)
        secret = load_secret(key_file)
        from anonymizer.fit.stage import make_fit_cues

        cues = make_fit_cues(camera, roster, overrides_dir)
        with RichProgress(not quiet) as progress:
            result = run_pipeline(config, input, out, private_dir, secret, progress=progress, fit_cues=cues)
    except AnonymizerError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        _interrupted(out)
    _print_run(result)
    console.print(f"release: {result.release_dir}\nreport:  {result.report_path}")
    if result.failures:
        raise typer.Exit(1)


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-out"), "--out", "-o", help="output folder"),
    private_dir: Optional[Path] = typer.Option(None, "--private-dir", help="steward folder (default: <out>-private)"),
    action: str = typer.Option("wave", help="wave or walk"),
    seconds: float = typer.Option(4.0, help="clip length"),
    width: int = typer.Option(1280),
    height: int = typer.Option(720),
    pipeline: Path = typer.Option(DEFAULT_PIPELINE, help="pipeline TOML file"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Synthesise a clip of an anny child, run the whole pipeline on it, compare with ground truth."""
    _setup_logging(quiet)
    from anonymizer.demo.job import run_demo

    try:
        with RichProgress(not quiet) as progress:
            outcome = run_demo(out, private_dir, action=action, seconds=seconds, width=width, height=height, pipeline_path=pipeline, progress=progress)
    except AnonymizerError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        _interrupted(out)
    _print_run(outcome.result)
    acc = outcome.accuracy
    if not acc:
        console.print("[red]no fit to score against the ground truth[/]")
        raise typer.Exit(1)
    console.print(f"release: {outcome.result.release_dir}\nreport:  {outcome.result.report_path}")
    console.print(
        f"accuracy vs ground truth: PA-MPJPE {acc['pa_mpjpe_mm']:.1f} mm, MPJPE {acc['mpjpe_mm']:.1f} mm, "
        f"height error {acc['height_error_cm']:+.1f} cm (true {acc['true_height_m']:.3f} m, fitted {acc['fitted_height_m']:.3f} m)"
    )
    if "keypoints_only_height_m" in acc:
        console.print(
            f"height from keypoints alone (no roster, no camera): {acc['keypoints_only_height_m']:.3f} "
            f"+- {acc['keypoints_only_height_sd_m']:.3f} m, error {acc['keypoints_only_height_error_cm']:+.1f} cm"
        )
    if not outcome.result.ok:
        raise typer.Exit(1)


@app.command("eval")
def evaluate(
    out: Path = typer.Argument(..., help="a run's output folder"),
    source: Path = typer.Option(..., "--source", help="the source the truth belongs to"),
    truth: Path = typer.Option(..., "--truth", help="synthetic ground-truth JSON or COCO keypoint JSON"),
    key_file: Optional[Path] = typer.Option(None, "--key-file", help="steward secret (else $ANONYMIZER_SECRET)"),
) -> None:
    """Compare a run's fits of one source with ground truth and print the metrics."""
    from rich.table import Table

    from anonymizer.core.pseudonym import clip_pseudonym, load_secret
    from anonymizer.metrics.evaluate import evaluate_coco, evaluate_synthetic, find_fit_dirs
    from anonymizer.pipeline.runner import WORK_DIR, source_digest

    try:
        secret = load_secret(key_file)
        clip_id = clip_pseudonym(secret, source_digest(source))
        fit_dirs = find_fit_dirs(out / WORK_DIR, clip_id)
        if not fit_dirs:
            raise InputError(source, f"no complete fit of this source under {out}")
        raw = json.loads(truth.read_text(encoding="utf-8"))
        if "annotations" in raw:
            metrics = evaluate_coco(fit_dirs[0], truth)
        else:
            from anonymizer.demo.synth import GroundTruth

            metrics = evaluate_synthetic(fit_dirs[0], GroundTruth.model_validate(raw))
    except AnonymizerError as exc:
        _fail(exc)
    except (OSError, ValueError) as exc:
        _fail(InputError(truth, f"cannot read the ground truth ({exc})"))
    table = Table(title=f"fit of clip {clip_id} against {truth.name}")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for name, value in metrics.items():
        table.add_row(name, f"{value:.3f}" if isinstance(value, float) else str(value))
    Console().print(table)
    print(json.dumps(metrics))


_PUBLIC_KEY_HELP = "pin the steward's key: its raw Ed25519 key (hex) or SHA256: fingerprint, published apart from the release"


def _verify(release: Path, public_key: Optional[str] = None) -> None:
    from anonymizer.release import verify as verify_release

    try:
        problems = verify_release(release, public_key=public_key)
    except AnonymizerError as exc:
        _fail(exc)
    if problems:
        for problem in problems:
            console.print(f"[red]{problem}[/]")
        console.print(f"[bold red]{len(problems)} problem(s) in {release}[/]")
        raise typer.Exit(1)
    console.print(f"{release}: every file, checksum, schema and CRC verified")


@app.command()
def verify(
    release: Path = typer.Argument(..., help="release folder (OUT/release or one <name>/<version>/)"),
    public_key: Optional[str] = typer.Option(None, "--public-key", help=_PUBLIC_KEY_HELP),
) -> None:
    """Recheck the steward's signature and every checksum, schema and CRC of a release; non-zero exit on any problem."""
    _verify(release, public_key)


release_app = typer.Typer(help="Work with a released dataset.", no_args_is_help=True)
app.add_typer(release_app, name="release")


release_app.command("verify")(verify)  # `anonymizer release verify` is `anonymizer verify`


estimator_app = typer.Typer(help="The keypoint estimator of size and age (AionHMR-b-kp).", no_args_is_help=True)
app.add_typer(estimator_app, name="estimator")


@estimator_app.command("train")
def estimator_train(
    out: Path = typer.Option(..., "--out", help="folder for aionhmr-b-kp.safetensors and its .json (the package's: anonymizer/estimate/data)"),
    subjects: Optional[int] = typer.Option(None, help="synthetic training subjects (default: the shipped weights' number)"),
    epochs: Optional[int] = typer.Option(None, help="training passes (default: the shipped weights' number)"),
    seed: int = typer.Option(0),
    cache: Optional[Path] = typer.Option(None, help="keep the generated synthetic data here and reuse it"),
) -> None:
    """Regenerate the synthetic training data and retrain the estimator (seeded, CPU)."""
    from anonymizer.estimate.train import main as train_main

    argv = ["--out", str(out), "--seed", str(seed)] + (["--subjects", str(subjects)] if subjects else []) + (["--epochs", str(epochs)] if epochs else [])
    raise typer.Exit(train_main(argv + (["--cache", str(cache)] if cache else [])))


@estimator_app.command("finetune")
def estimator_finetune(
    run_out: Path = typer.Argument(..., help="a run's output folder (its work/ holds the fits)"),
    out: Path = typer.Option(..., "--out", help="folder for the fine-tuned weights and finetune-report.json; keep it private"),
    base: Optional[Path] = typer.Option(None, "--base", help="weights to start from (default: the shipped ones)"),
    holdout: float = typer.Option(0.25, help="share of clips held back and scored before and after"),
    epochs: int = typer.Option(20),
    include_keypoints_only: bool = typer.Option(False, "--include-keypoints-only", help="also learn from fits whose size came from keypoints alone"),
    quiet: bool = typer.Option(False, "--quiet", "-q"),
) -> None:
    """Fine-tune the estimator on a run's own fits (AionHMR-a fits as pseudo ground truth), then
    use it with [fit] estimator_path. The weights are learnt from children's keypoints: keep them
    with the private material."""
    _setup_logging(quiet)
    from anonymizer.fit.finetune import finetune

    try:
        report = finetune(run_out / "work", out, base=base, holdout=holdout, epochs=epochs, include_keypoints_only=include_keypoints_only)
    except AnonymizerError as exc:
        _fail(exc)
    before, after = report["held_back_before"], report["held_back_after"]
    console.print(
        f"fine-tuned on {report['windows_trained']} windows of {report['clips_trained']} clip(s); "
        f"held back {report['clips_held_back']} clip(s) ({after['windows']} windows):\n"
        f"  |height error|  {before['height_abs_err_pct']:.2f} % -> {after['height_abs_err_pct']:.2f} %\n"
        f"  age-parameter MAE  {before['age_param_mae']:.4f} -> {after['age_param_mae']:.4f}\n"
        f"weights: {report['weights']} (use as [fit] estimator_path)",
        soft_wrap=True,
    )
    print(json.dumps(report))


@app.command()
def schemas(check: bool = typer.Option(False, help="fail when schemas/ differs from the code")) -> None:
    """Write (or check) the JSON Schemas of every record, manifest and report into schemas/."""
    from anonymizer.pipeline.schemas import write_schemas

    changed = write_schemas(REPO_ROOT / "schemas", check=check)
    if check and changed:
        console.print("[red]schemas out of date:[/] " + ", ".join(changed))
        raise typer.Exit(1)
    console.print(json.dumps({"changed": changed}))


from anonymizer.audit.command import audit_command  # noqa: E402 - registered after the helpers it uses

app.command("audit")(audit_command)


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
