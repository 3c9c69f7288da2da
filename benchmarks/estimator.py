"""Keypoint estimator speed and accuracy: milliseconds per person on one CPU core, and per age
group, on synthetic subjects it never saw, the mean, SD and worst |height error| %, the age
error and the share of true heights within +-2 reported SD (the card's metrics, re-measured).

    .venv/bin/python benchmarks/estimator.py [--subjects 400] [--repeats 200] [--rendered 300]

The synthetic subjects' points go through the shipped detector map (as in training) and
detector-like noise. ``--rendered N`` also renders N other subjects (skin, clothes, backdrop) and
runs the keypoint stage's real MediaPipe detector on them: the estimate from its detections,
one frame each, is the figure that says how the estimator reads a real detector (subjects found
by the detector only).

Target: <= 2 ms per person on one core. The last line is one JSON object
{"ms_per_person_window4", "ms_per_person_frame1", "ms_per_person_track100", "groups": {...},
"tracks": {...} (40-frame tracks, pooled against averaged windows), "rendered_groups": {...}
(with --rendered)}.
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
    parser.add_argument("--rendered", type=int, default=0, help="also this many rendered subjects through the real detector")
    parser.add_argument("--tracks", type=int, default=160, help="synthetic 40-frame tracks: the windows' readings pooled against averaged")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    from anonymizer.estimate.augment import corrupt
    from anonymizer.estimate.detector_map import load_shipped_map
    from anonymizer.estimate.model import KeypointEstimator
    from anonymizer.estimate.synthetic import generate
    from anonymizer.estimate.train import AGE_GROUPS, TrainConfig, Windows, group_metrics, predict

    estimator = KeypointEstimator.load()
    data = generate(args.subjects, windows_per_subject=1, frames=4, seed=args.seed)
    detector_map = load_shipped_map()
    points, _ = corrupt(torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal), torch.Generator().manual_seed(args.seed), detector_map=detector_map)
    points = points.numpy()
    timings = {}
    for name, frames in (("window4", 4), ("frame1", 1), ("track100", 100)):
        sample = np.concatenate([points[0]] * 25)[:frames] if frames > 4 else points[0, :frames]
        estimator.estimate(sample)  # warm-up
        started = time.perf_counter()
        for i in range(args.repeats):
            estimator.estimate(sample)
        timings[f"ms_per_person_{name}"] = round((time.perf_counter() - started) / args.repeats * 1000, 3)
    windows = Windows.synthetic(data, detector_map)
    config = TrainConfig(**estimator.meta["train_config"])
    prediction = predict(estimator.net, windows, estimator.target_scaling, config, seed=args.seed)
    groups = group_metrics(prediction, windows.targets.numpy(), estimator.meta["sd_calibration"])
    result = {**timings, "groups": groups}
    print("synthetic subjects, mapped points and detector-like noise, windows of 4 frames:")
    _table(groups, AGE_GROUPS)
    if args.tracks:
        result["tracks"] = _tracks(estimator, args.tracks, args.seed)
        print("synthetic 40-frame tracks (mapped points, real residuals shared in part): the windows pooled (the estimate) against averaged:")
        print(f"{'group':<9} {'tracks':>6} {'|H| % pooled':>12} {'averaged':>8} {'in 2SD pooled':>13} {'averaged':>8}")
        for name, g in result["tracks"].items():
            print(f"{name:<9} {g['tracks']:6d} {g['pooled_height_abs_err_pct']:12.1f} {g['averaged_height_abs_err_pct']:8.1f} {g['pooled_within_2sd']:13.2f} {g['averaged_within_2sd']:8.2f}")
    if args.rendered:
        result["rendered_groups"] = _rendered(estimator, config, args.rendered, args.seed)
        print("rendered subjects through the real detector (MediaPipe), one frame each:")
        _table(result["rendered_groups"], AGE_GROUPS)
    print(", ".join(f"{k} {v} ms" for k, v in timings.items()) + " (one thread)")
    print(json.dumps(result))


def _table(groups, age_groups) -> None:
    print(f"{'group':<9} {'subjects':>8} {'|H| %':>6} {'SD':>5} {'worst':>6} {'age MAE y':>9} {'in 2SD':>6}")
    for name, _ in age_groups:
        if name in groups:
            g = groups[name]
            print(f"{name:<9} {g['subjects']:8d} {g['height_abs_err_pct']:6.1f} {g['height_abs_err_pct_sd']:5.1f} {g['height_abs_err_pct_worst']:6.1f} {g['age_mae_years']:9.1f} {g['height_within_2sd']:6.2f}")


def _tracks(estimator, n: int, seed: int) -> dict:
    """Per age group, 40-frame tracks: |height error| % and the share within +-2 SD of the
    estimate (its windows pooled as evidence) and of its windows' readings averaged."""
    import torch

    from anonymizer.estimate.augment import corrupt
    from anonymizer.estimate.detector_map import load_shipped_map, load_shipped_residuals
    from anonymizer.estimate.model import mix_windows, pool_windows
    from anonymizer.estimate.synthetic import generate
    from anonymizer.estimate.train import AGE_GROUPS

    data = generate(n, windows_per_subject=1, frames=40, seed=seed + 2)
    points, _ = corrupt(
        torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal), torch.Generator().manual_seed(seed + 3), detector_map=load_shipped_map(),
        residuals=load_shipped_residuals(), posture=torch.as_tensor(data.posture.astype(np.int64)),
    )  # fmt: skip
    rows = {"pooled": ([], []), "averaged": ([], [])}
    for i in range(n):
        out = estimator.readings(points[i].numpy())
        for name, pool in (("pooled", pool_windows), ("averaged", mix_windows)):
            estimate = estimator.to_estimate(*pool(out["shape_mean"], out["shape_variance"]), torch.eye(3)[None], torch.zeros(1, 16, 3))
            truth = float(data.height_m[i])
            rows[name][0].append(abs(estimate.height_m - truth) / truth * 100)
            rows[name][1].append(abs(np.log(estimate.height_m / truth)) <= 2 * estimate.height_sd_m / estimate.height_m)
    groups, lower = {}, 0.0
    for name, upper in AGE_GROUPS:
        sel = (data.age_years >= lower) & (data.age_years < upper)
        lower = upper
        if sel.any():
            groups[name] = {"tracks": int(sel.sum())}
            for kind, (errors, inside) in rows.items():
                groups[name][f"{kind}_height_abs_err_pct"] = round(float(np.mean(np.array(errors)[sel])), 2)
                groups[name][f"{kind}_within_2sd"] = round(float(np.mean(np.array(inside)[sel])), 3)
    return groups


def _rendered(estimator, config, n: int, seed: int) -> dict:
    """Per age group metrics of the estimate from MediaPipe's detections of rendered subjects."""
    from anonymizer.body.registry import load_body_model
    from anonymizer.demo.detections import harvest_pairs
    from anonymizer.estimate.synthetic import generate
    from anonymizer.estimate.train import Windows, group_metrics, predict, shape_targets

    pairs = harvest_pairs(n, seed=seed + 1)
    truth = generate(n, windows_per_subject=1, frames=1, seed=seed + 1, body=load_body_model("anny"))  # the subjects harvest_pairs drew
    found = pairs.found
    windows = Windows(
        shape_targets(truth.phenotype[found], truth.height_m[found]),
        truth.global_orient[found],
        truth.body_pose[found],
        keypoints2d=pairs.detected[found][:, None].astype(np.float32),
        mask=np.ones((int(found.sum()), 1), dtype=bool),
    )
    prediction = predict(estimator.net, windows, estimator.target_scaling, config, seed=seed)
    return group_metrics(prediction, windows.targets.numpy(), estimator.meta["sd_calibration"])


if __name__ == "__main__":
    main()
