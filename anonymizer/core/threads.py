"""How many compute threads a worker may use: the CPUs this process really has, shared fairly.

``os.cpu_count()`` counts the machine's CPUs, not this process's: a container limited by a cgroup
quota, or a Slurm job pinned to two cores of a 64-core node, would start 64 threads per worker
and spend its time switching between them. :func:`usable_cpus` reads what the process may use:
its CPU affinity (``sched_getaffinity``, set by ``taskset``, Slurm and Kubernetes' static CPU
manager) and the CFS quota of its cgroup (``cpu.max`` in cgroup v2, ``cpu.cfs_quota_us`` in v1,
set by Docker's ``--cpus`` and Kubernetes' CPU limits), whichever is smaller.

:func:`plan_threads` splits those CPUs between the workers so that workers x threads never
exceeds them, and :func:`limit_threads` applies a plan inside a worker to every thread pool
the stages use (torch's intra-op pool, OpenMP/MKL through the environment, OpenCV).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

logger = logging.getLogger(__name__)

_CGROUP_ROOT = Path("/sys/fs/cgroup")

# Variables read by OpenMP, MKL and OpenBLAS when they start: a worker sets them before they load.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


@dataclass(frozen=True)
class ThreadPlan:
    """``workers`` processes of ``threads`` compute threads each, on ``cpus`` usable CPUs."""

    workers: int
    threads: int
    cpus: int


def _affinity_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def _read_v2(folder: Path) -> float | None:
    """``cpu.max`` of one cgroup v2 folder ("max 100000" or "150000 100000"), in CPUs."""
    try:
        quota, period = (folder / "cpu.max").read_text().split()
        return None if quota == "max" or int(period) <= 0 else int(quota) / int(period)
    except (OSError, ValueError):
        return None


def _read_v1(folder: Path) -> float | None:
    """``cpu.cfs_quota_us / cpu.cfs_period_us`` of one cgroup v1 folder (-1: unlimited), in CPUs."""
    try:
        quota = int((folder / "cpu.cfs_quota_us").read_text())
        period = int((folder / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return quota / period if quota > 0 and period > 0 else None


def _tightest(folder: Path, mount: Path, read) -> float | None:
    """The smallest quota from ``folder`` up to ``mount``: a parent's limit binds its children."""
    quotas = []
    while True:
        quota = read(folder)
        if quota is not None:
            quotas.append(quota)
        if folder == mount or folder.parent == folder or mount not in folder.parents:
            return min(quotas) if quotas else None
        folder = folder.parent


def cgroup_cpu_quota(proc_cgroup: Path = Path("/proc/self/cgroup"), root: Path = _CGROUP_ROOT) -> float | None:
    """This process's cgroup CPU quota in CPUs (``1.5`` for ``--cpus=1.5``); None when unlimited.

    ``proc_cgroup`` lists the process's cgroups, one ``hierarchy:controllers:path`` a line
    (``0::/path`` for cgroup v2); ``root`` is where the hierarchies are mounted.
    """
    try:
        lines = proc_cgroup.read_text().splitlines()
    except OSError:
        return None
    quotas = []
    for line in lines:
        hierarchy, _, rest = line.partition(":")
        controllers, _, path = rest.partition(":")
        relative = path.strip().lstrip("/")
        if hierarchy == "0" and controllers == "":
            quota = _tightest(root / relative, root, _read_v2)
        elif "cpu" in controllers.split(","):
            mount = next((root / name for name in ("cpu", controllers, "cpu,cpuacct") if (root / name).is_dir()), None)
            quota = None if mount is None else _tightest(mount / relative, mount, _read_v1)
        else:
            continue
        if quota is not None:
            quotas.append(quota)
    return min(quotas) if quotas else None


def usable_cpus() -> int:
    """The CPUs this process may run on: its affinity, capped by its cgroup quota (at least 1).

    A fractional quota is rounded up: 1.5 CPUs keep two threads busy three quarters of the time,
    which beats one thread idling a half.
    """
    cpus = _affinity_cpus()
    quota = cgroup_cpu_quota()
    if quota is not None:
        cpus = min(cpus, math.ceil(quota))
    return max(1, cpus)


def plan_threads(workers: int, threads: int | None = None, cpus: int | None = None) -> ThreadPlan:
    """Split ``cpus`` (default: :func:`usable_cpus`) between ``workers`` processes.

    Each gets ``cpus // workers`` threads, at most ``threads`` when given, at least one; more
    workers than CPUs are cut to one per CPU, since a second worker on a core only halves
    both and doubles the memory.
    """
    cpus = usable_cpus() if cpus is None else max(1, cpus)
    fitted = min(max(1, workers), cpus)
    if fitted < workers:
        logger.warning("%d workers asked for, %d CPU(s) usable: running %d", workers, cpus, fitted)
    each = max(1, cpus // fitted)
    if threads is not None:
        each = min(each, max(1, threads))
    return ThreadPlan(workers=fitted, threads=each, cpus=cpus)


def thread_environment(threads: int) -> dict[str, str]:
    """Environment for a worker process of ``threads`` compute threads, set before libraries load.

    ``OMP_WAIT_POLICY=PASSIVE`` makes an OpenMP thread that waits for its peers sleep instead of
    spinning: on a CPU shared with another process the spinning thread takes the very core its
    late peer needs, and a 2-thread fit then runs several times slower than a 1-thread one.
    """
    environment = {name: str(threads) for name in _THREAD_VARIABLES}
    environment["OMP_WAIT_POLICY"] = "PASSIVE"
    return environment


def limit_threads(threads: int) -> None:
    """Apply ``threads`` to this process's thread pools: torch, OpenCV and, for libraries not
    loaded yet, OpenMP/MKL/OpenBLAS through the environment."""
    os.environ.update(thread_environment(threads))
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    try:
        import cv2
    except ImportError:  # pragma: no cover - OpenCV is a dependency; a trimmed install may lack it
        return
    cv2.setNumThreads(threads)
