"""The runner: every stage, in order, over every input, each unit keyed, cached and resumable.

The stages are :data:`STAGES`, the declarations (:class:`~anonymizer.core.stage.Stage`) of
:data:`~anonymizer.pipeline.config.STAGE_ORDER`; the runner knows what each reads, whether it
needs the source, the secret or the clip's cues, and what its progress counts only from them.

For each clip, stage N's key hashes stage N's name, code version and config with the key of
stage N-1 (the clip's pseudonym for ingest). A unit whose key already has a complete output is
skipped, so a rerun does no work, a changed config reruns that stage and the ones after it, and a
killed run resumes where it stopped. A failing input is reported and skipped by later stages;
the other inputs still finish. An input in which nobody is found is no failure: it is reported as
a :class:`Notice`. Inputs of the same content are processed once, and each is reported. One run at
a time holds an output folder (:mod:`anonymizer.pipeline.lock`).

A run-level stage (``per_run``: the shapes stage, :mod:`anonymizer.shapes.stage`, which fixes the
shape every track is released with) has one unit over every live clip: its key hashes its config
and the key of every output it reads. The units that read it get it as an input, and their keys
hash their clip's part of it (``clip_part``), not its key, so a changed mitigation re-renders and
re-packages while the fit is reused, and a clip whose part did not change is not redone.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Protocol, Sequence

from anonymizer.audit.privacy import scan_outputs, sensitive_tokens
from anonymizer.audit.records import RunReport
from anonymizer.core.artifacts import StageStore, write_json_atomic
from anonymizer.core.errors import AnonymizerError, InputError, StageError
from anonymizer.core.hashing import canonical_json, sha256_bytes, sha256_file, stage_key
from anonymizer.core.pseudonym import PrivateMap, clip_pseudonym, ensure_outside
from anonymizer.core.stage import RUN_UNIT, Opener, Stage, StageOutput, Unit
from anonymizer.pipeline.config import STAGE_ORDER, PipelineConfig, StageName
from anonymizer.audit.report import build_run_report, pipeline_release, released_subjects_of
from anonymizer.package.assemble import assemble_release
from anonymizer.package.gate import package_decisions, release_disagreement
from anonymizer.package.signing import release_signing_key
from anonymizer.pipeline.executor import Executor, InlineExecutor, ProcessExecutor
from anonymizer.pipeline.lock import output_lock
from anonymizer.pipeline.units import execute_unit, stage_code_version, stage_module
from anonymizer.track.roles import confirms_child

if TYPE_CHECKING:
    from anonymizer.fit.stage import FitCues

logger = logging.getLogger(__name__)

WORK_DIR = "work"
RELEASE_DIR = "release"
REPORT_DIR = "report"
REPORT_FILE = "audit.json"
STAGES: tuple[Stage, ...] = tuple(stage_module(s.value).STAGE for s in STAGE_ORDER)
assert [s.name for s in STAGES] == [s.value for s in STAGE_ORDER]
# What each stage's progress counts (its units call progress() once per such item).
PROGRESS_UNITS = {s.name: s.progress_unit for s in STAGES}
# Stages that search with lower thresholds where the steward confirms a child (track.roles.confirms_child).
_SEARCHES_HARDER = {StageName.KEYPOINTS, StageName.TRACK}

class ProgressSink(Protocol):
    def start(self, stage: str, total: int) -> None: ...
    def advance(self, stage: str, n: int) -> None: ...
    def finish(self, stage: str) -> None: ...


class NullProgress:
    def start(self, stage: str, total: int) -> None:
        pass

    def advance(self, stage: str, n: int) -> None:
        pass

    def finish(self, stage: str) -> None:
        pass


@dataclass
class StageStats:
    ran: int = 0
    cached: int = 0
    failed: int = 0
    seconds: float = 0.0  # wall time of the units that ran
    frames: int = 0  # frames (or units, for unit-counted stages) the units that ran covered


@dataclass
class Failure:
    source: str  # shown on the steward's terminal only
    stage: str
    problem: str


@dataclass
class Notice:
    """A normal outcome worth a line of its own (nobody found, an input given twice)."""

    source: str  # shown on the steward's terminal only
    text: str  # the whole sentence, naming the source


@dataclass
class RunResult:
    out_dir: Path
    clips: dict[str, str] = field(default_factory=dict)  # clip id -> source (memory only)
    stages: dict[str, StageStats] = field(default_factory=dict)
    keys: dict[str, dict[str, str]] = field(default_factory=dict)  # clip -> stage -> key
    run_keys: dict[str, str] = field(default_factory=dict)  # run-level stage -> key of its one output
    failures: list[Failure] = field(default_factory=list)
    notices: list[Notice] = field(default_factory=list)
    report: RunReport | None = None
    released: Path | None = None  # the release folder built, None when nobody passed the gate

    @property
    def ok(self) -> bool:
        return not self.failures and self.report is not None and self.report.passed

    @property
    def shapes_key(self) -> str | None:
        """The run's released-shapes output (``work/shapes/<key>``), once the shapes stage ran."""
        return self.run_keys.get(StageName.SHAPES.value)

    @property
    def release_dir(self) -> Path:
        return self.out_dir / RELEASE_DIR

    @property
    def report_path(self) -> Path:
        return self.out_dir / REPORT_DIR / REPORT_FILE


