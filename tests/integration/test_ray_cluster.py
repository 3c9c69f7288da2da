"""The pipeline on a real two-node Ray cluster on this machine, a node killed mid-run.

The cluster is Ray's own ``ray.cluster_utils.Cluster``: a head node and a worker node, each a
raylet of its own with one CPU (this machine has two), sharing this machine's filesystem as a
real cluster shares a network volume. Every Ray process the module starts is recorded while it
lives and checked gone after the cluster is shut down.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e . installs it)")
from ray.cluster_utils import Cluster  # noqa: E402

from anonymizer.audit.config import AuditConfig, GateConfig, SwitchableGate  # noqa: E402
from anonymizer.core.errors import InputError  # noqa: E402
from anonymizer.package.config import PackageConfig  # noqa: E402
from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig, StageName  # noqa: E402
from anonymizer.pipeline.executor import WorkerDied  # noqa: E402
from anonymizer.pipeline.ray_executor import RayExecutor  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from ray_processes import descendants, restore_environment, still_running  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads processes from /proc")]

SECRET = b"ray-cluster-test-secret-0123456789"
_NODE = {"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024}
# The head runs no dashboard: nothing here reads it, and its Python processes outlived the
# cluster's shutdown on a loaded machine (the full suite found one alive a minute later).
_HEAD = dict(_NODE, include_dashboard=False)
_KILL_WAIT_S = 600.0

# Tests' unit functions travel by value: the cluster's workers cannot import this test module.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _title(pid: int, words: int = 1) -> str:
    """A process's title (``ray::IDLE``, ``ray::fit:0``, a program path and, with ``words``, its
    first arguments), empty when it is gone."""
    try:
        return " ".join(a.decode(errors="replace") for a in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[:words])
    except OSError:
        return ""


def _raylet_children(node) -> list[str]:
    """Process titles of the worker processes of one node (``ray::IDLE``, ``ray::fit:0``)."""
    (raylet,) = node.all_processes["raylet"]
    return [title for pid in descendants(raylet.process.pid) if (title := _title(pid))]


@pytest.fixture(scope="module")
def cluster():
    # Short (Ray's socket paths must fit 107 bytes), under .ci/run's folder when it set one.
    temp = tempfile.mkdtemp(prefix="ray", dir=os.environ.get("RAY_TMPDIR") or "/tmp")
    saved = {name: os.environ.get(name) for name in ("RAY_TMPDIR", "ANONYMIZER_CACHE_DIR", "HF_HUB_OFFLINE")}
    os.environ["RAY_TMPDIR"] = temp  # Ray's session files and its address file stay out of /tmp/ray
    # The nodes' workers keep the environment the cluster starts with, not a test's: their caches
    # go to the temporary folder too (tests/conftest.py does this for the driver).
    os.environ["ANONYMIZER_CACHE_DIR"] = str(Path(temp) / "cache")
    os.environ["HF_HUB_OFFLINE"] = "1"
    seen: dict[int, str] = {}
    before = descendants(os.getpid())  # what earlier tests left is not this cluster's
    made = Cluster(initialize_head=True, head_node_args=dict(_HEAD))
    made.add_node(**_NODE)
    made.wait_for_nodes()
    ray.init(address=made.address, logging_level="WARNING", configure_logging=False)
    try:
        yield made, seen
    finally:
        seen.update(descendants(os.getpid()))
        ray.shutdown()
        made.shutdown()
        restore_environment(saved)
        # Only what this cluster started: a process the test process had before it (the resource
        # tracker an earlier test's process pool left beside pytest, which carries .ci/run's
        # RAY_TMPDIR as every child does) is not the cluster's.
        left = still_running({pid: started for pid, started in seen.items() if before.get(pid) != started}, wait_s=60.0)
        titles = {pid: _title(pid, words=3)[:300] for pid in sorted(left)}
        shutil.rmtree(temp, ignore_errors=True)
        assert not left, f"Ray processes left behind: {titles}"


def _worker_node(made):
    (node,) = made.worker_nodes
    return node


def _replace_worker(made, seen) -> None:
    """Kill the worker node without a goodbye (as a crash or a pulled cable would) and add a new one.

    A crashed machine takes all its processes down; Ray's remove_node kills the raylet only, and
    a worker busy in a fit would compute on, orphaned, for minutes (the suite found one alive at
    its end). So the node's workers die with it: the raylet is stopped first, so that it cannot
    start a worker between the count and the kill, then everything under it is killed."""
    seen.update(descendants(os.getpid()))
    node = _worker_node(made)
    (raylet,) = node.all_processes["raylet"]
    os.kill(raylet.process.pid, signal.SIGSTOP)
    while doomed := descendants(raylet.process.pid):
        seen.update(doomed)
        for pid in doomed:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                continue
        time.sleep(0.1)  # killed children turn zombie (not counted) or are reaped
    made.remove_node(node, allow_graceful=False)
    made.add_node(**_NODE)
    made.wait_for_nodes()


# --- fake units: the executor's contract, without the pipeline's cost ---------------------------


def _where(unit, progress):
    for _ in range(3):
        progress(1)
    if unit == "bad":
        raise InputError("/videos/clip-3.mp4", "not a video")
    return ray.get_runtime_context().get_node_id()


def _slow_where(unit, progress):
    progress(1)
    time.sleep(unit)
    progress(1)
    return ray.get_runtime_context().get_node_id()


def test_units_report_progress_and_their_own_errors_from_both_nodes(cluster):
    made, _ = cluster
    progress: dict[int, int] = {}
    units = [0, 1, "bad", 3, 4, 5]
    outcomes = {}
    for index, result, error in RayExecutor(made.address).run(_where, units, lambda i, n: progress.__setitem__(i, progress.get(i, 0) + n)):
        outcomes[index] = (result, error)
    assert sorted(outcomes) == list(range(len(units)))
    error = outcomes[2][1]
    assert isinstance(error, InputError) and str(error) == "/videos/clip-3.mp4: not a video"
    assert all(outcomes[i][1] is None for i in (0, 1, 3, 4, 5))
    assert progress == {i: 3 for i in range(len(units))}  # every count arrived, none twice


def test_a_gpu_stage_runs_on_the_gpu_node_and_the_others_anywhere(cluster):
    made, seen = cluster
    # The worker node offers a (declared) GPU: Ray schedules on what nodes declare, so a
    # CPU-only machine can check placement. The fit and the render ask for it when device is cuda.
    seen.update(descendants(os.getpid()))
    made.remove_node(_worker_node(made))
    gpu_node = made.add_node(num_gpus=1, **_NODE)
    made.wait_for_nodes()
    executor_config = ExecutorConfig(kind="ray", threads_per_worker=1)
    asks = {stage: executor_config.resources_for(stage, "cuda") for stage in StageName}
    assert {s for s, a in asks.items() if a["num_gpus"] > 0} == {StageName.FIT, StageName.RENDER}
    units = [StageName.FIT, StageName.RENDER, StageName.FIT, StageName.INGEST]
    executor = RayExecutor(made.address, lambda stage: asks[stage])
    outcomes = list(executor.run(_where, units, lambda i, n: None))
    assert [e for _, _, e in outcomes] == [None] * len(units)
    nodes = {i: r for i, r, _ in outcomes}
    assert {nodes[0], nodes[1], nodes[2]} == {gpu_node.node_id}
    # On CPU the same stages ask for no GPU, and a unit no node can hold fails at once, named.
    assert executor_config.resources_for(StageName.FIT, "cpu")["num_gpus"] == 0
    ((_, _, error),) = RayExecutor(made.address, lambda u: {"num_cpus": 1, "num_gpus": 4}).run(_where, [0], lambda i, n: None)
    assert "no node offers CPU 1, GPU 4" in str(error)


def test_a_unit_on_a_killed_node_runs_again_on_the_node_left_or_fails_named(cluster):
    made, seen = cluster
    for retries in (3, 0):
        results: list = []
        executor = RayExecutor(made.address, lambda u: {"num_cpus": 1}, max_retries=retries)
        worker = _worker_node(made)
        run = threading.Thread(target=lambda: results.extend(executor.run(_slow_where, [20.0, 20.0], lambda i, n: None)))
        run.start()
        deadline = time.monotonic() + _KILL_WAIT_S
        while not any(t.startswith("ray::unit:") for t in _raylet_children(worker)):
            assert time.monotonic() < deadline, "no unit started on the worker node"
            time.sleep(0.2)
        _replace_worker(made, seen)
        run.join(timeout=_KILL_WAIT_S)
        assert not run.is_alive()
        errors = [e for _, _, e in results]
        if retries:
            assert errors == [None, None], errors  # the lost unit ran again, on the head or the new node
        else:
            assert sum(isinstance(e, WorkerDied) for e in errors) == 1, errors
            (died,) = [e for e in errors if e is not None]
            assert "died" in str(died) and "a rerun resumes it" in str(died)


# --- the pipeline -----------------------------------------------------------------------------


def _release_digests(out: Path) -> dict[str, str]:
    release = out / "release"
    return {p.relative_to(release).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(release.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    from anonymizer.demo.job import write_demo_roster
    from anonymizer.demo.synth import SynthSpec, synthesize_clip

    root = tmp_path_factory.mktemp("ray-batch")
    private = root / "private"
    private.mkdir()
    sources = []
    # Four tiny clips (10 frames of 320 x 240) of a waving child, each its own content (another
    # seed draws other clothes and room), so each is its own unit.
    for seed in range(4):
        spec = SynthSpec(action="wave", seconds=0.4, fps=25, width=320, height=240, seed=seed)
        source = private / f"clip-{seed}.mp4"
        synthesize_clip(spec, source, private / f"truth-{seed}.json")
        sources.append(source)
        # One roster (the same consented child) and an override per clip; the last call reads them all.
        cues = write_demo_roster(private, source, SECRET, spec)
    return root, private, sources, cues


def _config(executor: ExecutorConfig) -> PipelineConfig:
    # No model describes the clips here, and the four are one child: the two gates that need
    # more are off, with their reasons, so the release holds what the cluster computed. USD is
    # left out to keep the run short.
    gates = GateConfig(switched_off={
        SwitchableGate.ACTION_PRESERVATION: "no model describes the clips in this test",
        SwitchableGate.REIDENTIFICATION: "one child in every clip: nobody to tell apart",
    })
    return PipelineConfig(executor=executor, audit=AuditConfig(gates=gates), package=PackageConfig(usd=False))


def _run(config, batch, out):
    import torch

    from anonymizer.pipeline.runner import run_pipeline

    root, private, sources, cues = batch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the inline run computes with the threads a 1-CPU Ray worker has
    try:
        return run_pipeline(config, sources, out, private / "map", SECRET, fit_cues=cues)
    finally:
        torch.set_num_threads(threads)


def test_a_batch_on_the_cluster_survives_a_killed_node_and_matches_an_inline_run(cluster, batch, tmp_path):
    from anonymizer.package.release import verify_release

    made, seen = cluster
    inline = _run(_config(ExecutorConfig(kind="inline")), batch, tmp_path / "inline")
    assert inline.failures == [], inline.failures
    assert verify_release(inline.release_dir) == []
    assert any(p.suffix == ".mcap" for p in inline.release_dir.rglob("*")), "nobody released: nothing to compare"

    # No retries: the unit on the killed node fails as a per-input failure, and the rerun resumes it.
    on_ray = _config(ExecutorConfig(kind="ray", address=made.address, threads_per_worker=1, max_retries=0))
    worker = _worker_node(made)
    runs: list = []
    # The run goes on in a thread; this one (Ray adds nodes from the main thread only) waits for
    # a fit to start on the worker node and kills the node under it.
    run = threading.Thread(target=lambda: runs.append(_run(on_ray, batch, tmp_path / "ray")))
    run.start()
    deadline = time.monotonic() + _KILL_WAIT_S
    while not any(t.startswith("ray::fit:") for t in _raylet_children(worker)):
        assert run.is_alive(), "the run ended before a fit ran on the worker node"
        assert time.monotonic() < deadline, "no fit ran on the worker node"
        time.sleep(0.1)
    _replace_worker(made, seen)
    run.join()
    (first,) = runs
    assert first.failures, "the unit on the killed node should have failed"
    # Every unit running on the node when it died fails: the fit it was killed under, and any
    # other clip's later stage (a render, say) that Ray had placed there at that moment.
    failed_at = [f.stage for f in first.failures]
    assert "fit" in failed_at and set(failed_at) <= {"fit", "shapes", "render", "audit", "package"}, failed_at
    assert len(first.failures) == len({f.source for f in first.failures}), "one failure per clip"
    assert all("the Ray worker or node running this unit died" in f.problem for f in first.failures)

    second = _run(on_ray, batch, tmp_path / "ray")
    assert second.failures == [], second.failures
    assert second.stages["ingest"].ran == 0 and second.stages["fit"].ran == failed_at.count("fit")
    assert verify_release(second.release_dir) == []
    assert _release_digests(tmp_path / "ray") == _release_digests(tmp_path / "inline")
