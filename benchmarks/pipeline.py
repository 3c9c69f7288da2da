"""Pipeline benchmark: the demo clip through every stage, frames/s and peak memory per stage.

Runs the units in this process (inline executor) so that one sampler sees every stage's memory.
The last line printed is one JSON object with keys ingest_fps, keypoints_fps, track_fps,
fit_fps, render_fps, total_fps and peak_rss_mb (and the per-stage peaks).

    .venv/bin/python benchmarks/pipeline.py [--seconds 4] [--width 1280 --height 720] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path


def _rss_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


class PeakSampler:
    """Samples this process's resident memory every 20 ms; peak per stage."""

    def __init__(self):
        self.current = "setup"
        self.peaks: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self):
        while not self._stop.is_set():
            rss = _rss_mb()
            self.peaks[self.current] = max(self.peaks.get(self.current, 0.0), rss)
            time.sleep(0.02)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    # ProgressSink
    def start(self, stage: str, total: int) -> None:
        self.current = stage

    def advance(self, stage: str, n: int) -> None:
        pass

    def finish(self, stage: str) -> None:
        self.current = "report"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=720)
    parser.add_argument("--action", default="wave")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.demo.job import write_demo_roster
    from anonymizer.demo.synth import SynthSpec, synthesize_clip
    from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
    from anonymizer.pipeline.runner import run_pipeline

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        spec = SynthSpec(action=args.action, seconds=args.seconds, width=args.width, height=args.height)
        source = root / "private" / "bench.mp4"
        source.parent.mkdir(parents=True)
        started = time.perf_counter()
        synthesize_clip(spec, source, root / "private" / "truth.json")
        print(f"synthesised {spec.seconds:g} s at {spec.width}x{spec.height} in {time.perf_counter() - started:.1f} s")
        config = PipelineConfig(executor=ExecutorConfig(kind="inline", threads_per_worker=args.threads))
        secret = b"benchmark-secret-0123456789abcdef"
        # The demo's roster and override, so the release gate lets the child through and the
        # package stage does its real work.
        cues = write_demo_roster(root / "private", source, secret, spec)
        with PeakSampler() as sampler:
            started = time.perf_counter()
            result = run_pipeline(config, [source], root / "out", root / "private", secret, progress=sampler, fit_cues=cues)
            total_s = time.perf_counter() - started
        if result.failures:
            raise SystemExit(f"pipeline failed: {result.failures}")
        n_frames = round(spec.seconds * spec.fps)
        figures = {}
        print(f"{'stage':<10} {'seconds':>8} {'frames/s':>9} {'peak RSS MB':>12}")
        for stage, stats in result.stages.items():
            fps = n_frames / stats.seconds if stats.seconds else float("inf")
            figures[f"{stage}_fps"] = round(fps, 2)
            print(f"{stage:<10} {stats.seconds:8.2f} {fps:9.2f} {sampler.peaks.get(stage, 0.0):12.0f}")
        figures["total_fps"] = round(n_frames / total_s, 2)
        figures["peak_rss_mb"] = round(max(sampler.peaks.values()), 1)
        figures["stage_peak_rss_mb"] = {k: round(v, 1) for k, v in sampler.peaks.items()}
        figures["frames"] = n_frames
        figures["resolution"] = f"{spec.width}x{spec.height}"
        print(f"total {total_s:.1f} s for {n_frames} frames")
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
