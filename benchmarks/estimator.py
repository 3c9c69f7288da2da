"""Keypoint estimator speed and accuracy: milliseconds per person on one CPU core, and per age
group, on synthetic subjects it never saw, the mean, SD and worst |height error| %, the age
error and the share of true heights within +-2 reported SD (the card's metrics, re-measured).

    .venv/bin/python benchmarks/estimator.py [--subjects 400] [--repeats 200]

Target: <= 2 ms per person on one core. The last line is one JSON object
{"ms_per_person_window4", "ms_per_person_frame1", "ms_per_person_track100", "groups": {...}}.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--subjects", type=int, default=400)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--seed", type=int, default=31337)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    from anonymizer.estimate.augment import corrupt
    from anonymizer.estimate.model import KeypointEstimator
    from anonymizer.estimate.synthetic import generate
    from anonymizer.estimate.train import AGE_GROUPS, TrainConfig, Windows, group_metrics, predict

    estimator = KeypointEstimator.load()
    data = generate(args.subjects, windows_per_subject=1, frames=4, seed=args.seed)
    points, _ = corrupt(torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal), torch.Generator().manual_seed(args.seed))
    points = points.numpy()
    timings = {}
    for name, frames in (("window4", 4), ("frame1", 1), ("track100", 100)):
        sample = np.concatenate([points[0]] * 25)[:frames] if frames > 4 else points[0, :frames]
        estimator.estimate(sample)  # warm-up
        started = time.perf_counter()
        for i in range(args.repeats):
            estimator.estimate(sample)
        timings[f"ms_per_person_{name}"] = round((time.perf_counter() - started) / args.repeats * 1000, 3)
    windows = Windows.synthetic(data)
    config = TrainConfig(**estimator.meta["train_config"])
    prediction = predict(estimator.net, windows, estimator.target_scaling, config, seed=args.seed)
    groups = group_metrics(prediction, windows.targets.numpy(), estimator.meta["sd_calibration"])
    print(f"{'group':<9} {'subjects':>8} {'|H| %':>6} {'SD':>5} {'worst':>6} {'age MAE y':>9} {'in 2SD':>6}")
    for name, _ in AGE_GROUPS:
        if name in groups:
            g = groups[name]
            print(f"{name:<9} {g['subjects']:8d} {g['height_abs_err_pct']:6.1f} {g['height_abs_err_pct_sd']:5.1f} {g['height_abs_err_pct_worst']:6.1f} {g['age_mae_years']:9.1f} {g['height_within_2sd']:6.2f}")
    print(", ".join(f"{k} {v} ms" for k, v in timings.items()) + " (one thread)")
    print(json.dumps({**timings, "groups": groups}))


if __name__ == "__main__":
    main()
