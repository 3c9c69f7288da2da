"""Fit speed: a 300-frame single-person clip on 2 CPU threads.

The keypoints are the projections (plus 2 px noise) of an anny child walking in place, so the
figure measures the fit alone. Prints the default pipeline's frames/s, the paper configuration's
seconds per frame (pipelines/aionhmr-a.toml, timed on a 30-frame slice and scaled), and the peak
resident memory; the last line is one JSON object:
{"fit_fps": .., "paper_config_s_per_frame": .., "peak_rss_mb": ..}

    .venv/bin/python benchmarks/fit_speed.py [--frames 300] [--threads 2] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import math
import resource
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
        joints = body(pheno, orient, transl, pose)["keypoints"]
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    uv = uv + 2.0 * torch.randn(uv.shape, generator=g)
    return torch.cat([uv, torch.full((frames, 23, 1), 0.9)], dim=-1).numpy()


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--paper-frames", type=int, default=30)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.body.anny_model import AnnyBody
    from anonymizer.fit.aionhmr import default_camera, fit_sequence
    from anonymizer.pipeline.config import load_pipeline

    default = load_pipeline(REPO / "pipelines" / "default.toml").fit.model_copy(update={"device": args.device})
    paper = load_pipeline(REPO / "pipelines" / "aionhmr-a.toml").fit.model_copy(update={"device": args.device})
    body = AnnyBody(device=args.device)
    camera = default_camera(640, 480, default)
    keypoints = walking_keypoints(body, camera, args.frames)
    print(f"fitting {args.frames} frames on {args.threads} thread(s), device {args.device}")

    fit_sequence(body, camera, keypoints[:8], default.model_copy(update={"window_frames": 0}))  # warm-up
    started = time.perf_counter()
    pieces = list(fit_sequence(body, camera, keypoints, default))
    default_s = time.perf_counter() - started
    error = sum(float(p.error_px.sum()) for p in pieces) / args.frames
    print(f"default config: {default_s:.1f} s, {args.frames / default_s:.1f} frames/s, mean 2D error {error:.2f} px")

    started = time.perf_counter()
    list(fit_sequence(body, camera, keypoints[: args.paper_frames], paper))
    paper_s = (time.perf_counter() - started) / args.paper_frames
    print(f"paper config (pipelines/aionhmr-a.toml): {paper_s:.2f} s per frame (timed on {args.paper_frames} frames)")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"fit_fps": round(args.frames / default_s, 2), "paper_config_s_per_frame": round(paper_s, 3), "peak_rss_mb": round(peak, 1)}))


if __name__ == "__main__":
    main()
