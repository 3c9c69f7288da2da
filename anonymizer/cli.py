"""Command line: ``anonymizer run | review | audit | demo | verify | schemas``.

This is the edge of the library: logging, progress bars and exit codes live here, never in the
stages. Every :class:`AnonymizerError` becomes one clear line and a non-zero exit; Ctrl-C says
what was kept and exits 130.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from anonymizer.core.errors import AnonymizerError, InputError
from anonymizer.terminal import console, escape, format_seconds, make_progress, native_stderr_to, setup_logging
from anonymizer.package.resources import resource_dir

# rich_markup_mode=None: help texts name TOML tables such as [audit.action.describer], which
# Rich markup would swallow.
app = typer.Typer(add_completion=False, no_args_is_help=True, rich_markup_mode=None, help="Anonymize videos of people into a 3D body-mesh dataset.")
# The checkout's folders, or the copies an installed wheel carries (anonymizer.package.resources).
DEFAULT_PIPELINE = resource_dir("pipelines") / "default.toml"


def _setup_logging(quiet: bool) -> None:
    setup_logging(quiet)


def _version(value: bool) -> None:
    if value:
        from anonymizer import __version__

        print(f"anonymizer {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="print the version and exit"),
) -> None:
    """Anonymize videos of people into a 3D body-mesh dataset."""


def _fail(exc: AnonymizerError) -> None:
    console.print(f"[bold red]error:[/] {escape(str(exc))}", soft_wrap=True)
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
        f"[bold red]interrupted:[/] {sum(kept.values())} finished stage output(s){per_stage} kept under {escape(str(work))}. "
        "Run the same command again to resume: finished outputs are reused, the rest is redone.",
        soft_wrap=True,
    )
    raise typer.Exit(130)


def _print_run(result, preview_stats=None) -> None:
    """The stages' counts and real wall times (then the previews', when written), the clip
    audits, the privacy scan, the notices and the failures."""
    from anonymizer.terminal import stage_units

    for stage, stats in result.stages.items():
        # The stage's real wall time, measured by the runner around its units (not a bar's clock).
        timing = f" in {format_seconds(stats.seconds)} ({stats.frames} {stage_units(stage)})" if stats.ran else ""
        console.print(f"  {stage:<10} ran {stats.ran}, cached {stats.cached}, failed {stats.failed}{timing}", markup=False)
    if preview_stats is not None:
        timing = f" in {format_seconds(preview_stats.seconds)} ({preview_stats.frames} frames)" if preview_stats.ran else ""
        console.print(f"  {PREVIEW_STEP:<10} wrote {preview_stats.ran}, reused {preview_stats.cached}{timing}", markup=False)
    if result.report is not None:
        report = result.report
        for clip in report.clips:
            for track in clip.tracks:
                console.print(
                    f"  audit {clip.clip_id}/{track.subject_id}: mesh-video agreement with the fit (not accuracy) "
                    f"PCK@0.05 {track.pck_005:.2f}, PCK@0.1 {track.pck_010:.2f}, re-detected {track.redetected_fraction:.0%} "
                    f"-> {'pass' if track.passed else 'FAIL'}"
                )
        privacy = report.privacy
        console.print(
            f"  privacy: {privacy.scanned_files} files scanned, {len(privacy.findings)} finding(s), "
            f"{privacy.audio_streams_in_outputs} audio stream(s) -> {'pass' if privacy.passed else 'FAIL'}"
        )
    for notice in result.notices:
        console.print(f"  {notice.text}", soft_wrap=True, markup=False)
    if result.failures:
        console.print(f"[bold red]{len(result.failures)} input(s) failed:[/]")
        for failure in result.failures:
            # One line per input, never wrapped: a steward greps and copies these.
            console.print(f"  [red]{escape(failure.source)}[/] ({failure.stage}): {escape(failure.problem)}", soft_wrap=True)


def _print_outcomes(result, previews: dict[str, Path], overrides_dir: Path | None, places=None) -> None:
    """One line per input (people found, fitted, left out and why, released, or the stage it
    failed at), then the release folder, or what a steward does next when nobody was released.
    The next steps follow the reasons that kept each subject out (a review, ``anonymizer audit``
    or a gate switched off, the report, a failure to fix), per input and, when nobody was
    released, for the run; their commands name the run's folders (``places``, a RunPlaces)."""
    from anonymizer.pipeline.outcome import FAILURE_STEP, RunPlaces, input_outcomes, review_step

    places = places or RunPlaces()
    outcomes = input_outcomes(result)
    for outcome in outcomes:
        console.print(f"  {outcome.line()}", markup=False, highlight=False)
        for step in outcome.next_steps(places=places):
            console.print(f"    next: {step}", markup=False, highlight=False)
    for clip_id, folder in previews.items():
        console.print(f"  preview of {result.clips[clip_id]}: {folder}", markup=False, highlight=False)
    if result.released is not None and Path(result.released).is_dir():
        console.print(f"release: {result.released}", markup=False, highlight=False)
    else:
        failures = bool(getattr(result, "failures", None))
        fitted = sum(o.fitted for o in outcomes)
        gated = sum(o.fitted for o in outcomes if o.packaged)
        tracked = sum(o.tracked for o in outcomes)
        if not fitted and failures:
            why, step = "no track was fitted", FAILURE_STEP
        elif not fitted and tracked:
            why = "no track was fitted"
            step = "see in the lines above why each input's tracks were left out (too short, too few visible keypoints, or dropped in a review)"
        elif not fitted:
            why, step = "no person was found in any input", "check the inputs show people"
        elif not gated:
            why = "no clip with a fitted track reached the package stage: see the failures above"
            # No gate said why: the failures block the release, and the previews may still show unnamed tracks.
            step = FAILURE_STEP + "; " + review_step("<input>", places)
        else:
            why = f"none of the {gated} fitted track(s) that reached the release gate passed it"
            steps = list(dict.fromkeys(s for o in outcomes for s in o.next_steps(source="<input>", places=places)))
            step = "; ".join(steps) or "nothing to fix if that is right: every refused track is one the steward confirmed as an adult or other"
        console.print(f"release: nobody released ({why}); no release folder was written. Next: {step}.", markup=False, highlight=False)
    console.print(f"report:  {result.report_path}", markup=False, highlight=False)


