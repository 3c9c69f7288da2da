"""Executors run independent, picklable units of work and report their progress.

A unit is a top-level function and one picklable argument, so it can run in the driver
(:class:`InlineExecutor`), in a local process pool (:class:`ProcessExecutor`) or, later, on a
cluster. Units report progress through a callable they receive; in a process pool that callable
puts counts on a managed queue that the driver drains.
"""

from __future__ import annotations

import concurrent.futures as futures
from concurrent.futures.process import BrokenProcessPool
import multiprocessing
import queue
import threading
from typing import Any, Callable, Iterator, Protocol, Sequence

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


def _call(fn: UnitFn, unit: Any, progress: _QueueProgress, threads: int) -> Any:
    import torch

    torch.set_num_threads(threads)
    return fn(unit, progress)


class WorkerDied(Exception):
    """A worker process ended abruptly while running a unit."""


class ProcessExecutor:
    """Runs units in a pool of fresh ("spawn") worker processes on this machine."""

    def __init__(self, workers: int = 1, threads_per_worker: int = 1):
        self.workers = workers
        self.threads_per_worker = threads_per_worker

    def _isolated(self, context, channel, fn: UnitFn, unit: Any, index: int) -> tuple[int, Any, BaseException | None]:
        with futures.ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
            future = pool.submit(_call, fn, unit, _QueueProgress(channel, index), self.threads_per_worker)
            try:
                return index, future.result(), None
            except BrokenProcessPool:
                return index, None, WorkerDied("the worker process died while running this unit (a crash in native code or out of memory)")
            except Exception as exc:  # noqa: BLE001 - reported per unit by the runner
                return index, None, exc

    def run(self, fn: UnitFn, units: Sequence[Any], on_progress: Callable[[int, int], None]):
        context = multiprocessing.get_context("spawn")
        with context.Manager() as manager:
            channel = manager.Queue()
            stop = threading.Event()

            def drain() -> None:
                while not stop.is_set() or not channel.empty():
                    try:
                        index, n = channel.get(timeout=0.1)
                    except queue.Empty:
                        continue
                    on_progress(index, n)

            drainer = threading.Thread(target=drain, daemon=True)
            drainer.start()
            try:
                remaining = list(range(len(units)))
                with futures.ProcessPoolExecutor(max_workers=self.workers, mp_context=context) as pool:
                    pending = {
                        pool.submit(_call, fn, units[i], _QueueProgress(channel, i), self.threads_per_worker): i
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
