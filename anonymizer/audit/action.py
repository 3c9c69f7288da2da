"""Action preservation: the AionHMR paper's four scenarios, with bootstrap intervals.

A describer describes each labelled clip's original (``repeats`` times) and its mesh video; a
judge scores pairs of descriptions (similarity in %):

- **floor**, different action and different child: originals of two such clips;
- **same action, different child**: originals of two such clips;
- **same child**: a clip's original against its own reconstruction (the mesh video);
- **ceiling**: two descriptions of the same original (what the describer itself varies).

Normalised preservation is ``(same child - floor) / (ceiling - floor)``: 0 when the mesh video
says no more about the action than an unrelated clip, 1 when it says as much as the original
said twice. Per action, a floor pair counts for both its actions. A failed call is recorded
against its clip; the result is complete only when every description and score was obtained
and every scenario has scores.

Descriptions of originals are text derived from source pixels (clothing, hair, the room), and so
is a judge's rationale about them: their cache entries are marked private, and only the mesh
videos' descriptions may be cached beside the outputs.
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from itertools import combinations
from math import comb
from typing import Callable, Iterable, Sequence

import numpy as np

from anonymizer.audit.adapters.base import AdapterError, JpegFrame, encode_jpeg, is_stand_in
from anonymizer.audit.records import ActionPreservation, ActionScores, CallFailure, Interval, Scenario

logger = logging.getLogger(__name__)


@dataclass
class ActionClip:
    """One labelled clip: pseudonymous ids, the steward's labels (in memory only), sampled frames."""

    clip_id: str
    subject_id: str
    action: str
    person: str  # the steward's label of who the child is; never written to an output
    original_frames: list[JpegFrame] = field(repr=False)
    mesh_frames: list[JpegFrame] = field(repr=False)


def sample_indices(n_frames: int, count: int) -> list[int]:
    """``count`` frame indices spread evenly over ``n_frames`` (first and last included)."""
    if n_frames <= 0:
        return []
    count = min(count, n_frames)
    return sorted({int(round(i)) for i in np.linspace(0, n_frames - 1, count)})


def sample_frames(frames: Iterable[np.ndarray], indices: Sequence[int], max_side_px: int) -> list[JpegFrame]:
    """JPEG-encode the frames at ``indices`` of a frame stream (read once, front to back)."""
    wanted = set(indices)
    out = []
    for index, frame in enumerate(frames):
        if index in wanted:
            out.append(encode_jpeg(frame, max_side_px))
        if index >= max(indices, default=-1):
            break
    return out


def bootstrap_interval(values: Sequence[float], samples: int, rng: np.random.Generator) -> Interval | None:
    """Mean and percentile bootstrap 95 % interval of ``values`` (None when empty)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return None
    means = x[rng.integers(0, x.size, size=(samples, x.size))].mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    return Interval(mean=float(x.mean()), low=float(low), high=float(high), n=int(x.size))


def normalised_preservation(same_child: float, floor: float, ceiling: float) -> float | None:
    """``(same_child - floor) / (ceiling - floor)``; None when the ceiling is not above the floor."""
    span = ceiling - floor
    if span <= 0:
        return None
    return (same_child - floor) / span


def preservation_interval(
    same_child: Sequence[float], floor: Sequence[float], ceiling: Sequence[float], samples: int, rng: np.random.Generator
) -> Interval | None:
    """Normalised preservation of the means with a bootstrap 95 % interval (each scenario resampled on its own).

    Resamples whose ceiling mean is not above their floor mean are left out of the interval.
    """
    s, f, c = (np.asarray(v, dtype=np.float64) for v in (same_child, floor, ceiling))
    if min(s.size, f.size, c.size) == 0:
        return None
    point = normalised_preservation(float(s.mean()), float(f.mean()), float(c.mean()))
    if point is None:
        return None

    def boot(x: np.ndarray) -> np.ndarray:
        return x[rng.integers(0, x.size, size=(samples, x.size))].mean(axis=1)

    bs, bf, bc = boot(s), boot(f), boot(c)
    span = bc - bf
    ok = span > 0
    ratios = (bs[ok] - bf[ok]) / span[ok]
    if ratios.size == 0:
        return None
    low, high = np.percentile(ratios, [2.5, 97.5])
    return Interval(mean=float(point), low=float(low), high=float(high), n=int(s.size))


def scenario_pairs(clips: Sequence[ActionClip]) -> dict[Scenario, list[tuple[int, int]]]:
    """Index pairs of clips for the two between-clip scenarios (originals compared)."""
    pairs: dict[Scenario, list[tuple[int, int]]] = {Scenario.FLOOR: [], Scenario.SAME_ACTION_OTHER_CHILD: []}
    for i, j in combinations(range(len(clips)), 2):
        a, b = clips[i], clips[j]
        if a.person == b.person:
            continue
        pairs[Scenario.FLOOR if a.action != b.action else Scenario.SAME_ACTION_OTHER_CHILD].append((i, j))
    return pairs


def planned_calls(clips: Sequence[ActionClip], config) -> int:
    """The describer and judge calls :func:`measure_action_preservation` settles for ``clips``
    (``config``: ActionConfig): each original ``repeats`` times and each mesh video described,
    then per clip its same-child pair and its ceiling pairs, and every between-clip pair judged."""
    n = len(clips)
    between = sum(len(pairs) for pairs in scenario_pairs(clips).values())
    return n * (config.repeats + 1) + n * (1 + comb(config.repeats, 2)) + between


def _scores(
    by_scenario: dict[Scenario, list[float]], samples: int, rng: np.random.Generator
) -> ActionScores:
    scenarios = {s: bootstrap_interval(by_scenario.get(s, []), samples, rng) for s in Scenario}
    norm = preservation_interval(
        by_scenario.get(Scenario.SAME_CHILD, []),
        by_scenario.get(Scenario.FLOOR, []),
        by_scenario.get(Scenario.CEILING, []),
        samples,
        rng,
    )
    return ActionScores(scenarios=scenarios, normalised_preservation=norm)


def _concurrency(adapter) -> int:
    """Threads worth running against an adapter: its call policy's limit (1 for a bare adapter)."""
    policy = getattr(adapter, "policy", None)
    return max(1, policy.max_concurrency) if policy is not None else 1