def _with_model_files(config, model_path: Path | None, kid_template: Path | None, vposer: Path | None):
    """The pipeline config with the user's model files from the command line: paths are
    machine-specific, so a shared TOML need not name them. Giving SMPL files selects SMPL-A,
    giving VPoser selects it as the pose prior; the fit config is validated again."""
    if model_path is None and kid_template is None and vposer is None:
        return config
    from anonymizer.fit.config import FitConfig

    # The fields as given, the paths included (a dump leaves them out): a default that follows
    # another field (weight_pose the pose prior) follows it again.
    fields = {name: getattr(config.fit, name) for name in config.fit.model_fields_set}
    if model_path is not None or kid_template is not None:
        fields.update(body_model="smpl-a", model_path=model_path or fields.get("model_path"), kid_template_path=kid_template or fields.get("kid_template_path"))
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
    device: Optional[str] = typer.Option(None, "--device", help="torch device of the fit: cpu, cuda, cuda:1 (fit.device in the TOML)"),
    workers: Optional[int] = typer.Option(None, "--workers", min=1, help="worker processes, one unit each (executor.workers in the TOML)"),
    preview: bool = typer.Option(True, "--preview/--no-preview", help="write the overlay preview of each clip into --private-dir"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bars or progress lines"),
) -> None:
    """Run a pipeline over the inputs.

    Without --overrides-dir, <private-dir>/overrides (where `anonymizer review` writes) is read
    when it exists.
    """
    _setup_logging(quiet)
    from anonymizer.core.pseudonym import load_secret
    from anonymizer.pipeline.config import load_pipeline
    from anonymizer.pipeline.record import write_run_record
    from anonymizer.pipeline.runner import run_pipeline
    from anonymizer.review.overrides import default_overrides_dir

    if overrides_dir is None and default_overrides_dir(private_dir).is_dir():
        overrides_dir = default_overrides_dir(private_dir)
        logging.getLogger(__name__).info("override files: %s", overrides_dir)
    try:
        config = _with_runtime(_with_model_files(load_pipeline(pipeline), body_model_path, kid_template, vposer), device, workers)
        _check_device(config.fit.device, "--device" if device is not None else pipeline)
        secret = load_secret(key_file)
        from anonymizer.fit.stage import make_fit_cues

        cues = make_fit_cues(camera, roster, overrides_dir)
        with native_stderr_to(private_dir / NATIVE_LOG), make_progress(quiet) as progress:
            _build_anny_once(config)
            result = run_pipeline(config, input, out, private_dir, secret, progress=progress, fit_cues=cues)
            write_run_record(private_dir, out, camera=camera, roster=roster, overrides_dir=overrides_dir)
            previews, preview_stats = _write_previews(config, result, private_dir, overrides_dir, roster, progress) if preview else ({}, None)
    except AnonymizerError as exc:
        _fail(exc)
    except KeyboardInterrupt:
        _interrupted(out)
    _print_run(result, preview_stats)
    from anonymizer.pipeline.outcome import RunPlaces

    places = RunPlaces(
        private_dir=str(private_dir), out=str(out), pipeline=str(pipeline), key_file=str(key_file) if key_file else None, previews=preview,
    )  # fmt: skip
    _print_outcomes(result, previews, overrides_dir, places)
    if result.failures:
        raise typer.Exit(1)


