"""Pipeline configs: one typed model; every problem reported with its path."""

from __future__ import annotations

import pytest

from anonymizer.core.errors import ConfigError
from anonymizer.pipeline.config import PipelineConfig, load_pipeline
from anonymizer.pipeline.executor import InlineExecutor, ProcessExecutor


def test_every_problem_is_reported_with_its_path(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[fit]\nstage1_iterations = -1\ncolour = "red"\n[render]\ncrf = 99\n')
    with pytest.raises(ConfigError) as info:
        load_pipeline(bad)
    message = str(info.value)
    assert str(bad) in message
    assert "fit.stage1_iterations" in message and "fit.colour" in message and "render.crf" in message


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_pipeline(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[fit\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_pipeline(broken)


def test_configs_are_frozen():
    config = PipelineConfig()
    with pytest.raises(Exception):
        config.fit.device = "cuda"  # type: ignore[misc]


def _square(x, progress):
    progress(1)
    if x == 3:
        raise ValueError("three")
    return x * x


@pytest.mark.parametrize("executor", [InlineExecutor(), ProcessExecutor(workers=2, threads_per_worker=1)])
def test_executors_run_units_report_progress_and_errors(executor):
    seen = []
    results = {i: (r, e) for i, r, e in executor.run(_square, [1, 2, 3, 4], lambda i, n: seen.append((i, n)))}
    assert {i: r for i, (r, e) in results.items() if e is None} == {0: 1, 1: 4, 3: 16}
    assert isinstance(results[2][1], ValueError)
    assert sorted(seen) == [(0, 1), (1, 1), (2, 1), (3, 1)]


def _die_on_two(x, progress):
    import os

    if x == 2:
        os._exit(3)  # a worker killed by a native crash
    return x * 10


def test_a_dying_worker_fails_only_its_own_unit():
    from anonymizer.pipeline.executor import WorkerDied

    results = {i: (r, e) for i, r, e in ProcessExecutor(workers=2, threads_per_worker=1).run(_die_on_two, [1, 2, 3, 4], lambda i, n: None)}
    assert sorted(results) == [0, 1, 2, 3]
    assert isinstance(results[1][1], WorkerDied)
    assert {i: r for i, (r, e) in results.items() if e is None} == {0: 10, 2: 30, 3: 40}
