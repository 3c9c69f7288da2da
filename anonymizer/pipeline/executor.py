"""Executors run independent, picklable units of work and report their progress.

A unit is a top-level function and one picklable argument, so it can run in the driver
(:class:`InlineExecutor`), in a local process pool (:class:`ProcessExecutor`) or on a Ray cluster
(:class:`anonymizer.pipeline.ray_executor.RayExecutor`). Units report progress through a
callable they receive; in a process pool that callable puts counts on a managed queue that the
driver drains, and the workers' log records travel the same way and are logged by the driver as
its own (a worker's stderr is the run's native-output log). Each worker's compute threads follow
the CPUs it really has
(:mod:`anonymizer.core.threads`).

Every process a :class:`ProcessExecutor` starts (the pool's workers and the queue's manager) dies
with the driver, even when the driver is killed with SIGKILL and cannot shut its pool down: an
orphaned worker would go on sealing outputs, racing a rerun for the same keys and holding its
memory. On Linux the kernel kills it (``PR_SET_PDEATHSIG``); everywhere a watchdog thread ends it
once its parent is gone.
"""

from __future__ import annotations

import concurrent.futures as futures
from concurrent.futures.process import BrokenProcessPool
import ctypes
import ctypes.util
from contextlib import contextmanager
import logging
import logging.handlers
import multiprocessing
from multiprocessing.managers import SyncManager
import os
import queue
import signal
import sys
import threading
import time
from typing import Any, Callable, Iterator, Protocol, Sequence

from anonymizer.core.threads import limit_threads, plan_threads, thread_environment

logger = logging.getLogger(__name__)

# The channel's unit index of a log record a worker forwards (progress counts carry 0, 1, ...).
_LOG_RECORD = -1
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_WATCHDOG_PERIOD_S = 0.5
# Exit status of a worker whose driver died: 128 + SIGKILL, as if the kernel had killed it.
_ORPHAN_EXIT = 128 + signal.SIGKILL

Progress = Callable[[int], None]
UnitFn = Callable[[Any, Progress], Any]


class Executor(Protocol):
    def run(self, fn: UnitFn, units: Sequence[Any], on_progress: Callable[[int, int], None]) -> Iterator[tuple[int, Any, BaseException | None]]:
        """Run ``fn(unit, progress)`` for every unit; yield (index, result, error) as each ends.

        ``on_progress(index, n)`` is called in the driver when unit ``index`` reports ``n`` more
        items done.
        """
        ...


class InlineExecutor:
    """Runs every unit in the calling process, one after the other."""

    def run(self, fn: UnitFn, units: Sequence[Any], on_progress: Callable[[int, int], None]):
        for index, unit in enumerate(units):
            try:
                result = fn(unit, lambda n, i=index: on_progress(i, n))
            except Exception as exc:  # noqa: BLE001 - reported per unit by the runner
                yield index, None, exc
            else:
                yield index, result, None


class _QueueProgress:
    """Picklable progress callback that forwards counts to the driver through a queue."""

    def __init__(self, channel, index: int):
        self.channel = channel
        self.index = index

    def __call__(self, n: int) -> None:
        self.channel.put((self.index, n))


def _set_parent_death_signal() -> bool:
    """Ask Linux to SIGKILL this process when its parent dies; False where that is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) != 0:
            logger.debug("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
            return False
    except (OSError, AttributeError) as exc:
        logger.debug("prctl is not available (%s)", exc)
        return False
    return True


def _watch_driver(driver_pid: int) -> None:
    """End this process, from a daemon thread, once its parent is no longer ``driver_pid``.

    A process whose parent dies is handed to another (PID 1 or a subreaper), so a changed
    ``getppid()`` means the driver is gone. ``os._exit`` skips cleanup on purpose: the unit's
    half-written ``.incomplete`` folder is cleared by the next attempt, and nothing is sealed.
    """
    def watch() -> None:
        while os.getppid() == driver_pid:
            time.sleep(_WATCHDOG_PERIOD_S)
        os._exit(_ORPHAN_EXIT)

    threading.Thread(target=watch, name="driver-watchdog", daemon=True).start()


def _die_with_driver(driver_pid: int) -> None:
    """Initializer of every process the executor starts: tie its life to the driver's.

    The parent-death signal is set first and the parent checked after it, so a driver that died
    while this process was starting is not missed. Linux sends the signal when the *thread* that
    started the process ends, so :meth:`ProcessExecutor.run` must be consumed by one thread that
    outlives its pools (it does: the pools are closed before ``run`` returns).
    """
    _set_parent_death_signal()
    if os.getppid() != driver_pid:
        os._exit(_ORPHAN_EXIT)
    _watch_driver(driver_pid)


class _ForwardingHandler(logging.handlers.QueueHandler):
    """Hands each log record, formatted (so it pickles), to ``send``."""

    def __init__(self, send: Callable[[logging.LogRecord], None]):
        super().__init__(None)
        self.send = send

    def enqueue(self, record: logging.LogRecord) -> None:
        self.send(record)


@contextmanager
def logs_forwarded(send: Callable[[logging.LogRecord], None], level: int) -> Iterator[None]:
    """Inside the block, this process's ``anonymizer`` log records of ``level`` and above go to
    ``send`` (on to the driver, which logs them as its own: :func:`replay_log_record`) instead of
    its own handlers: a worker's stderr is the driver's native-output log, so its lines would
    reach no terminal and no log a steward reads. The process pool's and Ray's units run in it."""
    package = logging.getLogger(__name__.split(".")[0])
    handler = _ForwardingHandler(send)
    saved = package.level, package.propagate
    package.setLevel(level)
    package.addHandler(handler)
    package.propagate = False
    try:
        yield
    finally:
        package.removeHandler(handler)
        package.setLevel(saved[0])
        package.propagate = saved[1]


def _log_level() -> int:
    """The driver's level for ``anonymizer`` records: what its workers forward."""
    return logging.getLogger(__name__.split(".")[0]).getEffectiveLevel()