# What native libraries (MediaPipe's C++ core, TFLite) write to stderr during a run, kept
# private: it may name files.
NATIVE_LOG = "native-output.log"


def _with_runtime(config, device: str | None, workers: int | None):
    """The pipeline config with the command line's device and worker count (the fit config and
    the executor are validated again)."""
    if device is not None:
        from anonymizer.fit.config import FitConfig

        config = config.model_copy(update={"fit": FitConfig(**{**dict(config.fit), "device": device})})
    if workers is not None:
        from anonymizer.pipeline.config import ExecutorConfig

        executor = ExecutorConfig(**{**config.executor.model_dump(), "workers": workers})
        config = config.model_copy(update={"executor": executor})
    return config


def _build_anny_once(config) -> None:
    """On a machine that never built the anny body model, build it here, before any stage.

    The stages build their body model in worker processes, which forward only the
    ``anonymizer`` logger's records to the driver (:func:`anonymizer.pipeline.executor.logs_forwarded`),
    not anny's own: the first build there (about a minute) would pass unannounced. Built here, anny's own
    notice ("building the anny body model ...") reaches the steward, and every worker then
    loads it from anny's cache in a second. Once built, this does nothing.
    """
    if config.fit.body_model != "anny":
        return
    from anny.paths import get_anny_cache_path

    cache = get_anny_cache_path()
    if cache.is_dir() and any(cache.iterdir()):
        return
    from anonymizer.body.registry import load_body_model

    load_body_model("anny", device="cpu")


def _check_device(device: str, source) -> None:
    """Refuse a torch device this machine lacks before any stage runs (else every clip's fit
    fails alone, with torch's own words).

    Raises:
        ConfigError: ``device`` is no torch device, or names a CUDA or MPS device not present.
    """
    import torch

    from anonymizer.core.errors import ConfigError

    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError) as exc:
        raise ConfigError(f"fit device {device!r} is not a torch device ({exc}); give cpu, cuda or cuda:N", source) from exc
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(f"fit device {device!r}: this machine's torch sees no CUDA GPU (torch {torch.__version__}); give --device cpu", source)
        if parsed.index is not None and parsed.index >= count:
            raise ConfigError(f"fit device {device!r}: torch sees {count} CUDA GPU(s), cuda:0 to cuda:{count - 1}", source)
    elif parsed.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"fit device {device!r}: MPS is not available on this machine; give --device cpu", source)


