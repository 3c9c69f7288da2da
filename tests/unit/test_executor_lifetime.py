"""Worker processes die with their driver: a driver killed with SIGKILL leaves no process behind
that could go on sealing outputs and race a rerun.

Each test starts a real driver process (a script in a temporary folder, so that "spawn" workers
can import its unit function), waits until every worker is inside a long unit, kills the driver
with SIGKILL and watches the pids it had started. Processes are read from /proc, so the tests run
on Linux only; the watchdog path they also test is the one other systems rely on.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads processes from /proc")

WORKERS = 2
_STARTUP_S = 120.0  # spawned workers import torch; this machine may be loaded
_DEATH_S = 10.0

# The driver runs a ProcessExecutor over slow units; each unit writes its worker's pid to a file
# and sleeps far longer than the test, so a surviving worker is still there when it is looked for.
_DRIVER = """
import os, sys, time
from pathlib import Path

from anonymizer.pipeline.executor import ProcessExecutor

PIDS = Path(sys.argv[1])
WORKERS = int(sys.argv[2])


def slow_unit(unit, progress):
    (PIDS / f"{os.getpid()}.pid").write_text(str(unit))
    time.sleep(600)
    return unit


if __name__ == "__main__":
    for _ in ProcessExecutor(workers=WORKERS).run(slow_unit, list(range(WORKERS)), lambda i, n: None):
        pass
"""

# The same, on a bare process pool whose workers only run the watchdog thread: the portable path
# that systems without PR_SET_PDEATHSIG rely on.
_WATCHDOG_DRIVER = """
import concurrent.futures, multiprocessing, os, sys, time
from pathlib import Path

from anonymizer.pipeline import executor

PIDS = Path(sys.argv[1])
WORKERS = int(sys.argv[2])


def only_watchdog(driver_pid):
    executor._watch_driver(driver_pid)


def slow_unit(unit):
    (PIDS / f"{os.getpid()}.pid").write_text(str(unit))
    time.sleep(600)
    return unit


if __name__ == "__main__":
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        WORKERS, mp_context=context, initializer=only_watchdog, initargs=(os.getpid(),)
    ) as pool:
        list(pool.map(slow_unit, range(WORKERS)))
"""


def _ppid(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])


def _alive(pid: int) -> bool:
    """True while ``pid`` runs; a zombie (dead, waiting to be reaped by PID 1) counts as dead."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def _descendants(root: int) -> set[int]:
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            ppid = _ppid(int(entry.name))
            if ppid is not None:
                parents[int(entry.name)] = ppid
    found, frontier = set(), {root}
    while frontier:
        frontier = {pid for pid, ppid in parents.items() if ppid in frontier} - found
        found |= frontier
    return found


def _kill_driver_and_watch(tmp_path: Path, script: str) -> tuple[set[int], set[int]]:
    """Run ``script`` as a driver, SIGKILL it once every worker is busy; (started, survivors)."""
    driver_file = tmp_path / "driver.py"
    driver_file.write_text(textwrap.dedent(script))
    pids_dir = tmp_path / "pids"
    pids_dir.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    driver = subprocess.Popen([sys.executable, str(driver_file), str(pids_dir), str(WORKERS)], cwd=tmp_path, env=env)
    started: set[int] = set()
    try:
        deadline = time.monotonic() + _STARTUP_S
        while len(list(pids_dir.glob("*.pid"))) < WORKERS:
            assert driver.poll() is None, f"the driver ended early (exit {driver.returncode})"
            assert time.monotonic() < deadline, "the workers never started their units"
            time.sleep(0.2)
        workers = {int(p.stem) for p in pids_dir.glob("*.pid")}
        # Every process the driver started: the pool's workers, the progress queue's manager and
        # multiprocessing's resource tracker.
        started = _descendants(driver.pid)
        assert workers <= started
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
        deadline = time.monotonic() + _DEATH_S
        while any(_alive(p) for p in started) and time.monotonic() < deadline:
            time.sleep(0.1)
        return started, {p for p in started if _alive(p)}
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
        for pid in started:  # never leave a survivor of a failing test behind
            if _alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


def test_no_worker_outlives_a_killed_driver(tmp_path):
    started, survivors = _kill_driver_and_watch(tmp_path, _DRIVER)
    assert len(started) >= WORKERS
    assert not survivors, f"{len(survivors)} of {len(started)} processes outlived the driver"


def test_the_watchdog_alone_ends_workers_of_a_killed_driver(tmp_path):
    started, survivors = _kill_driver_and_watch(tmp_path, _WATCHDOG_DRIVER)
    workers = {int(p.stem) for p in (tmp_path / "pids").glob("*.pid")}
    assert len(workers) == WORKERS
    assert not survivors & workers, f"{len(survivors & workers)} of {WORKERS} workers outlived the driver"


def _square(unit: int, progress) -> int:
    progress(1)
    return unit * unit


def _square_or_die(unit: int, progress) -> int:
    if unit == 1:
        os._exit(3)  # as a crash in native code would end the worker
    return _square(unit, progress)


def test_tied_workers_still_run_units_and_report_progress():
    from anonymizer.pipeline.executor import ProcessExecutor

    done = []
    results = {i: (r, e) for i, r, e in ProcessExecutor(workers=2).run(_square, [2, 3, 4], lambda i, n: done.append((i, n)))}
    assert results == {0: (4, None), 1: (9, None), 2: (16, None)}
    assert sorted(done) == [(0, 1), (1, 1), (2, 1)]


def test_a_dead_worker_fails_only_its_own_unit():
    from anonymizer.pipeline.executor import ProcessExecutor, WorkerDied

    results = {i: (r, e) for i, r, e in ProcessExecutor(workers=2).run(_square_or_die, [2, 1, 4], lambda i, n: None)}
    assert results[0] == (4, None) and results[2] == (16, None)
    assert results[1][0] is None and isinstance(results[1][1], WorkerDied)
