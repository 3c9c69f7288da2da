"""Units as Ray tasks, on a cluster of any size: the same pipeline, the same outputs.

:class:`RayExecutor` satisfies :class:`~anonymizer.pipeline.executor.Executor`, so the runner
does not know where a unit runs. What changes on a cluster:

* **Resources.** Each unit asks Ray for what its stage declares
  (:meth:`~anonymizer.pipeline.config.ExecutorConfig.resources_for`): CPUs for its threads, a GPU
  for the fit and the render when ``fit.device`` is CUDA, custom resources a site defines. Ray
  runs it on a node that has them, so a GPU node takes the fits and renders while CPU nodes
  ingest, detect, track, audit and package. A unit no node could ever hold fails at once with
  a line that names what is missing, instead of waiting for ever.
* **Models load once per worker.** Ray keeps a task's worker process for the next task of the
  same kind (``max_calls=0``: also for GPU tasks, which Ray would otherwise restart each time), so
  the body model, detectors and estimator cached in a worker serve every later clip.
* **The stage store is shared.** Units read and write ``<out>/work`` on a filesystem every node
  mounts at the same path (NFS, Lustre, a Kubernetes ReadWriteMany volume). A unit on a node that
  does not see the store, or its input, fails with a line that says so, rather than sealing its
  output into a folder of that node's own disk. Outputs are content-keyed and sealed by rename, so
  a unit run twice (a retry after a node died) writes the same bytes, and a rerun skips it.
* **Failures.** A unit's own error reaches the driver as itself, as it does locally. A unit whose
  worker or node died is run again up to ``max_retries`` times on the nodes left; after that it
  fails as :class:`~anonymizer.pipeline.executor.WorkerDied`, and a rerun resumes it.
* **Progress.** Units report to a small actor on the driver's node that the driver drains while
  it waits; a retried unit moves its bar only past what its first attempt had reported.

Ray is imported only when a :class:`RayExecutor` connects, so the library works without it.
"""

from __future__ import annotations

import logging
import socket
import uuid
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from anonymizer.core.errors import AnonymizerError
from anonymizer.core.threads import limit_threads, usable_cpus
from anonymizer.pipeline.executor import Progress, UnitFn, WorkerDied, logs_forwarded, replay_log_record

logger = logging.getLogger(__name__)

_POLL_S = 0.2


class ClusterError(AnonymizerError):
    """The Ray cluster cannot be reached, or cannot run a unit."""

    def __init__(self, address: str, problem: str):
        self.address = address
        self.problem = problem
        super().__init__(f"Ray cluster {address or '(default)'}: {problem}")


class StoreNotShared(AnonymizerError):
    """A node does not see a path the unit reads or writes: the store is not on shared storage."""

    def __init__(self, node: str, path: str, what: str):
        self.node = node
        self.path = path
        super().__init__(
            f"node {node} does not see {what} {path}: put the output folder and the inputs on a filesystem every Ray node mounts at the same path"
        )


# A unit's Ray task options: num_cpus, num_gpus, resources (custom, by name), memory (bytes).
ResourcesFn = Callable[[Any], dict[str, Any]]


def unit_resources(unit) -> dict[str, Any]:
    """Task options of a pipeline unit (a :class:`~anonymizer.core.stage.Unit`): what its
    pipeline's ``[executor.resources]`` declares for its stage, on the fit's device."""
    from anonymizer.pipeline.config import StageName

    return unit.pipeline.executor.resources_for(StageName(unit.stage), unit.pipeline.fit.device)


def _shared_paths(unit: Any) -> list[tuple[str, Path]]:
    """The paths a unit needs on every node: the store's parent (the ``--out`` folder, which the
    driver has created and locked) and the input it reads, where it reads one."""
    paths = []
    store_root = getattr(unit, "store_root", None)
    if store_root is not None:
        paths.append(("the output folder", Path(store_root).parent))
    source = getattr(unit, "source", None)
    if source is not None:
        paths.append(("the input", Path(source)))
    return paths