def _write_previews(config, result, private_dir: Path, overrides_dir: Path | None, roster: Path | None, progress):
    """The overlay preview of every fitted clip, in the private folder, its frames counted on
    ``progress`` as a stage's are; returns (clip id -> folder, the step's StageStats)."""
    import time

    from anonymizer.core.artifacts import StageStore
    from anonymizer.ingest.stage import IngestOutput
    from anonymizer.pipeline.runner import WORK_DIR, StageStats
    from anonymizer.review.preview import preview_dir, preview_is_current, write_preview

    store = StageStore(Path(result.out_dir) / WORK_DIR)
    stats = StageStats()
    previews, todo = {}, []
    for clip_id in result.clips:
        keys = result.keys.get(clip_id, {})
        tracked = store.load("track", keys["track"]) if "track" in keys else None
        # A clip whose fit is sealed has a preview, whatever a later stage made of it.
        if tracked is None or not tracked.summary.get("tracks") or "fit" not in keys or store.load("fit", keys["fit"]) is None:
            continue  # nobody to look at, or no fit
        if preview_is_current(private_dir, clip_id, keys["fit"], overrides_dir=overrides_dir, roster=roster):
            previews[clip_id] = preview_dir(private_dir, clip_id)
            stats.cached += 1
        else:
            todo.append(clip_id)
    stats.frames = sum(IngestOutput.open(store.path("ingest", result.keys[c]["ingest"])).clip().n_frames for c in todo)
    progress.start(PREVIEW_STEP, stats.frames)
    started = time.perf_counter()
    for clip_id in todo:
        previews[clip_id] = write_preview(
            config, store, result.keys[clip_id], clip_id, Path(result.clips[clip_id]), private_dir, result.out_dir,
            overrides_dir=overrides_dir, roster=roster, progress=lambda n: progress.advance(PREVIEW_STEP, n),
        )  # fmt: skip
        stats.ran += 1
    progress.finish(PREVIEW_STEP)
    stats.seconds = time.perf_counter() - started if todo else 0.0
    return {c: previews[c] for c in result.clips if c in previews}, stats


# The progress name of the previews, written after the stages (not a stage: nothing reads them).
PREVIEW_STEP = "preview"


