"""The runner: every stage, in order, over every input, each unit keyed, cached and resumable.

For each clip, stage N's key hashes stage N's name, code version and config with the key of
stage N-1 (the clip's pseudonym for ingest). A unit whose key already has a complete output is
skipped, so a rerun does no work, a changed config reruns that stage and the ones after it, and a
killed run resumes where it stopped. A failing input is reported and skipped by later stages;
the other inputs still finish. An input in which nobody is found is no failure: it is reported as
a :class:`Notice`. Inputs of the same content are processed once, and each is reported. One run at
a time holds an output folder (:mod:`anonymizer.pipeline.lock`).

Between the fit and the render, one run-level step fixes the shape every track is released with
(:mod:`anonymizer.audit.mitigation`): ``work/shapes/<key>/`` hashes ``[audit.reid]`` and every
fit key. The render and package units read it (``inputs["shapes"]``), and their keys also hash
a digest of their clip's released shapes, so a changed mitigation re-renders and re-packages
while the fit is reused.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol, Sequence

from anonymizer.audit import mitigation
from anonymizer.audit.config import Mitigation
from anonymizer.audit.privacy import SensitiveToken, scan_outputs, sensitive_tokens
from anonymizer.audit.records import ReleasedShapes, RunReport
from anonymizer.core.artifacts import StageStore, write_json_atomic
from anonymizer.core.errors import AnonymizerError, InputError, StageError
from anonymizer.core.hashing import canonical_json, sha256_bytes, sha256_file, stage_key
from anonymizer.core.pseudonym import PrivateMap, clip_pseudonym, ensure_outside
from anonymizer.pipeline.config import STAGE_ORDER, PipelineConfig, StageName
from anonymizer.package.assemble import assemble_release
from anonymizer.package.signing import release_signing_key
from anonymizer.pipeline.executor import Executor, InlineExecutor, ProcessExecutor
from anonymizer.pipeline.lock import output_lock
from anonymizer.pipeline.units import UnitSpec, execute_unit, stage_code_version

if TYPE_CHECKING:
    from anonymizer.fit.stage import FitCues

logger = logging.getLogger(__name__)

WORK_DIR = "work"
RELEASE_DIR = "release"
REPORT_DIR = "report"
REPORT_FILE = "audit.json"
# Stages whose unit reads the source itself (the audit compares every rendered frame with its
# source frame to prove no pixel leaked); the others read only stage outputs.
_READS_SOURCE = {StageName.INGEST, StageName.KEYPOINTS, StageName.AUDIT}
# Stages whose progress counts frames; the others count units.
_FRAME_STAGES = {StageName.KEYPOINTS, StageName.TRACK, StageName.RENDER, StageName.AUDIT}
# Stages that pose the released shapes (anonymizer.audit.mitigation) rather than the fitted ones.
_RELEASES_SHAPES = {StageName.RENDER, StageName.PACKAGE}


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
    shapes_key: str | None = None  # the run-level released-shapes output (work/shapes/<key>)
    failures: list[Failure] = field(default_factory=list)
    notices: list[Notice] = field(default_factory=list)
    report: RunReport | None = None

    @property
    def ok(self) -> bool:
        return not self.failures and self.report is not None and self.report.passed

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
    content joins the fit's key, so an edited roster or override refits.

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
    previous: dict[str, str] = {c: c for c in live}

    shapes: ReleasedShapes | None = None
    for stage in STAGE_ORDER:
        if stage == StageName.RENDER:
            shapes, live = _release_shapes(config, store, result, live, sources)
        code_version = stage_code_version(stage.value)
        stage_config = config.stage_config(stage)
        stats = StageStats()
        specs: list[UnitSpec] = []
        frames_total = 0
        for clip_id in live:
            inputs_for = {s.value: result.keys[clip_id][s.value] for s in STAGE_ORDER[: STAGE_ORDER.index(stage)]} if stage != StageName.INGEST else {}
            upstream = [previous[clip_id]]
            extras = {}
            if stage in _RELEASES_SHAPES:
                assert shapes is not None and result.shapes_key is not None
                inputs_for[mitigation.STAGE] = result.shapes_key
                upstream.append("shapes:" + mitigation.clip_shapes_digest(shapes, clip_id))
            if stage == StageName.FIT:
                cues = fit_cues.get(clip_id) if isinstance(fit_cues, dict) else (fit_cues(clip_id) if callable(fit_cues) else fit_cues)
                if cues is not None:
                    extras["fit_cues"] = cues
                    upstream.append("cues:" + sha256_bytes(canonical_json(cues)))
            key = stage_key(stage.value, code_version, stage_config, upstream)
            result.keys.setdefault(clip_id, {})[stage.value] = key
            if store.load(stage.value, key) is not None:
                stats.cached += 1
                continue
            spec = UnitSpec(
                stage=stage.value,
                key=key,
                clip_id=clip_id,
                code_version=code_version,
                config=stage_config,
                pipeline=config,
                store_root=store.root,
                inputs=inputs_for,
                source=sources[clip_id] if stage in _READS_SOURCE else None,
                secret=secret if stage == StageName.FIT else None,
                extras=extras,
            )
            specs.append(spec)
            if stage in _FRAME_STAGES:
                from anonymizer.ingest.stage import load_clip

                frames_total += load_clip(store.path("ingest", result.keys[clip_id]["ingest"])).n_frames
            else:
                frames_total += 1
        progress.start(stage.value, frames_total)
        started = time.perf_counter()
        failed: set[str] = set()
        if specs:
            for index, _summary, error in executor.run(execute_unit, specs, lambda i, n: progress.advance(stage.value, n)):
                spec = specs[index]
                if error is None:
                    stats.ran += 1
                    continue
                stats.failed += 1
                failed.add(spec.clip_id)
                result.failures.append(Failure(str(sources[spec.clip_id]), stage.value, _problem(error, sources[spec.clip_id])))
        progress.finish(stage.value)
        stats.seconds = time.perf_counter() - started if specs else 0.0
        stats.frames = frames_total
        result.stages[stage.value] = stats
        live = [c for c in live if c not in failed]
        previous = {c: result.keys[c][stage.value] for c in live}
        if stage == StageName.FIT:
            result.notices.extend(_nobody_fitted(store, result, live, sources))

    _report_duplicates(config, result, sources, duplicates)
    _update_private_map(private_dir, store, result, live, fit_cues)
    assemble_release(config, store, {c: result.keys[c] for c in live}, result.release_dir, release_signing_key(secret))
    tokens = [t for c in result.clips for t in sensitive_tokens(sources[c], config.ingest)]
    result.report = _write_report(config, store, result, live, tokens, secret)
    return result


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
    from anonymizer.fit.stage import load_fit

    notices = []
    for clip_id in live:
        _, tracks, _ = load_fit(store.path("fit", result.keys[clip_id]["fit"]))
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


def _release_shapes(
    config: PipelineConfig, store: StageStore, result: RunResult, live: list[str], sources: dict[str, Path]
) -> tuple[ReleasedShapes, list[str]]:
    """Compute (or reuse) the released shape of every fitted track of the live clips.

    A clip whose tracks have no generalisation under the mitigation fails here, as a unit
    would; the others go on. Returns the shapes and the clips still live.
    """
    from anonymizer.fit.stage import load_fit

    reid = config.audit.reid
    tracks_of = {}
    for clip_id in live:
        _, tracks, _ = load_fit(store.path("fit", result.keys[clip_id]["fit"]))
        try:
            mitigation.check_generalisable(clip_id, tracks, reid)
        except StageError as exc:
            result.failures.append(Failure(str(sources[clip_id]), mitigation.STAGE, exc.problem))
            continue
        tracks_of[clip_id] = sorted(tracks, key=lambda t: t.track_id)
    ok = [c for c in live if c in tracks_of]
    fit_keys = sorted(result.keys[c]["fit"] for c in ok)
    key = mitigation.shapes_key(reid, fit_keys)
    result.shapes_key = key
    if store.load(mitigation.STAGE, key) is None:
        # Sorted by clip id: k-anonymous clusters do not depend on the order inputs were given in.
        pairs = [(c, t) for c in sorted(ok) for t in tracks_of[c]]
        body = None
        if reid.mitigation is not Mitigation.NONE and pairs:
            body = mitigation.height_body(config.fit)  # the fit's body model: heights solved once, exactly
        released = ReleasedShapes(mitigation=reid, fit_keys=fit_keys, shapes=mitigation.compute_released_shapes(pairs, reid, body))
        mitigation.write_released_shapes(store, key, released)
        logger.info("released shapes (%s): %d tracks", reid.mitigation.value, len(released.shapes))
    return mitigation.load_released_shapes(store.path(mitigation.STAGE, key)), ok


def _update_private_map(private_dir: Path, store: StageStore, result: RunResult, live: list[str], fit_cues) -> None:
    from anonymizer.fit.stage import load_fit

    subjects = {}
    for clip_id in live:
        cues = fit_cues.get(clip_id) if isinstance(fit_cues, dict) else (fit_cues(clip_id) if callable(fit_cues) else fit_cues)
        _, tracks, _ = load_fit(store.path("fit", result.keys[clip_id]["fit"]))
        for track in tracks:
            entry = {"clip_id": clip_id, "track_id": track.track_id}
            label = cues.label_for(track.track_id) if cues is not None else None
            if label is not None:
                entry["roster_label"] = label
            subjects.setdefault(track.subject_id, []).append(entry)
    PrivateMap(private_dir).update({c: str(Path(result.clips[c]).resolve()) for c in live}, subjects)


def _write_report(
    config: PipelineConfig, store: StageStore, result: RunResult, live: list[str], tokens: list[SensitiveToken], secret: bytes
) -> RunReport:
    from anonymizer.audit.report import build_run_report
    from anonymizer.audit.stage import load_audit

    clip_audits = [load_audit(store.path("audit", result.keys[c]["audit"])) for c in live]
    report_dir = result.out_dir / REPORT_DIR
    report_dir.mkdir(parents=True, exist_ok=True)
    # Scan before the report exists; the report holds no token, only where findings were.
    privacy = scan_outputs(result.out_dir, tokens, secret)
    report = build_run_report(config, clip_audits, len(result.failures), privacy)
    write_json_atomic(result.report_path, report)
    return report