def source_digest(path: Path) -> str:
    """Content digest of a file, or of a folder's files (relative names and digests)."""
    if path.is_dir():
        parts = [f"{p.relative_to(path).as_posix()}\0{sha256_file(p)}" for p in sorted(path.rglob("*")) if p.is_file()]
        return sha256_bytes("\n".join(parts).encode("utf-8"))
    return sha256_file(path)


def make_executor(config: PipelineConfig) -> Executor:
    if config.executor.kind == "inline":
        return InlineExecutor()
    if config.executor.kind == "ray":
        from anonymizer.pipeline.ray_executor import RayExecutor, unit_resources

        return RayExecutor(config.executor.address, unit_resources, max_retries=config.executor.max_retries)
    return ProcessExecutor(config.executor.workers, config.executor.threads_per_worker)


def run_pipeline(
    config: PipelineConfig,
    inputs: Sequence[Path],
    out_dir: Path,
    private_dir: Path,
    secret: bytes,
    *,
    progress: ProgressSink | None = None,
    executor: Executor | None = None,
    fit_cues: "FitCues | dict[str, FitCues] | Callable[[str], FitCues | None] | None" = None,
) -> RunResult:
    """Run every stage over ``inputs``; outputs under ``out_dir``, the pseudonym map in ``private_dir``.

    ``fit_cues`` are what the fit knows beyond pixels (a calibrated camera, the roster and a
    clip's override file), for every clip, per clip id, or from a function of the clip id; their
    content joins the fit's key, so an edited roster or override refits. Where they confirm a
    child, the detector and tracker search harder, if the cues are known before any stage ran
    (given outright, or :class:`~anonymizer.fit.stage.StewardCues`); a function of the clip id is
    asked at the fit only, since it may read the tracker's output.

    Raises:
        OutputInUse: another run holds ``out_dir``.
    """
    out_dir = Path(out_dir)
    private_dir = Path(private_dir)
    ensure_outside(private_dir, out_dir)
    with output_lock(out_dir):
        return _run_locked(config, inputs, out_dir, private_dir, secret, progress, executor, fit_cues)


