"""The Ray executor's contract on a one-node Ray started by the test, and the [executor] config."""

from __future__ import annotations

import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import pytest

from anonymizer.core.errors import ConfigError
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig, StageName, StageResources, load_pipeline

REPO = Path(__file__).resolve().parents[2]


def test_a_ray_executor_section_reads_from_toml(tmp_path):
    path = tmp_path / "pipeline.toml"
    path.write_text(
        '[executor]\nkind = "ray"\naddress = "auto"\nthreads_per_worker = 4\n'
        "[executor.resources.fit]\nnum_gpus = 0.5\nmemory_mb = 6000\ncustom = { a100 = 1 }\n"
        "[executor.resources.keypoints]\nnum_cpus = 1\n"
        '[fit]\ndevice = "cuda"\n'
    )
    config = load_pipeline(path)
    executor = config.executor
    assert executor.kind == "ray" and executor.address == "auto"
    assert executor.resources_for(StageName.FIT, config.fit.device) == {
        "num_cpus": 4.0,
        "num_gpus": 0.5,
        "resources": {"a100": 1.0},
        "memory": 6000 * 1024 * 1024,
    }
    assert executor.resources_for(StageName.RENDER, "cuda") == {"num_cpus": 4.0, "num_gpus": 1.0}
    assert executor.resources_for(StageName.KEYPOINTS, "cuda") == {"num_cpus": 1.0, "num_gpus": 0.0}
    assert executor.resources_for(StageName.RENDER, "cpu")["num_gpus"] == 0.0


def test_a_misspelt_stage_or_resource_is_one_line_naming_the_file(tmp_path):
    path = tmp_path / "pipeline.toml"
    path.write_text('[executor]\nkind = "ray"\n[executor.resources.fitt]\nnum_gpus = 1\n')
    with pytest.raises(ConfigError) as caught:
        load_pipeline(path)
    assert str(path) in str(caught.value) and "fitt" in str(caught.value)
    with pytest.raises(ValueError):
        StageResources(gpus=1)


def test_the_shipped_pipelines_still_load():
    for path in sorted((REPO / "pipelines").glob("*.toml")):
        assert load_pipeline(path).executor.kind in ("inline", "process", "ray")


ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e . installs it)")
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import tests/

