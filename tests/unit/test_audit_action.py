"""Action preservation: the four scenarios, bootstrap intervals and the normalisation."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.audit.action import (
    ActionClip,
    bootstrap_interval,
    measure_action_preservation,
    normalised_preservation,
    preservation_interval,
    sample_indices,
    scenario_pairs,
)
from anonymizer.audit.adapters import AdapterError, CallPolicy, FunctionDescriber, FunctionJudge, ReliableDescriber, ReliableJudge
from anonymizer.audit.adapters.fake import OverlapJudge
from anonymizer.audit.config import ActionConfig
from anonymizer.audit.records import Scenario


def test_normalised_preservation_of_the_papers_figures():
    assert normalised_preservation(60.0, 43.3, 75.6) == pytest.approx(0.517, abs=5e-4)
    assert normalised_preservation(50.0, 60.0, 60.0) is None


def test_bootstrap_interval_brackets_the_mean_and_narrows_with_more_scores():
    rng = np.random.default_rng(0)
    few = bootstrap_interval(rng.normal(50, 10, 10), 2000, np.random.default_rng(1))
    many = bootstrap_interval(rng.normal(50, 10, 400), 2000, np.random.default_rng(1))
    assert few.low < few.mean < few.high and many.low < many.mean < many.high
    assert many.high - many.low < (few.high - few.low) / 3
    assert bootstrap_interval([], 100, np.random.default_rng(0)) is None
    assert bootstrap_interval([70.0], 100, np.random.default_rng(0)).low == 70.0


def test_preservation_interval_holds_the_point_estimate():
    rng = np.random.default_rng(3)
    same, floor, ceiling = rng.normal(60, 5, 30), rng.normal(43.3, 5, 30), rng.normal(75.6, 5, 30)
    interval = preservation_interval(same, floor, ceiling, 2000, np.random.default_rng(0))
    assert interval.mean == pytest.approx(normalised_preservation(same.mean(), floor.mean(), ceiling.mean()))
    assert interval.low < interval.mean < interval.high
    assert 0.3 < interval.low and interval.high < 0.75


def test_sample_indices_spread_evenly():
    assert sample_indices(20, 5) == [0, 5, 10, 14, 19]
    assert sample_indices(3, 8) == [0, 1, 2]
    assert sample_indices(0, 4) == []


def _clips():
    specs = [("c1", "wave", "P1"), ("c2", "walk", "P1"), ("c3", "wave", "P2"), ("c4", "walk", "P2")]
    return [ActionClip(c, f"s{c}", a, p, [c.encode() + b"-orig"], [c.encode() + b"-mesh"]) for c, a, p in specs]


def test_scenario_pairs_follow_action_and_child():
    pairs = scenario_pairs(_clips())
    assert sorted(pairs[Scenario.FLOOR]) == [(0, 3), (1, 2)]
    assert sorted(pairs[Scenario.SAME_ACTION_OTHER_CHILD]) == [(0, 2), (1, 3)]


def _texts(frames, prompt):
    name = frames[0].decode()
    clip, kind = name.split("-")
    action = {"c1": "wave", "c2": "walk", "c3": "wave", "c4": "walk"}[clip]
    words = {"wave": "stands raises right arm waves hand side", "walk": "walks forward legs swing arms step"}[action]
    extra = " slightly stiff" if kind == "mesh" else ""
    return f"The figure {words}{extra}."


def test_four_scenarios_with_scripted_adapters():
    config = ActionConfig(repeats=2, bootstrap_samples=500)
    describer = ReliableDescriber(FunctionDescriber(_texts), CallPolicy(retries=0))
    result = measure_action_preservation(_clips(), describer, ReliableJudge(OverlapJudge(), CallPolicy()), config)
    overall = result.overall.scenarios
    assert result.complete and not result.failures
    assert overall[Scenario.CEILING].mean == 100.0  # a scripted describer repeats itself exactly
    assert overall[Scenario.SAME_ACTION_OTHER_CHILD].mean == 100.0
    assert overall[Scenario.FLOOR].mean < 20.0
    assert overall[Scenario.FLOOR].n == 2 and overall[Scenario.SAME_CHILD].n == 4 and overall[Scenario.CEILING].n == 4
    assert 0.5 < result.overall.normalised_preservation.mean < 1.0
    assert set(result.per_action) == {"wave", "walk"}
    assert np.mean(list(result.per_clip_same_child.values())) == pytest.approx(overall[Scenario.SAME_CHILD].mean)
    assert result.per_clip_same_child["c1"] == result.per_clip_same_child["c3"] == 80.0  # 8 of 10 words shared


def test_a_failed_call_is_reported_against_its_clip_and_the_result_is_incomplete():
    def describe(frames, prompt):
        if frames[0] == b"c3-mesh":
            raise AdapterError("scripted", "server down")
        return _texts(frames, prompt)

    config = ActionConfig(repeats=2, bootstrap_samples=200)
    result = measure_action_preservation(
        _clips(), ReliableDescriber(FunctionDescriber(describe), CallPolicy(retries=0)), ReliableJudge(OverlapJudge(), CallPolicy()), config
    )
    assert not result.complete
    assert [(f.clip_id, f.what) for f in result.failures] == [("c3", "describe mesh")]
    assert result.per_clip_same_child["c3"] is None and result.per_clip_same_child["c1"] is not None


def test_a_judge_that_fails_leaves_no_score_behind():
    judge = FunctionJudge(lambda a, b, p: (_ for _ in ()).throw(AdapterError("scripted", "bad answer")))
    config = ActionConfig(repeats=2, bootstrap_samples=200)
    result = measure_action_preservation(_clips(), ReliableDescriber(FunctionDescriber(_texts), CallPolicy()), ReliableJudge(judge, CallPolicy(retries=0)), config)
    assert not result.complete and result.overall.normalised_preservation is None
    assert all(v is None for v in result.per_clip_same_child.values())