def _run_locked(config, inputs, out_dir: Path, private_dir: Path, secret: bytes, progress, executor, fit_cues) -> RunResult:
    progress = progress or NullProgress()
    executor = executor or make_executor(config)
    store = StageStore(out_dir / WORK_DIR)
    result = RunResult(out_dir=out_dir)

    sources: dict[str, Path] = {}
    duplicates: dict[str, list[Path]] = {}  # clip id -> the later inputs of the same content
    for raw in inputs:
        path = Path(raw)
        try:
            if not path.exists():
                raise InputError(path, "no such file or folder")
            clip_id = clip_pseudonym(secret, source_digest(path))
        except InputError as exc:
            result.failures.append(Failure(str(path), "ingest", exc.problem))
            continue
        except OSError as exc:
            result.failures.append(Failure(str(path), "ingest", f"cannot read ({exc.strerror})"))
            continue
        if clip_id in sources:
            duplicates.setdefault(clip_id, []).append(path)
            continue
        sources[clip_id] = path
    result.clips = {c: str(p) for c, p in sources.items()}
    live = list(sources)
    previous: dict[str, str] = {c: c for c in live}  # clip -> the key its next clip-level unit hashes
    parts: dict[str, dict[str, str]] = {}  # run-level stage -> clip -> its part of that stage's output

    for stage in STAGES:
        if stage.per_run:
            live = _run_per_run(stage, config, store, result, live, sources, progress, parts)
            continue
        failed = _run_per_clip(stage, config, store, result, live, sources, previous, parts, secret, fit_cues, executor, progress)
        live = [c for c in live if c not in failed]
        previous = {c: result.keys[c][stage.name] for c in live}
        if stage.name == StageName.FIT.value:
            result.notices.extend(_nobody_fitted(store, result, live, sources))

    _report_duplicates(config, result, sources, duplicates)
    _update_private_map(private_dir, store, result, live, fit_cues)
    # The release holds exactly whom the report releases: one list of gates decides both.
    decisions = package_decisions(store, {c: result.keys[c] for c in live})
    clip_audits = _clip_audits(store, result, live)
    tokens = [t for c in result.clips for t in sensitive_tokens(sources[c], config.ingest)]

    def release(admitted: set[str]):
        return assemble_release(
            config, store, {c: result.keys[c] for c in live}, result.release_dir, release_signing_key(secret), admitted, [t.text for t in tokens]
        )

    result.released = release(released_subjects_of(pipeline_release(config, clip_audits, decisions)))
    (result.out_dir / REPORT_DIR).mkdir(parents=True, exist_ok=True)
    # Scan before the report exists; the report holds no token, only where findings were.
    privacy = scan_outputs(result.out_dir, tokens, secret)
    report = build_run_report(config, clip_audits, len(result.failures), privacy, decisions)
    if not privacy.passed and result.released is not None:
        # The scan found something in the outputs: the report releases nobody, and the release
        # it scanned is withdrawn (assemble_release removes a release that admits nobody).
        result.released = release(released_subjects_of(report.release))
    result.report = _write_report(result, report)
    return result


def _opener(store: StageStore, keys: Mapping[str, str]) -> Opener:
    """The outputs of one clip, by their readers: ``opener(FitOutput)`` is the clip's fit."""

    def open_output(output: type[StageOutput]):
        return output.open(store.path(output.stage, keys[output.stage]))

    return open_output


def _cues_of(fit_cues, clip_id: str):
    return fit_cues.get(clip_id) if isinstance(fit_cues, dict) else (fit_cues(clip_id) if callable(fit_cues) else fit_cues)


def _known_before_stages(fit_cues) -> bool:
    """Whether the cues can be asked before any stage ran: given outright, or from a source that
    says it reads only the steward's files (:class:`~anonymizer.fit.stage.StewardCues`). A
    steward's own function of the clip id may read what the tracker made: asked at the fit only."""
    return not callable(fit_cues) or bool(getattr(fit_cues, "known_before_stages", False))


def _unit_config(stage: StageName, config, cues):
    """The config of one clip's unit: the stage's, lowered where the steward confirms a child."""
    if stage in _SEARCHES_HARDER and cues is not None and confirms_child(cues.roster, cues.overrides):
        # A child the steward confirms in this session is searched for with lower
        # thresholds; the lowered config is the unit's, so it has its own key.
        return config.for_confirmed_child()
    return config


