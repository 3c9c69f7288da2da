"""Does the fit correct the detector? PCK of the fit's projected keypoints against the detector's.

Synthetic anny clips (true 3D joints and their projections, no rendering) get detector-like
errors: 1.5 px jitter everywhere and, in a share of the frames (``--error-rate``), one gross error
each, drawn evenly from: left and right exchanged over the whole body; the legs exchanged; an arm
(elbow and wrist) snapped to a person beside for two frames; a wrist thrown off for one frame.
Each clip is fitted as the fit stage does (no roster, no camera, no estimator: the fixed start)
twice: with the screening and reweighting of :mod:`anonymizer.fit.screening`, and trusting every
detection (``temporal_outlier_scale``, ``swap_min_gain`` and ``reweight_rounds`` 0). PCK is on
the 12 body joints, normalised by the true box's larger side.

    .venv/bin/python benchmarks/fit_vs_detector.py [--quick] [--frames 24] [--actions walk,sit] [--seeds 2]

Target: the fit's PCK beats the detector's. The last line is one JSON object {"clips": [...],
"mean": {"detector_pck05", "fit_pck05", "trusting_pck05", "detector_pck10", "fit_pck10",
"trusting_pck10"}}. The real-image counterpart is benchmarks/real_images.py.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from anonymizer.fit.screening import MIRROR

ACTIONS = ("walk", "sit", "arms_up", "crawl")
FPS = (25.0, 25.0 / 3)  # video, and a low-rate clip (the real toddler clip runs at 7.6 fps)
AGES = {"walk": 4.0, "sit": 1.5, "arms_up": 6.0, "crawl": 1.0}


def inject_errors(true2d: np.ndarray, rng: np.random.Generator, rate: float) -> tuple[np.ndarray, dict[str, int]]:
    """(T, 23, 3) detections of (T, 23, 2) true pixels, confidence 0.9, with gross errors in about
    ``rate`` of the frames; also how many of each kind were injected."""
    frames = len(true2d)
    size = float((true2d.max(1) - true2d.min(1)).max())
    det = true2d + rng.normal(0, 1.5, true2d.shape)
    counts = {"body_swap": 0, "leg_swap": 0, "arm_snap": 0, "wrist_jump": 0}
    legs = list(range(13, 23))
    for t in range(frames):
        if rng.random() >= rate:
            continue
        kind = list(counts)[int(rng.integers(4))]
        counts[kind] += 1
        if kind == "body_swap":
            det[t] = det[t][list(MIRROR)]
        elif kind == "leg_swap":
            det[t, legs] = det[t][[MIRROR[k] for k in legs]]
        elif kind == "arm_snap":
            side = int(rng.integers(2))
            det[t : t + 2, [7 + side, 9 + side]] += (0.45 * size * rng.choice([-1, 1]), 0.05 * size)
        else:
            det[t, 9 + int(rng.integers(2))] += rng.normal(0, 0.3 * size, 2)
    return np.concatenate([det, np.full((frames, 23, 1), 0.9)], -1), counts


def run_clip(body, action: str, fps: float, seed: int, frames: int, rate: float) -> dict:
    import torch

    from anonymizer.demo.synth import SynthSpec, synthesize_truth
    from anonymizer.fit.aionhmr import fit_sequence
    from anonymizer.fit.config import FitConfig
    from anonymizer.fit.losses import project
    from anonymizer.metrics.pose import BODY_JOINTS, pck

    spec = SynthSpec(age_years=AGES[action], action=action, distance_m=3.0, seconds=frames / fps, fps=fps, width=640, height=480, seed=seed)
    truth = synthesize_truth(spec)
    camera = truth.camera
    true2d = np.array([f.keypoints2d for f in truth.frames])
    boxes = np.concatenate([true2d.min(1), true2d.max(1)], 1)
    det, counts = inject_errors(true2d, np.random.default_rng(seed), rate)
    joints = list(BODY_JOINTS)
    row = {"action": action, "fps": round(fps, 2), "seed": seed, "frames": len(true2d), "injected": counts}
    for th in (0.05, 0.1):
        row[f"detector_pck{int(th * 100):02d}"] = pck(det[:, joints, :2], true2d[:, joints], boxes, th)
    config = FitConfig(estimator="none")
    for name, cfg in (("fit", config), ("trusting", config.model_copy(update={"temporal_outlier_scale": 0.0, "swap_min_gain": 0.0, "reweight_rounds": 0}))):
        started = time.perf_counter()
        fit = next(iter(fit_sequence(body, camera, det, cfg)))
        row[f"{name}_s"] = round(time.perf_counter() - started, 1)
        uv = project(torch.as_tensor(fit.joints3d), camera.fx, camera.fy, camera.cx, camera.cy).numpy()
        for th in (0.05, 0.1):
            row[f"{name}_pck{int(th * 100):02d}"] = pck(uv[:, joints], true2d[:, joints], boxes, th)
        if name == "fit":
            row["observed_share"] = float(fit.joints_observed[:, joints].mean())
    return row


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--error-rate", type=float, default=0.3, help="share of frames with one gross error")
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--actions", default=",".join(ACTIONS), help="comma-separated synthetic actions")
    parser.add_argument("--quick", action="store_true", help="walk and sit at both frame rates, one seed")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.body.registry import load_body_model

    body = load_body_model("anny")
    actions = ("walk", "sit") if args.quick else tuple(args.actions.split(","))
    seeds = range(1 if args.quick else args.seeds)
    rows = []
    print(f"{'action':<8} {'fps':>5} {'seed':>4} {'det PCK05/10':>13} {'fit PCK05/10':>13} {'trusting':>11} {'fit s':>6}")
    for action in actions:
        for fps in FPS:
            for seed in seeds:
                r = run_clip(body, action, fps, seed, args.frames, args.error_rate)
                rows.append(r)
                print(f"{action:<8} {r['fps']:>5} {seed:>4} {r['detector_pck05']:.2f}/{r['detector_pck10']:.2f}"
                      f"{'':>4} {r['fit_pck05']:.2f}/{r['fit_pck10']:.2f}{'':>4} {r['trusting_pck05']:.2f}/{r['trusting_pck10']:.2f} {r['fit_s']:>6}", flush=True)  # fmt: skip
    keys = ("detector_pck05", "fit_pck05", "trusting_pck05", "detector_pck10", "fit_pck10", "trusting_pck10")
    mean = {k: round(float(np.mean([r[k] for r in rows])), 3) for k in keys}
    print(f"\nmean PCK@0.05 detector {mean['detector_pck05']} fit {mean['fit_pck05']} (trusting {mean['trusting_pck05']}); "
          f"PCK@0.1 detector {mean['detector_pck10']} fit {mean['fit_pck10']} (trusting {mean['trusting_pck10']})")  # fmt: skip
    print(json.dumps({"clips": rows, "mean": mean}))


if __name__ == "__main__":
    main()
