"""Workers' threads follow the CPUs the process really has: affinity, cgroup quota, workers x threads."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from anonymizer.core.threads import ThreadPlan, cgroup_cpu_quota, plan_threads, thread_environment, usable_cpus


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def test_cgroup_v2_quota_is_the_tightest_from_the_process_cgroup_up(tmp_path):
    proc = tmp_path / "cgroup"
    _write(proc, "0::/kubepods/pod1/ctr\n")
    root = tmp_path / "fs"
    _write(root / "kubepods/pod1/ctr/cpu.max", "150000 100000\n")
    _write(root / "kubepods/pod1/cpu.max", "max 100000\n")
    assert cgroup_cpu_quota(proc, root) == pytest.approx(1.5)
    _write(root / "kubepods/cpu.max", "50000 100000\n")  # a parent's limit binds its children
    assert cgroup_cpu_quota(proc, root) == pytest.approx(0.5)


def test_cgroup_v2_without_a_limit_and_v1_quotas(tmp_path):
    proc = tmp_path / "cgroup"
    root = tmp_path / "fs"
    _write(proc, "0::/\n")
    _write(root / "cpu.max", "max 100000\n")
    assert cgroup_cpu_quota(proc, root) is None
    _write(proc, "5:cpu,cpuacct:/docker/abc\n4:memory:/docker/abc\n")
    _write(root / "cpu,cpuacct/docker/abc/cpu.cfs_quota_us", "200000\n")
    _write(root / "cpu,cpuacct/docker/abc/cpu.cfs_period_us", "100000\n")
    assert cgroup_cpu_quota(proc, root) == pytest.approx(2.0)
    _write(root / "cpu,cpuacct/docker/abc/cpu.cfs_quota_us", "-1\n")  # v1's "unlimited"
    assert cgroup_cpu_quota(proc, root) is None
    assert cgroup_cpu_quota(tmp_path / "absent", root) is None


@pytest.mark.parametrize(
    ("workers", "threads", "cpus", "plan"),
    [
        (1, 2, 2, ThreadPlan(1, 2, 2)),
        (2, 2, 2, ThreadPlan(2, 1, 2)),  # two workers on two cores: one thread each, not four
        (4, 2, 2, ThreadPlan(2, 1, 2)),  # more workers than cores: one per core
        (3, None, 8, ThreadPlan(3, 2, 8)),
        (1, 16, 4, ThreadPlan(1, 4, 4)),  # a config written for a big machine, on a small one
        (1, 2, 1, ThreadPlan(1, 1, 1)),
    ],
)
def test_plans_never_put_more_threads_than_cpus(workers, threads, cpus, plan):
    got = plan_threads(workers, threads, cpus)
    assert got == plan
    assert got.workers * got.threads <= cpus


def test_worker_environment_sizes_openmp_and_makes_waiting_threads_sleep():
    environment = thread_environment(3)
    assert environment["OMP_NUM_THREADS"] == environment["MKL_NUM_THREADS"] == "3"
    assert environment["OMP_WAIT_POLICY"] == "PASSIVE"


_PINNED = """
import json, os, sys
sys.path.insert(0, sys.argv[1])
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

from anonymizer.core.threads import usable_cpus
from anonymizer.pipeline.executor import ProcessExecutor
from pinned_unit import threads_seen

if __name__ == "__main__":
    executor = ProcessExecutor(workers=2, threads_per_worker=2)
    seen = [r for _, r, e in executor.run(threads_seen, [0, 1], lambda i, n: None)]
    print(json.dumps({"usable": usable_cpus(), "workers": executor.plan.workers, "seen": seen}))
"""

_UNIT = """
import os


def threads_seen(unit, progress):
    import torch

    return [torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS"), os.environ.get("OMP_WAIT_POLICY"), len(os.sched_getaffinity(0))]
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="needs sched_setaffinity (Linux)")
def test_a_driver_pinned_to_one_cpu_runs_one_worker_of_one_thread(tmp_path):
    # Asked for 2 workers x 2 threads; the driver may use one CPU (as under `taskset -c 0` or a
    # Slurm job of one core), so the pool runs one worker of one thread, spinning never.
    (tmp_path / "pinned_unit.py").write_text(textwrap.dedent(_UNIT))
    (tmp_path / "driver.py").write_text(textwrap.dedent(_PINNED))
    environment = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}
    done = subprocess.run(
        [sys.executable, str(tmp_path / "driver.py"), str(tmp_path)], capture_output=True, text=True, timeout=600, env=environment, cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["usable"] == 1 and report["workers"] == 1
    assert report["seen"] == [[1, "1", "PASSIVE", 1]] * 2


def test_this_process_can_use_what_its_affinity_allows():
    cpus = usable_cpus()
    assert 1 <= cpus <= len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else cpus >= 1
    plan = plan_threads(4, 4)
    assert plan.workers * plan.threads <= cpus