def _run_per_clip(
    stage: Stage, config: PipelineConfig, store: StageStore, result: RunResult, live: list[str], sources: dict[str, Path],
    previous: dict[str, str], parts: dict[str, dict[str, str]], secret: bytes, fit_cues, executor: Executor, progress: ProgressSink,
) -> set[str]:
    """Key every live clip's unit of ``stage``, run those without a sealed output; return the clips that failed."""
    name = stage.name
    code_version = stage_code_version(name)
    stage_config = config.stage_config(StageName(name))
    stats = StageStats()
    units: list[Unit] = []
    frames_total = 0
    for clip_id in live:
        keys = result.keys.setdefault(clip_id, {})
        inputs = {s: k for s, k in keys.items() if s not in parts}  # every earlier clip-level output
        upstream = [previous[clip_id]]
        for read in stage.reads:
            if read.stage in parts:  # a run-level output: the unit hashes its clip's part of it
                inputs[read.stage] = keys[read.stage]
                upstream.append(f"{read.stage}:{parts[read.stage][clip_id]}")
        # Only the stages that use a clip's cues ask for them (a steward's function of the clip id may
        # read what an earlier stage made); the detector and tracker only cues known before any stage.
        early = StageName(name) in _SEARCHES_HARDER and _known_before_stages(fit_cues)
        cues = _cues_of(fit_cues, clip_id) if stage.takes_cues or early else None
        unit_config = _unit_config(StageName(name), stage_config, cues)
        unit_cues = cues if stage.takes_cues else None
        if unit_cues is not None:
            upstream.append("cues:" + sha256_bytes(canonical_json(unit_cues)))
        key = stage_key(name, code_version, unit_config, upstream)
        keys[name] = key
        if store.load(name, key) is not None:
            stats.cached += 1
            continue
        units.append(Unit(
            stage=name,
            key=key,
            clip_id=clip_id,
            code_version=code_version,
            config=unit_config,
            pipeline=config,
            store_root=store.root,
            inputs=inputs,
            source=sources[clip_id] if stage.reads_source else None,
            secret=secret if stage.needs_secret else None,
            cues=unit_cues,
        ))
        frames_total += stage.progress_total(_opener(store, keys))
    progress.start(name, frames_total)
    started = time.perf_counter()
    failed: set[str] = set()
    if units:
        for index, _summary, error in executor.run(execute_unit, units, lambda i, n: progress.advance(name, n)):
            unit = units[index]
            if error is None:
                stats.ran += 1
                continue
            stats.failed += 1
            failed.add(unit.clip_id)
            result.failures.append(Failure(str(sources[unit.clip_id]), name, _problem(error, sources[unit.clip_id])))
    progress.finish(name)
    stats.seconds = time.perf_counter() - started if units else 0.0
    stats.frames = frames_total
    result.stages[name] = stats
    return failed


def _run_per_run(
    stage: Stage, config: PipelineConfig, store: StageStore, result: RunResult, live: list[str], sources: dict[str, Path],
    progress: ProgressSink, parts: dict[str, dict[str, str]],
) -> list[str]:
    """Run (or reuse) a run-level stage's one unit over the live clips; return the clips still live.

    The stage's module checks every clip's input first (``check``): a clip it cannot take fails
    here, as a unit of a per-clip stage would, and the others go on. Its unit runs in this
    process (``run(unit, outputs, folder, progress)``): it is one, and reads every clip.
    """
    name = stage.name
    module = stage_module(name)
    (read,) = stage.reads
    stage_config = config.stage_config(StageName(name))
    stats = StageStats()
    outputs = {c: read.open(store.path(read.stage, result.keys[c][read.stage])) for c in live}
    problems = module.check(outputs, stage_config)
    for clip_id, problem in problems.items():
        result.failures.append(Failure(str(sources[clip_id]), name, problem))
    stats.failed = len(problems)
    ok = [c for c in live if c not in problems]
    code_version = stage_code_version(name)
    read_keys = sorted(result.keys[c][read.stage] for c in ok)
    key = stage_key(name, code_version, stage_config, read_keys)
    result.run_keys[name] = key
    for clip_id in ok:
        result.keys[clip_id][name] = key
    total = 0
    started = time.perf_counter()
    if store.load(name, key) is not None:
        stats.cached = 1
        progress.start(name, 0)
    else:
        total = sum(stage.progress_total(_opener(store, result.keys[c])) for c in ok)
        progress.start(name, total)
        unit = Unit(
            stage=name, key=key, clip_id=RUN_UNIT, code_version=code_version, config=stage_config, pipeline=config,
            store_root=store.root, inputs={},
        )
        with store.writing(
            name, key, code_version=code_version, unit=RUN_UNIT, inputs=read_keys, config=stage_config.model_dump(mode="json"),
        ) as writer:
            writer.summary = module.run(unit, {c: outputs[c] for c in ok}, writer.folder, lambda n: progress.advance(name, n)) or {}
        stats.ran = 1
        stats.seconds = time.perf_counter() - started
    progress.finish(name)
    stats.frames = total
    result.stages[name] = stats
    output = stage.output.open(store.path(name, key))
    parts[name] = {c: stage.clip_part(output, c) for c in ok}
    return ok


