"""``anonymizer audit``: the full audit of a run, for the CLI to register.

``anonymizer/cli.py`` registers it with ``app.command("audit")(audit_command)``. It sets up
logging and progress bars the way ``run`` does (imported from the CLI module when it runs, so
the library keeps no terminal state of its own), and exits 0 when the report passes, 1 when it
fails or is incomplete, 2 on an error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from anonymizer.core.errors import AnonymizerError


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
    camera: Optional[Path] = typer.Option(None, "--camera", help="the run's calibrated camera, as given to `anonymizer run`"),
    roster: Optional[Path] = typer.Option(None, "--roster", help="the run's roster, as given to `anonymizer run`"),
    overrides_dir: Optional[Path] = typer.Option(None, "--overrides-dir", help="the run's override files, as given to `anonymizer run`"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bars"),
) -> None:
    """Measure action preservation and re-identification risk; write report/audit.html and audit-full.json."""
    from anonymizer import cli
    from anonymizer.audit.review import read_labels, run_audit
    from anonymizer.core.pseudonym import load_secret
    from anonymizer.pipeline.config import load_pipeline

    cli._setup_logging(quiet)
    try:
        config = load_pipeline(pipeline)
        action = config.audit.action
        if describer:
            action = action.model_copy(update={"describer": action.describer.model_copy(update={"adapter": describer})})
        if judge:
            action = action.model_copy(update={"judge": action.judge.model_copy(update={"adapter": judge})})
        config = config.model_copy(update={"audit": config.audit.model_copy(update={"action": action})})
        secret = load_secret(key_file)
        with cli.RichProgress(not quiet) as progress:
            from anonymizer.fit.stage import make_fit_cues

            cues = make_fit_cues(camera, roster, overrides_dir)
            outcome = run_audit(config, read_labels(labels), out, private_dir, secret, progress=progress, fit_cues=cues)
    except AnonymizerError as exc:
        cli._fail(exc)
    report = outcome.report
    cli._print_run(outcome.run)
    action_result = report.action_preservation
    if action_result is not None and action_result.overall.normalised_preservation is not None:
        n = action_result.overall.normalised_preservation
        cli.console.print(f"  action preservation (normalised): {n.mean:.3f} [{n.low:.3f}, {n.high:.3f}] over {action_result.clips} clips")
    if report.reidentification is not None:
        for before, after in zip(report.reidentification.before, report.reidentification.after):
            cli.console.print(
                f"  re-identification from {before.features}: top-1 {_pct(before.top1)} -> {_pct(after.top1)} "
                f"({report.reidentification.mitigation}), chance {_pct(before.chance)}"
            )
    for subject in report.subjects:
        failed = [g.name for g in subject.gates if not g.passed]
        cli.console.print(f"  subject {subject.subject_id} ({subject.action}): {'pass' if subject.passed else 'FAIL: ' + '; '.join(failed)}")
    for item in report.missing:
        cli.console.print(f"  [red]missing:[/] {item}")
    decision = "PASS" if report.passed else ("INCOMPLETE" if not report.complete else "FAIL")
    cli.console.print(f"audit: {decision}\nreport: {outcome.html_path}\n        {outcome.json_path}")
    if not report.passed:
        raise typer.Exit(1)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.0f} %"
