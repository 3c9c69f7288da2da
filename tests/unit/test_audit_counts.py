"""The full audit's measurements count what they settle: every describer and judge call
:func:`planned_calls` plans, failed ones and scores skipped for a failed description included,
from the calling threads; the re-identification's kinematic cost one per track."""

from __future__ import annotations

import threading
from itertools import product

import pytest

from anonymizer.audit.action import ActionClip, measure_action_preservation, planned_calls
from anonymizer.audit.adapters import AdapterError, CallPolicy, FunctionDescriber, ReliableDescriber, ReliableJudge
from anonymizer.audit.adapters.fake import OverlapJudge
from anonymizer.audit.config import ActionConfig


def _clips(specs):
    return [ActionClip(c, f"s{c}", a, p, [c.encode() + b"-orig"], [c.encode() + b"-mesh"]) for c, a, p in specs]


class Counter:
    def __init__(self):
        self.n, self.threads, self._lock = 0, set(), threading.Lock()

    def __call__(self, n: int) -> None:
        with self._lock:
            self.n += n
            self.threads.add(threading.get_ident())


SPECS = [("c1", "wave", "P1"), ("c2", "walk", "P1"), ("c3", "wave", "P2"), ("c4", "walk", "P2"), ("c5", "jump", "P3")]


@pytest.mark.parametrize("n_clips, repeats", list(product([1, 2, 4, 5], [2, 3])))
def test_the_action_measurement_counts_every_planned_call(n_clips, repeats):
    clips = _clips(SPECS[:n_clips])
    config = ActionConfig(repeats=repeats, bootstrap_samples=100)
    counter = Counter()
    calls = []

    def describe(frames, prompt):
        calls.append(frames[0])
        return f"the figure moves {frames[0].decode().split('-')[0]}"

    describer = ReliableDescriber(FunctionDescriber(describe), CallPolicy(retries=0, max_concurrency=3))
    measure_action_preservation(clips, describer, ReliableJudge(OverlapJudge(), CallPolicy(max_concurrency=3)), config, progress=counter)
    assert counter.n == planned_calls(clips, config)
    assert len(calls) == n_clips * (repeats + 1)  # each original `repeats` times, each mesh video once; the rest are scores
    assert counter.threads - {threading.get_ident()}  # counted from the pool's threads, under the counter's lock


def test_failed_descriptions_and_the_scores_they_skip_are_counted_too():
    clips = _clips(SPECS[:4])
    config = ActionConfig(repeats=2, bootstrap_samples=100)

    def describe(frames, prompt):
        if frames[0] == b"c2-mesh":
            raise AdapterError("scripted", "refused")
        return "the figure waves"

    counter = Counter()
    result = measure_action_preservation(
        clips, ReliableDescriber(FunctionDescriber(describe), CallPolicy(retries=0)), ReliableJudge(OverlapJudge(), CallPolicy()), config,
        progress=counter,
    )  # fmt: skip
    assert result.failures and not result.complete
    assert counter.n == planned_calls(clips, config) == 4 * 3 + 4 * 2 + 4  # c2's same-child score skipped, still counted


def test_the_kinematic_cost_counts_each_track():
    from anonymizer.audit.review import kinematic_cost

    counter = Counter()
    # Tracks with no fitted frame are settled at once: counted, nothing posed (the body is never asked).
    assert kinematic_cost([(None, [], {}, None)] * 3, [None] * 3, body=None, min_confidence=0.3, progress=counter) == (None, None)
    assert counter.n == 3