def _problem(error: BaseException, source: Path) -> str:
    """The failure of a unit as one line: its problem, and the file at fault when that is not
    the input itself (a steward's override or roster)."""
    if isinstance(error, InputError):
        return error.problem if Path(error.file) == source else str(error)
    if isinstance(error, AnonymizerError):
        return str(error)
    return f"{type(error).__name__}: {error}"


def _nobody_fitted(store: StageStore, result: RunResult, live: list[str], sources: dict[str, Path]) -> list[Notice]:
    """A notice for each live clip whose fit holds no track: nobody found, or nobody fittable."""
    from anonymizer.fit.stage import FitOutput

    notices = []
    for clip_id in live:
        tracks = _opener(store, result.keys[clip_id])(FitOutput).tracks()
        if tracks:
            continue
        manifest = store.load("track", result.keys[clip_id]["track"])
        tracked = int(manifest.summary.get("tracks", 0)) if manifest is not None else 0
        source = str(sources[clip_id])
        if tracked:
            text = f"no person fitted in {source}: {tracked} track(s), each too short or with too few visible keypoints"
        else:
            text = f"no person found in {source}"
        notices.append(Notice(source, text))
    return notices


def _report_duplicates(config: PipelineConfig, result: RunResult, sources: dict[str, Path], duplicates: dict[str, list[Path]]) -> None:
    """Give every input that repeats an earlier one's content the outcome of that one, named.

    Where the first failed its ingest, each repeat is probed itself: what stops a source there
    (links that loop, an empty folder) belongs to its path, not to the content both share.
    """
    from anonymizer.ingest.source import probe_source

    for clip_id, repeats in duplicates.items():
        first = str(sources[clip_id])
        failures = [f for f in result.failures if f.source == first]
        notices = [n for n in result.notices if n.source == first]
        for path in repeats:
            same = f"same content as {first}"
            if any(f.stage == StageName.INGEST.value for f in failures):
                try:
                    probe_source(path, config.ingest)
                except InputError as exc:
                    result.failures.append(Failure(str(path), StageName.INGEST.value, _problem(exc, path)))
                    continue
            result.failures.extend(Failure(str(path), f.stage, f"{f.problem} ({same})") for f in failures)
            result.notices.extend(Notice(str(path), f"{path}: {same}, processed once: {n.text}") for n in notices)
            if not failures and not notices:
                result.notices.append(Notice(str(path), f"{path}: {same}, processed once"))


def _update_private_map(private_dir: Path, store: StageStore, result: RunResult, live: list[str], fit_cues) -> None:
    from anonymizer.fit.stage import FitOutput

    subjects = {}
    for clip_id in live:
        cues = _cues_of(fit_cues, clip_id)
        tracks = _opener(store, result.keys[clip_id])(FitOutput).tracks()
        for track in tracks:
            entry = {"clip_id": clip_id, "track_id": track.track_id}
            label = cues.label_for(track.track_id) if cues is not None else None
            if label is not None:
                entry["roster_label"] = label
            subjects.setdefault(track.subject_id, []).append(entry)
    PrivateMap(private_dir).update({c: str(Path(result.clips[c]).resolve()) for c in live}, subjects)


def _clip_audits(store: StageStore, result: RunResult, live: list[str]):
    from anonymizer.audit.stage import AuditOutput

    return [_opener(store, result.keys[c])(AuditOutput).audit() for c in live]


def _write_report(result: RunResult, report: RunReport) -> RunReport:
    """Write the run's report, once the release is what it releases (else a :class:`StageError`)."""
    disagreement = release_disagreement(report, result.released)
    if disagreement:
        raise StageError("package", "release", "the release disagrees with the report: " + "; ".join(disagreement))
    write_json_atomic(result.report_path, report)
    return report