from anonymizer.pipeline.ray_executor import CodeMismatch, RayExecutor, StoreNotShared, unit_resources  # noqa: E402
from anonymizer.pipeline.units import stage_code_version  # noqa: E402
from ray_processes import descendants, restore_environment, started_since, still_running  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    if not Path("/proc/self/stat").is_file():
        pytest.skip("reads processes from /proc")
    # Short (Ray's socket paths must fit 107 bytes), under .ci/run's folder when it set one.
    temp = tempfile.mkdtemp(prefix="ray", dir=os.environ.get("RAY_TMPDIR") or "/tmp")
    saved = {name: os.environ.get(name) for name in ("RAY_TMPDIR", "ANONYMIZER_CACHE_DIR")}
    before = descendants(os.getpid())  # what earlier tests left is not this fixture's
    os.environ["RAY_TMPDIR"] = temp
    os.environ["ANONYMIZER_CACHE_DIR"] = str(Path(temp) / "cache")  # the workers' caches, as tests/conftest.py does
    executor = RayExecutor(
        init_options={"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024}
    )
    executor._connect()
    try:
        yield executor
    finally:
        seen = started_since(before, os.getpid())
        executor.close()
        restore_environment(saved)
        left = still_running(seen)
        shutil.rmtree(temp, ignore_errors=True)
        assert not left, f"Ray processes left behind: {sorted(left)}"


def _worker_state(unit, progress):
    from anonymizer.body import growth

    growth.height_for_age(60.0)
    progress(2)
    return os.getpid(), growth._table.cache_info().misses


def test_one_worker_serves_every_unit_and_keeps_what_it_loaded(local_ray):
    # The node has one CPU and each unit asks for one: the units run one after the other, in
    # the same worker process, and the table cached by the first is a hit for the others.
    seen = []
    progress = []
    for index, result, error in local_ray.run(_worker_state, [0, 1, 2], lambda i, n: progress.append((i, n))):
        assert error is None
        seen.append(result)
    assert len({pid for pid, _ in seen}) == 1
    assert {misses for _, misses in seen} == {1}
    assert sorted(progress) == [(0, 2), (1, 2), (2, 2)]


def _counts(unit, progress):
    for _ in range(5):
        progress(1)
    return unit


def test_a_units_progress_reaches_the_driver_before_its_outcome(local_ray):
    events = []
    for index, _, error in local_ray.run(_counts, ["a", "b"], lambda i, n: events.append(("progress", i, n))):
        assert error is None
        events.append(("done", index))
    for index in (0, 1):
        done_at = events.index(("done", index))
        assert sum(e[2] for e in events[:done_at] if e[0] == "progress" and e[1] == index) == 5


def _logging_unit(unit, progress):
    log = logging.getLogger("anonymizer.fit.stage")
    log.debug("unit %s: a debug line", unit)
    log.info("unit %s: fitted", unit)
    progress(1)
    return unit


def test_a_units_log_records_reach_the_driver_at_its_level(local_ray, caplog):
    # A Ray worker's stderr is the run's native-output log: its records travel the progress box.
    caplog.set_level(logging.INFO, logger="anonymizer")
    for _, _, error in local_ray.run(_logging_unit, ["a", "b"], lambda i, n: None):
        assert error is None
    lines = sorted(r.getMessage() for r in caplog.records if r.name == "anonymizer.fit.stage")
    assert lines == ["unit a: fitted", "unit b: fitted"]


def _touch(unit, progress):
    return "ran"


def test_a_node_that_does_not_see_the_output_folder_fails_the_unit_and_says_so(local_ray, tmp_path):
    # A unit whose store is not on this node would otherwise create it on the node's own disk.
    unit = SimpleNamespace(stage="fit", store_root=tmp_path / "not-mounted" / "work", source=None)
    ((_, result, error),) = local_ray.run(_touch, [unit], lambda i, n: None)
    assert result is None and isinstance(error, StoreNotShared)
    assert str(tmp_path / "not-mounted") in str(error) and "every Ray node mounts" in str(error)
    (tmp_path / "out" / "work").mkdir(parents=True)
    seen = SimpleNamespace(stage="fit", store_root=tmp_path / "out" / "work", source=tmp_path / "gone.mp4")
    ((_, _, error),) = local_ray.run(_touch, [seen], lambda i, n: None)
    assert isinstance(error, StoreNotShared) and "the input" in str(error)


def test_a_node_with_other_code_than_the_driver_refuses_the_unit(local_ray):
    # A unit's key names the driver's code version; a node with other code would seal its
    # outputs under a key that does not describe them.
    driver_version = stage_code_version("track")
    units = [SimpleNamespace(stage="track", code_version=v, store_root=None, source=None) for v in (driver_version, "0.0.9/other")]
    outcomes = dict((i, (r, e)) for i, r, e in local_ray.run(_touch, units, lambda i, n: None))
    assert outcomes[0] == ("ran", None)
    error = outcomes[1][1]
    assert isinstance(error, CodeMismatch) and "0.0.9/other" in str(error) and "same version of the project on every node" in str(error)


def test_pipeline_units_ask_for_what_their_stage_declares():
    config = PipelineConfig(executor=ExecutorConfig(kind="ray", threads_per_worker=3))
    cuda = config.model_copy(update={"fit": config.fit.model_copy(update={"device": "cuda:1"})})
    assert unit_resources(SimpleNamespace(stage="fit", pipeline=config)) == {"num_cpus": 3.0, "num_gpus": 0.0}
    assert unit_resources(SimpleNamespace(stage="fit", pipeline=cuda))["num_gpus"] == 1.0
    assert unit_resources(SimpleNamespace(stage="audit", pipeline=cuda))["num_gpus"] == 0.0
