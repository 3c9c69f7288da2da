"""Fit speed: a 300-frame single-person clip, on the threads this process's CPUs allow.

The keypoints are the projections (plus 2 px noise) of an anny child walking in place, so the
figure measures the fit alone. Prints the default pipeline's frames/s, the paper configuration's
seconds per frame (pipelines/aionhmr-a.toml, timed on a 30-frame slice and scaled), and the peak
resident memory; the last line is one JSON object:
{"fit_fps": .., "paper_config_s_per_frame": .., "peak_rss_mb": .., "threads": ..}

``--contend N`` times the fit again while N CPU-bound processes compete for the same CPUs,
alternating quiet and contended runs ``--rounds`` times so that a change of the machine's
background load hits both alike, and adds the medians and their ratio to the JSON
(``fit_fps_quiet``, ``fit_fps_contended``, ``contention_slowdown``). Threads and the OpenMP wait
policy are what a pipeline worker uses (anonymizer.core.threads); ``--spin-wait`` keeps OpenMP's
spinning default, as before workers set it, for comparison.

    .venv/bin/python benchmarks/fit_speed.py [--frames 300] [--threads N] [--device cpu] [--contend 1]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import resource
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def walking_keypoints(body, camera, frames: int, seed: int = 0):
    import torch

    from anonymizer.body.anny_model import POSE_BONES, years_to_age_param
    from anonymizer.fit.losses import project

    g = torch.Generator().manual_seed(seed)
    pheno = torch.tensor([[0.5, float(years_to_age_param(torch.tensor(6.0))), 0.5, 0.5, 0.5, 0.5]])
    t = torch.arange(frames, dtype=torch.float32) / 25.0
    swing = torch.sin(2 * math.pi * t)
    pose = torch.zeros(frames, len(POSE_BONES), 3)
    pose[:, POSE_BONES.index("upperleg01.L"), 0] = -0.4 * swing
    pose[:, POSE_BONES.index("upperleg01.R"), 0] = 0.4 * swing
    pose[:, POSE_BONES.index("lowerleg01.L"), 0] = 0.5 * torch.relu(swing)
    pose[:, POSE_BONES.index("lowerleg01.R"), 0] = 0.5 * torch.relu(-swing)
    pose[:, POSE_BONES.index("upperarm01.L"), 1] = 0.6
    pose[:, POSE_BONES.index("upperarm01.R"), 1] = -0.6
    orient = body.camera_facing_orient(frames)
    transl = torch.zeros(frames, 3)
    transl[:, 0] = 0.3 * torch.sin(0.5 * t)
    transl[:, 2] = 3.0
    with torch.no_grad():
        joints = body.pose(pheno, orient, transl, pose).keypoints
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    uv = uv + 2.0 * torch.randn(uv.shape, generator=g)
    return torch.cat([uv, torch.full((frames, 23, 1), 0.9)], dim=-1).numpy()


def _spin() -> None:
    """A competing CPU-bound process: it never sleeps, like another job's compute thread."""
    while True:
        pass


@contextlib.contextmanager
def competing(processes: int):
    context = multiprocessing.get_context("spawn")
    spinners = [context.Process(target=_spin, daemon=True) for _ in range(processes)]
    for spinner in spinners:
        spinner.start()
    time.sleep(0.5)  # let them start spinning before the clock starts
    try:
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.join()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--threads", type=int, default=None, help="default: the usable CPUs (affinity, cgroup quota)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--paper-frames", type=int, default=30)
    parser.add_argument("--contend", type=int, default=0, metavar="N", help="also time the fit beside N competing CPU-bound processes")
    parser.add_argument("--rounds", type=int, default=2, help="quiet/contended pairs with --contend")
    parser.add_argument("--spin-wait", action="store_true", help="leave OpenMP's waiting threads spinning (the old behaviour)")
    args = parser.parse_args()

    from anonymizer.core.threads import plan_threads, thread_environment

    threads = plan_threads(1, args.threads).threads
    environment = thread_environment(threads)
    if args.spin_wait:
        environment.pop("OMP_WAIT_POLICY")
    os.environ.update(environment)  # before torch loads OpenMP, as a pipeline worker does
    import torch

    torch.set_num_threads(threads)
    from anonymizer.body.registry import load_body_model
    from anonymizer.fit.aionhmr import default_camera, fit_sequence
    from anonymizer.pipeline.config import load_pipeline

    default = load_pipeline(REPO / "pipelines" / "default.toml").fit.model_copy(update={"device": args.device})
    paper = load_pipeline(REPO / "pipelines" / "aionhmr-a.toml").fit.model_copy(update={"device": args.device})
    body = load_body_model("anny", device=args.device)
    camera = default_camera(640, 480, default)
    keypoints = walking_keypoints(body, camera, args.frames)
    wait = "spinning" if args.spin_wait else "passive"
    print(f"fitting {args.frames} frames on {threads} thread(s) ({wait} OpenMP wait), device {args.device}, load average {os.getloadavg()[0]:.1f}")

    fit_sequence(body, camera, keypoints[:8], default.model_copy(update={"window_frames": 0}))  # warm-up

    def timed_fit() -> tuple[float, float]:
        started = time.perf_counter()
        pieces = list(fit_sequence(body, camera, keypoints, default))
        seconds = time.perf_counter() - started
        return args.frames / seconds, sum(float(p.error_px.sum()) for p in pieces) / args.frames

    fps, error = timed_fit()
    print(f"default config: {args.frames / fps:.1f} s, {fps:.1f} frames/s, mean 2D error {error:.2f} px")
    figures = {"fit_fps": round(fps, 2)}
    if args.contend:
        quiet, contended = [fps], []
        for round_ in range(args.rounds):
            with competing(args.contend):
                contended.append(timed_fit()[0])
            if round_ + 1 < args.rounds:
                quiet.append(timed_fit()[0])
            print(f"round {round_ + 1}: quiet {quiet[-1]:.1f} frames/s, beside {args.contend} competing process(es) {contended[-1]:.1f} frames/s")
        figures.update(
            fit_fps_quiet=round(statistics.median(quiet), 2),
            fit_fps_contended=round(statistics.median(contended), 2),
            contention_slowdown=round(statistics.median(quiet) / statistics.median(contended), 2),
            competing_processes=args.contend,
        )

    started = time.perf_counter()
    list(fit_sequence(body, camera, keypoints[: args.paper_frames], paper))
    paper_s = (time.perf_counter() - started) / args.paper_frames
    print(f"paper config (pipelines/aionhmr-a.toml): {paper_s:.2f} s per frame (timed on {args.paper_frames} frames)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    figures.update(paper_config_s_per_frame=round(paper_s, 3), peak_rss_mb=round(peak, 1), threads=threads, openmp_wait=wait)
    figures["load_average_1m"] = round(os.getloadavg()[0], 1)  # other work on the machine: these figures are relative to it
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
