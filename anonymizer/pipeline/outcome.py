"""What happened to each input of a run, read back from its stage outputs.

One :class:`InputOutcome` per input the run reached the fit with: people tracked, tracks fitted,
tracks left out and why, subjects released and why the others were refused. The CLI prints it as
one line per input, then what the steward does next for the refused subjects, step by the reasons
that kept each out; the source path lives in memory only (the outputs hold the clip id).
"""

from __future__ import annotations

import logging
import shlex
from dataclasses import dataclass, field
from pathlib import Path

from anonymizer.core.artifacts import StageStore

logger = logging.getLogger(__name__)

# The fit's reasons for leaving a track out (its summary's "tracks_left_out"), as a steward reads them.
LEFT_OUT_REASONS = {
    "steward_dropped": "dropped by the steward",
    "steward_merged": "merged into another by the steward",
    "too_short": "too short",
    "too_few_keypoints": "too few visible keypoints",
}

# The package gate's reasons (anonymizer/package/gate.py) a steward's review fixes: who the track is.
_STEWARD_REASONS = ("no consent record", "role ", "the roles file names another subject")
# A refusal that is the steward's own decision, not a problem: nothing to do about it.
_DECIDED_OTHER = ("role adult, confirmed", "role other, confirmed")
# The next steps, in the order they are given. The commands name the run's own folders and files
# where the CLI knows them (``{private_dir}``, ``{out}``, ``{pipeline}``, ``{key}``), so a steward
# can copy them; a placeholder in angle brackets stands for what only the steward knows.
REVIEW_STEP = (
    "look at the preview and name who is whom with `anonymizer review {source} --private-dir {private_dir}{key} --name TRACK=LABEL` "
    "(or --role, --merge, --drop; a release needs a roster child with consent), then run again"
)
MEASURE_STEP = (
    "measure {what} with `anonymizer audit {pipeline} --labels <labels.csv> --out {out} --private-dir {private_dir}{key}`, "
    "or switch the gate off with a reason in [audit.gates.switched_off] ({keys})"
)
QUALITY_STEP = "see in the report (the `report:` line) which quality gate of the fit or its mesh video failed, and check the input"
FAILURE_STEP = "fix the failures above (one line per input), then run the same command again: finished outputs are reused"


@dataclass(frozen=True)
class RunPlaces:
    """What the steward's next commands name: the run's private folder, output folder, pipeline
    file and key file (``None``: not known, shown as a placeholder)."""

    private_dir: str | None = None
    out: str | None = None
    pipeline: str | None = None
    key_file: str | None = None
    previews: bool = True  # False: the run was told --no-preview, so there is none to look at yet

    def fields(self) -> dict[str, str]:
        def shown(value: str | None, placeholder: str) -> str:
            return shlex.quote(str(value)) if value is not None else placeholder

        key = f" --key-file {shlex.quote(str(self.key_file))}" if self.key_file is not None else ""
        return {"private_dir": shown(self.private_dir, "..."), "out": shown(self.out, "<out>"), "pipeline": shown(self.pipeline, "<pipeline>"), "key": key}


def review_step(source: str = "<input>", places: RunPlaces = RunPlaces()) -> str:
    step = REVIEW_STEP.format(source=source if source.startswith("<") else shlex.quote(source), **places.fields())
    return step if places.previews else "run again without --no-preview to write the previews, then " + step


def _unmeasured_gate(reason: str) -> tuple[str, str] | None:
    """(what, [audit.gates.switched_off] key) of a gate only ``anonymizer audit`` measures, when
    ``reason`` is that gate not measured (or scored by a stand-in); else None."""
    from anonymizer.audit.config import SwitchableGate
    from anonymizer.audit.report import ACTION_GATE, NOT_MEASURED_BY_RUN, REID_GATE

    if NOT_MEASURED_BY_RUN not in reason and "a stand-in, no measurement" not in reason:
        return None
    if reason.startswith(ACTION_GATE):
        what = "action preservation" + (" with a real [audit.action.describer], not a stand-in" if "a stand-in" in reason else "")
        return what, f'{SwitchableGate.ACTION_PRESERVATION.value} = "why"'
    if reason.startswith(REID_GATE):
        return "re-identification risk", f'{SwitchableGate.REIDENTIFICATION.value} = "why"'
    return None


def next_steps(refusals: list[list[str]], source: str = "<input>", places: RunPlaces = RunPlaces()) -> list[str]:
    """What the steward does next, from each refused subject's reasons (``refusals``: one list of
    reasons per subject, the report's ``decided_by`` or the package gate's reasons): a review
    where the gate did not know who the track is, ``anonymizer audit`` (or a gate switched off)
    where a gate was not measured, the report where a quality gate failed. A subject the steward
    confirmed as an adult or other needs nothing. ``places``: the run's folders the commands name."""
    review, quality = False, False
    unmeasured: dict[str, str] = {}
    for reasons in refusals:
        plain = [r.removeprefix("release gate: ") for r in reasons]
        if any(r.startswith(_DECIDED_OTHER) for r in plain):
            continue
        for reason in plain:
            gate = _unmeasured_gate(reason)
            if gate is not None:
                unmeasured.setdefault(*gate)
            elif reason.startswith(_STEWARD_REASONS):
                review = True
            else:
                quality = True
    steps = []
    if review:
        steps.append(review_step(source, places))
    if unmeasured:
        steps.append(MEASURE_STEP.format(what=" and ".join(unmeasured), keys=", ".join(unmeasured.values()), **places.fields()))
    if quality:
        steps.append(QUALITY_STEP)
    return steps