@app.command()
def review(
    clip: str = typer.Argument(..., help="an input of the run (its path, as given to run) or the clip id of a folder under <private-dir>/preview"),
    private_dir: Path = typer.Option(..., "--private-dir", help="the run's steward-only folder (its preview/ holds what you looked at)"),
    key_file: Optional[Path] = typer.Option(None, "--key-file", help="steward secret (else $ANONYMIZER_SECRET); needed to name a clip by its path"),
    overrides_dir: Optional[Path] = typer.Option(None, "--overrides-dir", help="where to write (default: the folder the run read, else <private-dir>/overrides)"),
    roster: Optional[Path] = typer.Option(None, "--roster", help="roster to check labels against (default: the run's)"),
    name: List[str] = typer.Option([], "--name", help="TRACK=LABEL: the track is this roster subject (role and consent from the roster)"),
    role: List[str] = typer.Option([], "--role", help="TRACK=ROLE: child, adult or other, without a roster subject (no consent)"),
    merge: List[str] = typer.Option([], "--merge", help="TRACK=OTHER: the same person as track OTHER, merged into it"),
    drop: List[str] = typer.Option([], "--drop", help="TRACK: a false track (a reflection, a poster), never fitted or released"),
    confirm: List[str] = typer.Option([], "--confirm", help="TRACK: its proposed role stands"),
) -> None:
    """Confirm or correct a clip's tracks after looking at its preview, and write the clip's
    override file; the next `anonymizer run` refits that clip with it. Without a decision, list
    the clip's tracks and its override file."""
    _setup_logging(False)
    from anonymizer.core.pseudonym import clip_pseudonym, load_secret
    from anonymizer.pipeline.runner import source_digest
    from anonymizer.review.overrides import Decision, apply_decisions, default_overrides_dir, parse_ids, parse_pairs
    from anonymizer.review.preview import PREVIEW_DIR, load_preview, preview_dir, preview_lines
    from anonymizer.track.roles import load_roster, overrides_path

    try:
        path = Path(clip)
        clip_id = clip_pseudonym(load_secret(key_file), source_digest(path)) if path.exists() else clip
        preview = load_preview(private_dir, clip_id)
        if preview is None:
            raise InputError(clip, f"no preview of this clip under {private_dir / PREVIEW_DIR}: run `anonymizer run` on it first (without --no-preview)")
        target = overrides_dir or (Path(preview.overrides_dir) if preview.overrides_dir else default_overrides_dir(private_dir))
        decisions = (
            [Decision(t, "subject", v) for t, v in parse_pairs(name, "--name")]
            + [Decision(t, "role", v.lower()) for t, v in parse_pairs(role, "--role")]
            + [Decision(t, "same_as", int(v) if v.isdigit() else -1) for t, v in parse_pairs(merge, "--merge")]
            + [Decision(t, "drop") for t in parse_ids(drop, "--drop")]
            + [Decision(t, "confirm") for t in parse_ids(confirm, "--confirm")]
        )
        roster_file = roster or (Path(preview.roster) if preview.roster else None)
        roster_data = load_roster(roster_file) if roster_file is not None and decisions else None
        written = apply_decisions(target, preview, decisions, roster_data) if decisions else None
    except AnonymizerError as exc:
        _fail(exc)
    plain = {"markup": False, "highlight": False}
    console.print(f"clip {clip_id} ({preview.source}), preview {preview_dir(private_dir, clip_id)}:", **plain)
    for line in preview_lines(preview):
        console.print(f"  {line}", **plain)
    file = written or overrides_path(target, clip_id)
    if written is None:
        state = f"override file {file}:" if file.is_file() else f"no override file yet ({file})"
        console.print(state, **plain)
        if file.is_file():
            console.print(file.read_text(encoding="utf-8").rstrip(), **plain)
        console.print("decide with --name TRACK=LABEL, --role TRACK=ROLE, --merge TRACK=OTHER, --drop TRACK or --confirm TRACK", **plain)
        return
    console.print(f"wrote {written}:", **plain)
    console.print(written.read_text(encoding="utf-8").rstrip(), **plain)
    for d in decisions:
        if d.kind == "role" and d.value == "child" or d.kind == "confirm" and next(t for t in preview.tracks if t.track_id == d.track_id).role == "child":
            console.print(f"note: track {d.track_id} is a child without a roster subject: no consent, so it is not released; name it with --name {d.track_id}=LABEL", **plain)
    read_by_run = preview.overrides_dir is not None and Path(preview.overrides_dir) == Path(target).resolve()
    how = "" if read_by_run or Path(target).resolve() == default_overrides_dir(private_dir).resolve() else f" with --overrides-dir {target}"
    console.print(f"next: run `anonymizer run` again as before{how}; this clip is refitted and the other clips' fits are reused", **plain)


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
        # The demo's private folder, as run_demo chooses it: native lines are kept beside its key.
        private = private_dir if private_dir is not None else out.with_name(out.name + "-private")
        with native_stderr_to(private / NATIVE_LOG), make_progress(quiet) as progress:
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
    from anonymizer.pipeline.outcome import RunPlaces

    # The demo's key file lies in its private folder (anonymizer.demo.job writes it there).
    key = private / "steward.key"
    places = RunPlaces(private_dir=str(private), out=str(out), pipeline=str(pipeline), key_file=str(key) if key.is_file() else None)
    _print_outcomes(outcome.result, {}, None, places)
    if outcome.html_path is not None:
        # The report a person reads (the line above is its JSON).
        console.print(f"html:    {outcome.html_path}", markup=False, highlight=False)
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
    _setup_logging(True)  # mlcroissant's absl warnings on every release say nothing a steward can act on
    from anonymizer.package.release import verify_release

    try:
        problems = verify_release(release, public_key=public_key)
    except AnonymizerError as exc:
        _fail(exc)
    if problems:
        for problem in problems:
            console.print(f"[red]{escape(problem)}[/]")
        console.print(f"[bold red]{len(problems)} problem(s) in {escape(str(release))}[/]")
        raise typer.Exit(1)
    console.print(f"{release}: every file, checksum, schema and CRC verified", markup=False)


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


@release_app.command("info")
def info_command(
    release: Path = typer.Argument(..., help="release folder (OUT/release or one <name>/<version>/)"),
    as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
) -> None:
    """Subjects, sessions, frames, formats, gate, shape mitigation and licence of a release."""
    from anonymizer.release import open as open_release
    from anonymizer.release.summary import info_lines

    try:
        info = open_release(release).info()
    except AnonymizerError as exc:
        _fail(exc)
    if as_json:
        print(json.dumps(info, indent=2))
        return
    for line in info_lines(info):
        console.print(line, soft_wrap=True, highlight=False)