class _RayProgress:
    """Picklable progress callback: cumulative counts of this attempt, sent to the driver's box."""

    def __init__(self, box, index: int):
        self.box = box
        self.index = index
        self.attempt: str | None = None
        self.done = 0

    def __call__(self, n: int) -> None:
        if self.attempt is None:
            self.attempt = uuid.uuid4().hex
        self.done += n
        self.box.add.remote(self.index, self.attempt, self.done)

    def flush(self) -> None:
        """Wait until the box holds every count sent: calls from one caller run in order."""
        import ray

        try:
            ray.get(self.box.add.remote(self.index, self.attempt or "", self.done))
        except ray.exceptions.RayError as exc:  # the driver is gone: nobody is left to tell
            logger.debug("progress of unit %d not delivered: %s", self.index, exc)


class CodeMismatch(AnonymizerError):
    """A node runs other code than the driver: its outputs would be sealed under the wrong key."""

    def __init__(self, node: str, stage: str, here: str, driver: str):
        self.node = node
        super().__init__(
            f"node {node} runs other {stage} code ({here}) than the driver ({driver}): install the same version of the project on every node"
        )


def _check_node(unit: Any) -> None:
    """Refuse a unit this node cannot do faithfully: it does not see the store or the input, or
    its code differs from the driver's (a unit's key names the driver's code version)."""
    node = socket.gethostname()
    for what, path in _shared_paths(unit):
        if not path.exists():
            raise StoreNotShared(node, str(path), what)
    stage, driver_version = getattr(unit, "stage", None), getattr(unit, "code_version", None)
    if isinstance(stage, str) and isinstance(driver_version, str):
        from anonymizer.pipeline.units import stage_code_version

        here = stage_code_version(stage)
        if here != driver_version:
            raise CodeMismatch(node, stage, here, driver_version)


def _run_on_node(fn: UnitFn, unit: Any, progress: _RayProgress, threads: int, log_level: int = logging.WARNING) -> Any:
    """The Ray task: check the node, size the thread pools, run the unit, its ``anonymizer`` log
    records of ``log_level`` and above sent to the driver's box (as dicts), which logs them."""
    try:
        with logs_forwarded(lambda record: progress.box.log.remote(vars(record)), log_level):
            _check_node(unit)
            limit_threads(max(1, min(threads, usable_cpus())))
            return fn(unit, progress)
    finally:
        progress.flush()  # after the records: one caller's calls reach the box in order


def _progress_box_class():
    import ray

    @ray.remote(num_cpus=0, max_concurrency=1)
    class ProgressBox:
        """Holds the latest cumulative count of each unit's attempts until the driver takes them."""

        def __init__(self) -> None:
            self.counts: dict[int, dict[str, int]] = {}
            self.records: list[dict] = []

        def add(self, index: int, attempt: str, done: int) -> None:
            attempts = self.counts.setdefault(index, {})
            attempts[attempt] = max(done, attempts.get(attempt, 0))

        def log(self, record: dict) -> None:
            self.records.append(record)

        def take(self) -> tuple[dict[int, int], list[dict]]:
            """For each unit, the most any of its attempts has done; and the log records sent
            since the last call."""
            records, self.records = self.records, []
            return {index: max(attempts.values()) for index, attempts in self.counts.items()}, records

    return ProgressBox


def _node_offers(node: dict, demand: dict[str, float]) -> bool:
    have = node.get("Resources", {})
    return all(have.get(name, 0.0) >= amount for name, amount in demand.items() if amount > 0)


def _demand(options: dict[str, Any]) -> dict[str, float]:
    demand = {"CPU": float(options.get("num_cpus") or 0), "GPU": float(options.get("num_gpus") or 0)}
    demand.update(options.get("resources") or {})
    if options.get("memory"):
        demand["memory"] = float(options["memory"])
    return demand


