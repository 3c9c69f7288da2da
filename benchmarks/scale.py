"""Scale: one batch of clips inline, in the local process pool and on a two-node Ray cluster.

Each mode runs in a fresh child process of this script on a fresh output folder (only anny's
build cache is shared), with one compute thread per worker so the modes differ only in how many
workers run at once: inline one (the driver), the pool two, the cluster two nodes of one CPU
each, started here with Ray's own ``ray.cluster_utils.Cluster`` and stopped after. Prints, per
mode, the wall time, clips per hour, the efficiency against one worker (speed-up over inline
divided by the workers), the peak resident memory of any one worker (sampled from /proc every
0.2 s), and whether its release is byte-identical to the inline one; the last line is JSON.

The figures are only as quiet as the machine: the load average before and after each mode is
part of the JSON. On a machine shared with other work, two workers cannot be twice as fast.

    .venv/bin/python benchmarks/scale.py [--clips 4] [--seconds 0.4] [--modes inline,process,ray]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SECRET = b"scale-benchmark-secret-0123456789"
WORKERS = {"inline": 1, "process": 2, "ray": 2}


def make_batch(folder: Path, clips: int, seconds: float) -> None:
    from anonymizer.demo.job import write_demo_roster
    from anonymizer.demo.synth import SynthSpec, synthesize_clip

    folder.mkdir(parents=True, exist_ok=True)
    for index in range(clips):
        spec = SynthSpec(action="wave", seconds=seconds, fps=25, width=320, height=240, seed=index)  # a seed: other clothes, room
        source = folder / f"clip-{index}.mp4"
        synthesize_clip(spec, source, folder / f"truth-{index}.json")
        write_demo_roster(folder, source, SECRET, spec)


class PeakMemory:
    """Samples the resident memory of this process's workers: the driver itself when inline,
    the pool's spawned processes, or Ray's task workers (``ray::...``, not its agents)."""

    def __init__(self, mode: str):
        self.mode = mode
        self.peak: dict[int, int] = {}  # pid -> bytes
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)

    def _workers(self) -> list[int]:
        if self.mode == "inline":
            return [os.getpid()]
        parents, commands = {}, {}
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                commands[int(entry.name)] = (entry / "cmdline").read_bytes().split(b"\0")
            except (OSError, ValueError, IndexError):
                continue
        ours, frontier = set(), [os.getpid()]  # only this run's processes, not other work's
        while frontier:
            pid = frontier.pop()
            children = [c for c, p in parents.items() if p == pid and c not in ours]
            ours.update(children)
            frontier.extend(children)
        pids = []
        for pid in ours:
            command = commands.get(pid, [b""])
            title = command[0].decode(errors="replace")
            if self.mode == "process" and b"--multiprocessing-fork" in command and not any(b"resource_tracker" in c for c in command):
                pids.append(pid)
            elif self.mode == "ray" and title.startswith("ray::") and not title.endswith("Agent"):
                pids.append(pid)
        return pids

    def _sample(self) -> None:
        page = os.sysconf("SC_PAGE_SIZE")
        while not self._stop.is_set():
            for pid in self._workers():
                try:
                    resident = int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * page
                except (OSError, ValueError, IndexError):
                    continue
                self.peak[pid] = max(resident, self.peak.get(pid, 0))
            self._stop.wait(0.2)

    def __enter__(self) -> "PeakMemory":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def run_mode(mode: str, batch: Path, out: Path) -> dict:
    """Run the batch one way, in this process; return its figures."""
    from anonymizer.audit.config import AuditConfig, GateConfig, SwitchableGate
    from anonymizer.fit.stage import make_fit_cues
    from anonymizer.package.config import PackageConfig
    from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
    from anonymizer.pipeline.runner import run_pipeline

    import torch

    torch.set_num_threads(1)
    cues = make_fit_cues(None, batch / "roster.csv", batch / "overrides")
    sources = sorted(batch.glob("clip-*.mp4"))
    cluster = None
    figures: dict = {"mode": mode, "workers": WORKERS[mode], "load_average_before": round(os.getloadavg()[0], 1)}
    if mode == "ray":
        import ray
        from ray.cluster_utils import Cluster

        started = time.perf_counter()
        node = {"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024}
        cluster = Cluster(initialize_head=True, head_node_args=dict(node))
        cluster.add_node(**node)
        cluster.wait_for_nodes()
        ray.init(address=cluster.address, logging_level="WARNING", configure_logging=False)
        figures["cluster_start_s"] = round(time.perf_counter() - started, 1)
        executor = ExecutorConfig(kind="ray", address=cluster.address, threads_per_worker=1)
    elif mode == "process":
        executor = ExecutorConfig(kind="process", workers=WORKERS[mode], threads_per_worker=1)
    else:
        executor = ExecutorConfig(kind="inline")
    # As in tests/integration/test_ray_cluster.py: no model describes the clips and they show one
    # child, so the two gates that need more are off and the release holds every clip; no USD.
    gates = GateConfig(switched_off={
        SwitchableGate.ACTION_PRESERVATION: "benchmark: no model describes the clips",
        SwitchableGate.REIDENTIFICATION: "benchmark: one child in every clip",
    })
    config = PipelineConfig(executor=executor, audit=AuditConfig(gates=gates), package=PackageConfig(usd=False))
    try:
        with PeakMemory(mode) as memory:
            started = time.perf_counter()
            result = run_pipeline(config, sources, out, batch / "map", SECRET, fit_cues=cues)
            seconds = time.perf_counter() - started
    finally:
        if cluster is not None:
            import ray

            ray.shutdown()
            cluster.shutdown()
    figures.update(
        seconds=round(seconds, 1),
        clips=len(sources),
        failures=len(result.failures),
        clips_per_hour=round(len(sources) * 3600 / seconds, 1),
        peak_worker_rss_mb=round(max(memory.peak.values(), default=0) / 2**20, 1),
        workers_seen=len(memory.peak),
        load_average_after=round(os.getloadavg()[0], 1),
    )
    release = out / "release"
    digest = hashlib.sha256()
    for path in sorted(p for p in release.rglob("*") if p.is_file()):
        digest.update(path.relative_to(release).as_posix().encode() + b"\0" + hashlib.sha256(path.read_bytes()).digest())
    figures["release_sha256"] = digest.hexdigest()
    return figures


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=0.4, help="length of each synthetic clip")
    parser.add_argument("--modes", default="inline,process,ray")
    parser.add_argument("--one", nargs=3, metavar=("MODE", "BATCH", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        mode, batch, out = args.one
        print(json.dumps(run_mode(mode, Path(batch), Path(out))))
        return

    modes = [m for m in args.modes.split(",") if m]
    with tempfile.TemporaryDirectory(prefix="scale-") as folder:
        root = Path(folder)
        print(f"making {args.clips} clips of {args.seconds} s (320 x 240)")
        make_batch(root / "batch", args.clips, args.seconds)
        rows = []
        for mode in modes:
            environment = dict(os.environ, RAY_TMPDIR=str(root / "ray"), OMP_NUM_THREADS="1")
            (root / "ray").mkdir(exist_ok=True)
            done = subprocess.run(
                [sys.executable, __file__, "--one", mode, str(root / "batch"), str(root / f"out-{mode}")],
                capture_output=True, text=True, env=environment,
            )
            if done.returncode != 0:
                print(f"{mode}: failed\n{done.stderr[-3000:]}", file=sys.stderr)
                continue
            rows.append(json.loads(done.stdout.strip().splitlines()[-1]))
            row = rows[-1]
            print(
                f"{mode:8s} {row['workers']} worker(s): {row['seconds']:7.1f} s, {row['clips_per_hour']:7.1f} clips/h, "
                f"peak worker {row['peak_worker_rss_mb']:.0f} MB, load {row['load_average_before']} -> {row['load_average_after']}"
            )
    base = next((r for r in rows if r["mode"] == "inline"), None)
    for row in rows:
        if base is not None:
            row["efficiency"] = round(row["clips_per_hour"] / base["clips_per_hour"] / row["workers"], 2)
            row["release_matches_inline"] = row["release_sha256"] == base["release_sha256"]
    print(json.dumps({"cpus": os.cpu_count(), "modes": rows}))


if __name__ == "__main__":
    main()