@release_app.command("preview")
def preview_command(
    release: Path = typer.Argument(..., help="release folder"),
    out: Path = typer.Option(..., "--out", "-o", help="preview file: .png (a few frames side by side) or .mp4 (the session)"),
    session: Optional[str] = typer.Option(None, "--session", help="session id (default: the first)"),
    frames: int = typer.Option(4, min=1, help=".png: frames shown"),
    scale: float = typer.Option(0.5, min=0.05, max=2.0, help="image size against the session's camera"),
) -> None:
    """Render one session's released mesh from the shards alone (no source, no video)."""
    from anonymizer.package.preview import render_preview
    from anonymizer.release import ReleaseError
    from anonymizer.release import open as open_release

    try:
        opened = open_release(release)
        by_id = {s.session_id: s for s in opened.sessions}
        if session is not None and session not in by_id:
            raise ReleaseError(f"no session {session}; sessions: {', '.join(sorted(by_id))}", str(release))
        chosen = by_id[session] if session is not None else opened.sessions[0]
        render_preview(chosen, out, frames=frames, scale=scale)
    except AnonymizerError as exc:
        _fail(exc)
    console.print(f"preview of {chosen.subject.subject_id}/{chosen.session_id}: {out}", markup=False)


estimator_app = typer.Typer(help="The keypoint estimator of size and age (AionHMR-b-kp).", no_args_is_help=True)
app.add_typer(estimator_app, name="estimator")


@estimator_app.command("train")
def estimator_train(
    out: Path = typer.Option(..., "--out", help="folder for aionhmr-b-kp.safetensors and its .json (the package's: anonymizer/estimate/data)"),
    subjects: Optional[int] = typer.Option(None, help="synthetic training subjects (default: the shipped weights' number)"),
    epochs: Optional[int] = typer.Option(None, help="training passes (default: the shipped weights' number)"),
    seed: int = typer.Option(0),
    cache: Optional[Path] = typer.Option(None, help="keep the generated synthetic data here and reuse it"),
    redetect: Optional[int] = typer.Option(
        None, help="first render this many synthetic subjects, run the keypoint stage's detector on them and refit the detector map (the shipped map's: 1500)"
    ),
) -> None:
    """Regenerate the synthetic training data and retrain the estimator (seeded, CPU)."""
    from anonymizer.estimate.train import main as train_main

    argv = ["--out", str(out), "--seed", str(seed)] + (["--subjects", str(subjects)] if subjects else []) + (["--epochs", str(epochs)] if epochs else [])
    if redetect:
        import tempfile

        from anonymizer.demo.detections import main as detections_main
        from anonymizer.estimate.detector_map import MAP_NAME, RESIDUALS_NAME

        detector_map = out / MAP_NAME
        pairs = (cache or Path(tempfile.mkdtemp(prefix="anonymizer-pairs-"))) / f"detector-pairs-{redetect}-{seed}.npz"
        if detections_main(["--out", str(detector_map), "--pairs", str(pairs), "--subjects", str(redetect), "--seed", str(seed)]):
            raise typer.Exit(1)
        argv += ["--detector-map", str(detector_map), "--detector-residuals", str(out / RESIDUALS_NAME)]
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

    changed = write_schemas(resource_dir("schemas"), check=check)
    if check and changed:
        console.print("[red]schemas out of date:[/] " + ", ".join(changed))
        raise typer.Exit(1)
    console.print(json.dumps({"changed": changed}))