def replay_log_record(record: logging.LogRecord) -> None:
    """Log a record a worker forwarded as if the driver had logged it (the process pool's and the
    Ray executor's workers)."""
    target = logging.getLogger(record.name)
    if target.isEnabledFor(record.levelno):
        target.handle(record)


def _start_worker(driver_pid: int, threads: int) -> None:
    """Initializer of a pool worker: die with the driver, and size OpenMP/MKL before they load."""
    _die_with_driver(driver_pid)
    os.environ.update(thread_environment(threads))


def _call(fn: UnitFn, unit: Any, progress: _QueueProgress, threads: int, log_level: int) -> Any:
    limit_threads(threads)
    with logs_forwarded(lambda record: progress.channel.put((_LOG_RECORD, record)), log_level):
        return fn(unit, progress)


class WorkerDied(Exception):
    """A worker process ended abruptly while running a unit."""


class ProcessExecutor:
    """Runs units in a pool of fresh ("spawn") worker processes on this machine.

    ``workers`` x ``threads_per_worker`` is fitted to the CPUs the driver may use
    (:func:`anonymizer.core.threads.plan_threads`) when the pool starts, so a config written for
    an 8-core workstation does not oversubscribe a 2-core container.
    """

    def __init__(self, workers: int = 1, threads_per_worker: int | None = 1):
        self.workers = workers
        self.threads_per_worker = threads_per_worker
        self.plan = plan_threads(workers, threads_per_worker)

    def _pool(self, context, workers: int) -> futures.ProcessPoolExecutor:
        return futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_start_worker, initargs=(os.getpid(), self.plan.threads)
        )

    def _isolated(self, context, channel, fn: UnitFn, unit: Any, index: int) -> tuple[int, Any, BaseException | None]:
        with self._pool(context, 1) as pool:
            future = pool.submit(_call, fn, unit, _QueueProgress(channel, index), self.plan.threads, _log_level())
            try:
                return index, future.result(), None
            except BrokenProcessPool:
                return index, None, WorkerDied("the worker process died while running this unit (a crash in native code or out of memory)")
            except Exception as exc:  # noqa: BLE001 - reported per unit by the runner
                return index, None, exc

    def run(self, fn: UnitFn, units: Sequence[Any], on_progress: Callable[[int, int], None]):
        context = multiprocessing.get_context("spawn")
        manager = SyncManager(ctx=context)
        manager.start(_die_with_driver, (os.getpid(),))
        with manager:
            channel = manager.Queue()
            stop = threading.Event()

            def drain() -> None:
                while not stop.is_set() or not channel.empty():
                    try:
                        index, item = channel.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    if index == _LOG_RECORD:
                        replay_log_record(item)
                    else:
                        on_progress(index, item)

            drainer = threading.Thread(target=drain, daemon=True)
            drainer.start()
            try:
                remaining = list(range(len(units)))
                with self._pool(context, self.plan.workers) as pool:
                    pending = {
                        pool.submit(_call, fn, units[i], _QueueProgress(channel, i), self.plan.threads, _log_level()): i
                        for i in remaining
                    }
                    broken = False
                    for future in futures.as_completed(pending):
                        index = pending[future]
                        try:
                            result = future.result()
                        except BrokenProcessPool:
                            broken = True
                            continue
                        except Exception as exc:  # noqa: BLE001 - reported per unit by the runner
                            remaining.remove(index)
                            yield index, None, exc
                        else:
                            remaining.remove(index)
                            yield index, result, None
                if broken:
                    # A worker died (a crash in native code, the OOM killer) and took the pool with
                    # it: rerun each unfinished unit alone, so only the one that kills its worker fails.
                    for index in list(remaining):
                        yield self._isolated(context, channel, fn, units[index], index)
            finally:
                stop.set()
                drainer.join()