def measure_action_preservation(
    clips: Sequence[ActionClip], describer, judge, config, progress: Callable[[int], None] | None = None
) -> ActionPreservation:
    """Describe every clip, score the four scenarios, and summarise them overall and per action.

    Args:
        clips: labelled clips with sampled frames.
        describer: a :class:`~anonymizer.audit.adapters.calls.ReliableDescriber`.
        judge: a :class:`~anonymizer.audit.adapters.calls.ReliableJudge`.
        config: :class:`~anonymizer.audit.config.ActionConfig`.
        progress: called with 1 (from the calling threads) as each of the
            :func:`planned_calls` is settled: answered (or cached), failed, or a score skipped
            because a description it needed failed.
    """
    failures: list[CallFailure] = []
    workers = _concurrency(describer)
    count = progress or (lambda n: None)

    def describe(task):
        index, kind, repeat = task
        clip = clips[index]
        frames = clip.original_frames if kind == "original" else clip.mesh_frames
        try:
            # Only a mesh video shows no source pixel: what is said of an original stays private.
            return task, describer.describe(frames, config.describer_prompt, repeat=repeat, private=kind == "original")
        except AdapterError as exc:
            failures.append(CallFailure(clip_id=clip.clip_id, what=f"describe {kind}" + (f" (repeat {repeat})" if repeat else ""), problem=exc.problem))
            logger.warning("clip %s: describing the %s failed: %s", clip.clip_id, kind, exc)
            return task, None

    tasks = [(i, "original", r) for i in range(len(clips)) for r in range(config.repeats)]
    tasks += [(i, "mesh", 0) for i in range(len(clips))]
    def counted(call):
        def run(item):
            settled = call(item)  # an AdapterError is settled inside; anything else ends the measurement
            count(1)
            return settled

        return run

    with ThreadPoolExecutor(max_workers=workers) as pool:
        described = dict(pool.map(counted(describe), tasks))

    def text(index: int, kind: str, repeat: int = 0) -> str | None:
        return described.get((index, kind, repeat))

    jobs: list[tuple[Scenario, int, int | None, str | None, str | None]] = []
    for i in range(len(clips)):
        jobs.append((Scenario.SAME_CHILD, i, None, text(i, "original"), text(i, "mesh")))
        for r, q in combinations(range(config.repeats), 2):
            jobs.append((Scenario.CEILING, i, None, text(i, "original", r), text(i, "original", q)))
    for scenario, pairs in scenario_pairs(clips).items():
        for i, j in pairs:
            jobs.append((scenario, i, j, text(i, "original"), text(j, "original")))

    judge_workers = _concurrency(judge)

    def score(job):
        scenario, i, j, first, second = job
        if first is None or second is None:
            return job, None  # the description's failure is already recorded
        try:
            # Every pair holds an original's description, and a rationale may repeat it.
            return job, judge.judge(first, second, config.judge_prompt, private=True).similarity_pct
        except AdapterError as exc:
            where = clips[i].clip_id
            failures.append(CallFailure(clip_id=where, what=f"judge {scenario.value}", problem=exc.problem))
            logger.warning("clip %s: judging %s failed: %s", where, scenario.value, exc)
            return job, None

    with ThreadPoolExecutor(max_workers=judge_workers) as pool:
        scored = list(pool.map(counted(score), jobs))

    overall: dict[Scenario, list[float]] = {s: [] for s in Scenario}
    per_action: dict[str, dict[Scenario, list[float]]] = {c.action: {s: [] for s in Scenario} for c in clips}
    same_child: dict[str, float | None] = {c.clip_id: None for c in clips}
    missing_scores = 0
    for (scenario, i, j, _, _), value in scored:
        if value is None:
            missing_scores += 1
            continue
        overall[scenario].append(value)
        actions = {clips[i].action} | ({clips[j].action} if j is not None else set())
        for action in actions:
            per_action[action][scenario].append(value)
        if scenario is Scenario.SAME_CHILD:
            same_child[clips[i].clip_id] = value

    rng = np.random.default_rng(config.seed)
    overall_scores = _scores(overall, config.bootstrap_samples, rng)
    complete = (
        not failures
        and missing_scores == 0
        and all(overall[s] for s in Scenario)
        and overall_scores.normalised_preservation is not None
    )
    return ActionPreservation(
        describer=f"{describer.name}/{describer.model}",
        judge=f"{judge.name}/{judge.model}",
        stand_ins=[f"{a.name}/{a.model}" for a in (describer, judge) if is_stand_in(a)],
        clips=len(clips),
        overall=overall_scores,
        per_action={a: _scores(v, config.bootstrap_samples, rng) for a, v in sorted(per_action.items())},
        per_clip_same_child=same_child,
        failures=sorted(failures, key=lambda f: (f.clip_id, f.what)),
        complete=complete,
    )