@app.command("audit")
def audit_command(
    pipeline: Path = typer.Argument(..., help="pipeline TOML file (its [audit] section holds adapters, prompts and gates)"),
    labels: Path = typer.Option(..., "--labels", "-l", help="steward's CSV: source,action,person[,track] (kept private)"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder of the run (reused; missing stages are run)"),
    private_dir: Path = typer.Option(
        ..., "--private-dir", help="steward-only folder, outside --out: the pseudonym map, and what the model said about the originals"
    ),
    key_file: Optional[Path] = typer.Option(None, "--key-file", help="steward secret (else $ANONYMIZER_SECRET)"),
    describer: Optional[str] = typer.Option(None, "--describer", help="override [audit.action.describer].adapter, e.g. fake-motion"),
    judge: Optional[str] = typer.Option(None, "--judge", help="override [audit.action.judge].adapter, e.g. embedding-minilm"),
    camera: Optional[Path] = typer.Option(None, "--camera", help="calibrated camera (default: the one the run of --out used)"),
    roster: Optional[Path] = typer.Option(None, "--roster", help="roster (default: the one the run of --out used)"),
    overrides_dir: Optional[Path] = typer.Option(None, "--overrides-dir", help="override files (default: the folder the run of --out used)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bars"),
) -> None:
    """Measure action preservation and re-identification risk; write report/audit.html and audit-full.json.

    Without --camera, --roster or --overrides-dir, the files the last run or audit of --out used
    are read (recorded in --private-dir), else <private-dir>/overrides when it exists.
    """
    from anonymizer.audit.review import read_labels
    from anonymizer.core.pseudonym import load_secret
    from anonymizer.pipeline.audit import run_audit
    from anonymizer.pipeline.config import load_pipeline
    from anonymizer.pipeline.record import read_run_record, write_run_record
    from anonymizer.review.overrides import default_overrides_dir

    _setup_logging(quiet)
    # The steward's files the last run or audit of --out used (recorded in the private folder):
    # the audit's rerun of the pipeline must see the same cues, or every fit would be redone
    # without them.
    record = read_run_record(private_dir, out)
    if record is not None:
        camera = camera or record.camera
        roster = roster or record.roster
        overrides_dir = overrides_dir or record.overrides_dir
    if overrides_dir is None and default_overrides_dir(private_dir).is_dir():
        overrides_dir = default_overrides_dir(private_dir)  # where `anonymizer review` writes, as `run` reads it
    try:
        config = load_pipeline(pipeline)
        action = config.audit.action
        if describer:
            action = action.model_copy(update={"describer": action.describer.model_copy(update={"adapter": describer})})
        if judge:
            action = action.model_copy(update={"judge": action.judge.model_copy(update={"adapter": judge})})
        config = config.model_copy(update={"audit": config.audit.model_copy(update={"action": action})})
        _check_device(config.fit.device, pipeline)
        secret = load_secret(key_file)
        with native_stderr_to(private_dir / NATIVE_LOG), make_progress(quiet) as progress:
            from anonymizer.fit.stage import make_fit_cues

            cues = make_fit_cues(camera, roster, overrides_dir)
            # Recorded as `run` records its files, before the pipeline runs: the stage outputs
            # it makes under --out are made with these cues, even when a measurement then fails,
            # so a later audit of a folder no `run` made (given no --roster) refits with them too.
            write_run_record(private_dir, out, camera=camera, roster=roster, overrides_dir=overrides_dir)
            _build_anny_once(config)
            outcome = run_audit(config, read_labels(labels), out, private_dir, secret, progress=progress, fit_cues=cues)
    except AnonymizerError as exc:
        _fail(exc)
    report = outcome.report
    _print_run(outcome.run)
    action_result = report.action_preservation
    if action_result is not None and action_result.overall.normalised_preservation is not None:
        n = action_result.overall.normalised_preservation
        console.print(f"  action preservation (normalised): {n.mean:.3f} [{n.low:.3f}, {n.high:.3f}] over {action_result.clips} clips")
    if report.reidentification is not None:
        for before, after in zip(report.reidentification.before, report.reidentification.after):
            console.print(
                f"  re-identification from {before.features}: top-1 {_pct(before.top1)} -> {_pct(after.top1)} "
                f"({report.reidentification.mitigation}), chance {_pct(before.chance)}"
            )
    # Every text below may hold TOML table names ([audit.gates.switched_off]) or a steward's
    # reason in brackets: escaped, so Rich markup never swallows them. A subject's lines name
    # the clip: a child in two clips has a row of gates and a release entry in each.
    for subject in report.subjects:
        failed = [g.name for g in subject.gates if not g.passed]
        console.print(escape(f"  subject {subject.subject_id} in clip {subject.clip_id} ({subject.action}): {'pass' if subject.passed else 'FAIL: ' + '; '.join(failed)}"))
    for item in report.missing:
        console.print(f"  [red]missing:[/] {escape(item)}")
    for flag in report.flags:
        console.print(f"  [red]flagged:[/] {escape(flag)}")
    for off in report.switched_off:
        console.print(escape(f"  gate switched off: {off.gate} ({off.reason})"))
    for entry in report.release:
        why = "released" if entry.released else "not released: " + "; ".join(entry.decided_by)
        console.print(escape(f"  release {entry.subject_id} in clip {entry.clip_id}: {why}"))
    if report.stand_ins:
        console.print(f"  [yellow]DRY RUN:[/] {escape(', '.join(report.stand_ins))} stood in for a model; this is no decision")
    console.print(escape(f"audit: {report.decision}\nreport: {outcome.html_path}\n        {outcome.json_path}"))
    if not report.passed:
        raise typer.Exit(1)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.0f} %"


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