@dataclass
class InputOutcome:
    source: str  # memory only
    clip_id: str
    tracked: int = 0  # tracks the tracker kept: the people found (a person split in two counts twice)
    fitted: int = 0
    left_out: dict[str, int] = field(default_factory=dict)  # reason -> tracks
    released: int = 0
    refused: int = 0
    reasons: dict[str, int] = field(default_factory=dict)  # the gate's reason -> refused tracks it applies to
    packaged: bool = False  # the package stage ran for this clip
    refusals: list[list[str]] = field(default_factory=list)  # each refused subject's reasons
    failed_stage: str | None = None  # the stage at which this input failed (its problem is in the run's failures)
    track_known: bool = True  # the track stage finished, so ``tracked`` is a count, not a blank

    def next_steps(self, source: str | None = None, places: RunPlaces = RunPlaces()) -> list[str]:
        """:func:`next_steps` of this input's refused subjects (each reason its own subject when
        only the counts are known); for an input that failed, fixing that failure."""
        if self.failed_stage is not None:
            return [FAILURE_STEP]
        return next_steps(self.refusals or [[r] for r in self.reasons], self.source if source is None else source, places)

    def line(self) -> str:
        """``<source>: 3 tracks found, 2 fitted (left out: 1 too short), 1 subject released (1 refused: ...)``;
        an input that failed says at which stage, after what it got to."""
        failed = f"the {self.failed_stage} stage failed (see the failures above)" if self.failed_stage is not None else None
        if not self.track_known:
            return f"{self.source}: {failed or 'not tracked'}"
        if self.tracked == 0:
            return f"{self.source}: " + (f"no person found, {failed}" if failed else "no person found")
        parts = [f"{self.tracked} track{'' if self.tracked == 1 else 's'} found"]
        if self.failed_stage != "fit":  # a failed fit fitted nobody: "0 fitted" would read as a verdict
            fitted = f"{self.fitted} fitted"
            if self.left_out:
                fitted += " (left out: " + ", ".join(f"{n} {LEFT_OUT_REASONS.get(r, r)}" for r, n in sorted(self.left_out.items())) + ")"
            parts.append(fitted)
        if failed:
            parts.append(failed)
        elif self.packaged:
            released = f"{self.released} subject{'' if self.released == 1 else 's'} released"
            if self.refused:
                why = "; ".join(r if n == 1 else f"{r} ({n} tracks)" for r, n in sorted(self.reasons.items()))
                released += f" ({self.refused} refused: {why})"
            parts.append(released)
        return f"{self.source}: " + ", ".join(parts)


def _summary(store: StageStore, stage: str, key: str | None) -> dict | None:
    manifest = store.load(stage, key) if key else None
    return manifest.summary if manifest is not None else None


def input_outcomes(result) -> list[InputOutcome]:
    """Per input of the run (``result``: a RunResult), in input order: every input that reached
    the track stage, and every one that failed before it."""
    from anonymizer.package.stage import PackageOutput
    from anonymizer.pipeline.runner import WORK_DIR

    store = StageStore(Path(result.out_dir) / WORK_DIR)
    # The first stage each input failed at (a later stage never runs for it).
    failed_at: dict[str, str] = {}
    for failure in getattr(result, "failures", None) or []:
        failed_at.setdefault(failure.source, failure.stage)
    outcomes = []
    for clip_id, source in result.clips.items():
        keys = result.keys.get(clip_id, {})
        track = _summary(store, "track", keys.get("track"))
        if track is None:
            if source in failed_at:
                outcomes.append(InputOutcome(source=source, clip_id=clip_id, failed_stage=failed_at[source], track_known=False))
            continue
        outcome = InputOutcome(source=source, clip_id=clip_id, tracked=int(track.get("tracks", 0)), failed_stage=failed_at.get(source))
        fit = _summary(store, "fit", keys.get("fit"))
        if fit is not None:
            outcome.fitted = int(fit.get("tracks", 0))
            outcome.left_out = {str(r): int(n) for r, n in (fit.get("tracks_left_out") or {}).items()}
        package_key = keys.get("package")
        if package_key and store.load("package", package_key) is not None:
            outcome.packaged = True
            try:
                decisions = [
                    {"released": d.released, "reasons": d.reasons}
                    for d in PackageOutput.open(store.path("package", package_key)).decisions()
                ]
            except (OSError, ValueError, KeyError):  # pydantic's ValidationError is a ValueError
                decisions = []
            # What the release holds is the report's release section (the package gate plus every
            # gate of the report); the package gate alone would count a subject the report kept out.
            report = getattr(result, "report", None)
            if report is not None:
                decisions = [
                    {"released": e.released, "reasons": e.decided_by} for e in report.release if e.clip_id == clip_id
                ]
            for decision in decisions:
                if decision.get("released"):
                    outcome.released += 1
                    continue
                outcome.refused += 1
                outcome.refusals.append(list(decision.get("reasons") or ["refused"]))
                for reason in decision.get("reasons") or ["refused"]:
                    outcome.reasons[reason] = outcome.reasons.get(reason, 0) + 1
        outcomes.append(outcome)
    return outcomes