class RayExecutor:
    """Runs units as Ray tasks on the cluster at ``address``.

    ``address`` is what :func:`ray.init` takes: ``"auto"`` for a cluster started on this machine
    (``ray start --head``), ``"ray://host:10001"`` for a remote one, ``"host:6379"`` from a node of
    it; empty takes ``RAY_ADDRESS``, else a cluster running on this machine, else starts one here.
    ``resources(unit)`` gives each unit's task options; ``threads`` its compute threads (at most
    the CPUs it asked for and the CPUs of the node it lands on).
    """

    def __init__(
        self,
        address: str = "",
        resources: ResourcesFn | None = None,
        *,
        max_retries: int = 3,
        init_options: dict[str, Any] | None = None,
    ):
        self.address = address
        self.resources = resources or (lambda unit: {"num_cpus": 1})
        self.max_retries = max_retries
        self.init_options = dict(init_options or {})
        self._started_here = False

    def _connect(self):
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - ray is a dependency
            raise ClusterError(self.address, "Ray is not installed (pip install the project again)") from exc
        if ray.is_initialized():
            return ray
        options = {"logging_level": logging.WARNING, "include_dashboard": False, "configure_logging": False}
        options.update(self.init_options)
        try:
            context = ray.init(address=self.address or None, **options)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise ClusterError(self.address, f"cannot connect ({exc})") from exc
        self._started_here = True
        logger.info("connected to Ray at %s: %s", context.address_info.get("address"), ray.cluster_resources())
        return ray

    def close(self) -> None:
        """Disconnect from the cluster (and stop it, where :meth:`run` started it here)."""
        if self._started_here:
            import ray

            ray.shutdown()
            self._started_here = False

    def __enter__(self) -> "RayExecutor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _unfit(self, nodes: list[dict], options: dict[str, Any]) -> str | None:
        """Why none of the alive ``nodes`` could ever hold a unit with ``options``, or None."""
        demand = _demand(options)
        if any(_node_offers(n, demand) for n in nodes):
            return None
        wanted = ", ".join(f"{name} {amount:g}" for name, amount in demand.items() if amount > 0)
        offers = "; ".join(
            ", ".join(f"{name} {n['Resources'].get(name, 0):g}" for name in demand if demand[name] > 0) for n in nodes
        )
        return f"no node offers {wanted} (its {len(nodes)} node(s) offer: {offers or 'nothing'})"

    def run(self, fn: UnitFn, units: Sequence[Any], on_progress: Callable[[int, int], None]) -> Iterator[tuple[int, Any, BaseException | None]]:
        ray = self._connect()
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        here = NodeAffinitySchedulingStrategy(node_id=ray.get_runtime_context().get_node_id(), soft=False)
        box = _progress_box_class().options(scheduling_strategy=here).remote()
        # max_calls=0 keeps a worker (and the models it loaded) for later units; Ray's default
        # restarts a GPU task's worker after every call.
        task = ray.remote(max_calls=0)(_run_on_node)
        refs = {}
        level = logging.getLogger(__name__.split(".")[0]).getEffectiveLevel()
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        try:
            for index, unit in enumerate(units):
                options = self.resources(unit)
                problem = self._unfit(nodes, options)
                if problem is not None:
                    yield index, None, ClusterError(self.address, problem)
                    continue
                threads = max(1, int(options.get("num_cpus") or 1))
                ref = task.options(
                    **options,
                    max_retries=self.max_retries,
                    retry_exceptions=False,  # a unit's own error is its outcome, as in a local run
                    name=f"{getattr(unit, 'stage', 'unit')}:{index}",
                ).remote(fn, unit, _RayProgress(box, index), threads, level)
                refs[ref] = index
            reported: dict[int, int] = {}
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=len(pending), timeout=_POLL_S)
                self._drain(ray, box, reported, on_progress)
                for ref in done:
                    yield self._outcome(ray, ref, refs[ref])
        finally:
            for ref in refs:
                ray.cancel(ref, force=True)  # no-op for finished ones; a stopped driver stops its units
            ray.kill(box)

    @staticmethod
    def _drain(ray, box, reported: dict[int, int], on_progress: Callable[[int, int], None]) -> None:
        counts, records = ray.get(box.take.remote())
        for record in records:
            replay_log_record(logging.makeLogRecord(record))
        for index, done in counts.items():
            step = done - reported.get(index, 0)
            if step > 0:
                reported[index] = done
                on_progress(index, step)

    def _outcome(self, ray, ref, index: int) -> tuple[int, Any, BaseException | None]:
        try:
            return index, ray.get(ref), None
        except ray.exceptions.RayTaskError as exc:
            cause = exc.cause if isinstance(exc.cause, Exception) else exc
            return index, None, cause
        except ray.exceptions.RayError as exc:
            # Worker crashed, node died, object lost: Ray already ran it again max_retries times.
            logger.debug("unit %d lost: %s", index, exc)
            attempts = self.max_retries + 1
            return index, None, WorkerDied(
                f"the Ray worker or node running this unit died ({type(exc).__name__}, {attempts} attempt(s)); a rerun resumes it"
            )
