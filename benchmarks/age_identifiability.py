"""What keypoints can tell of age past six: the shipped estimator per age band, and a probe.

Two measurements on synthetic anny subjects the estimator never saw (every posture, the WHO
heights off the median), one window of four frames each:

1. The shipped estimator, per age band: median estimated age, signed and mean |height error| %,
   mean P(adult). Run once on the points where MediaPipe marks them with detector-like noise
   (the shipped detector map, as in training) and once on anny's exact projected keypoints.
2. A probe: a fresh two-layer network trained here, on this script's own subjects aged 6 to 80,
   to tell adults (18 and older) from 6-17-year-olds from the estimator's input features, with
   exact keypoints and with the detector's map and noise. Its held-out accuracy against the
   share of the larger class says how much the keypoints carry: if a network trained for nothing
   else cannot separate them, no estimator of keypoints can.

    .venv/bin/python benchmarks/age_identifiability.py [--subjects 8000] [--test 1500] [--epochs 150]

The last line is one JSON object {"estimator": {"noisy": {band: {...}}, "exact": {...}},
"probe": {"exact": {"accuracy", "chance"}, "noisy": {...}}}.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

BANDS = ((0, 2), (2, 6), (6, 12), (12, 18), (18, 30), (30, 50), (50, 80))


def _points(data, strength: float, seed: int):
    import torch

    from anonymizer.estimate.augment import corrupt
    from anonymizer.estimate.detector_map import load_shipped_map

    detector_map = load_shipped_map() if strength > 0 else None
    points, _ = corrupt(torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal), torch.Generator().manual_seed(seed), strength=strength, detector_map=detector_map)
    return points


def estimator_bands(estimator, data, points) -> dict:
    rows = np.array([(e.age_years, e.height_m, e.adult_probability) for e in (estimator.estimate(points[i].numpy()) for i in range(len(data)))])
    out = {}
    for lo, hi in BANDS:
        sel = (data.age_years >= lo) & (data.age_years < hi)
        if not sel.any():
            continue
        error = (rows[sel, 1] - data.height_m[sel]) / data.height_m[sel] * 100
        out[f"{lo}-{hi}"] = {
            "subjects": int(sel.sum()),
            "median_estimated_age_years": round(float(np.median(rows[sel, 0])), 1),
            "height_signed_err_pct": round(float(error.mean()), 1),
            "height_abs_err_pct": round(float(np.abs(error).mean()), 1),
            "mean_p_adult": round(float(rows[sel, 2].mean()), 2),
        }
    return out


def probe(train, test, strength: float, epochs: int, seed: int, min_confidence: float) -> dict:
    """Held-out accuracy of a network trained to tell adults from 6-17-year-olds, from the
    estimator's own input features (points under ``min_confidence`` missing, as it reads them)."""
    import torch

    from anonymizer.estimate.features import normalise

    torch.manual_seed(seed)

    def xy(data, offset):
        features = normalise(_points(data, strength, seed + offset), min_confidence).reshape(len(data), -1).float()
        older = torch.as_tensor(data.age_years >= 6.0)
        return features[older], torch.as_tensor(data.age_years[older.numpy()] >= 18.0).float()

    x, y = xy(train, 1)
    x_test, y_test = xy(test, 2)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 1))
    optimiser = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4)
    for _ in range(epochs):
        order = torch.randperm(len(x))
        for start in range(0, len(x), 256):
            batch = order[start : start + 256]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x[batch])[:, 0], y[batch])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    with torch.no_grad():
        accuracy = float(((net(x_test)[:, 0] > 0).float() == y_test).float().mean())
    share = float(y_test.mean())
    return {"accuracy": round(accuracy, 3), "chance": round(max(share, 1 - share), 3), "train": len(x), "test": len(x_test)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--subjects", type=int, default=8000, help="probe training subjects (all ages; those 6 and older are used)")
    parser.add_argument("--test", type=int, default=1500, help="held-out subjects (also the estimator's)")
    parser.add_argument("--epochs", type=int, default=150)
    parser.add_argument("--seed", type=int, default=4242)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    from anonymizer.estimate.model import KeypointEstimator
    from anonymizer.estimate.synthetic import generate

    estimator = KeypointEstimator.load()
    test = generate(args.test, windows_per_subject=1, frames=4, seed=args.seed + 1)
    result: dict = {"estimator": {}, "probe": {}}
    for name, strength in (("noisy", 1.0), ("exact", 0.0)):
        bands = result["estimator"][name] = estimator_bands(estimator, test, _points(test, strength, args.seed + 3))
        print(f"shipped estimator, {'detector map and noise' if strength else 'exact keypoints'}:")
        print(f"{'years':<7} {'n':>5} {'est. age':>8} {'H signed %':>10} {'|H| %':>6} {'P(adult)':>8}")
        for band, m in bands.items():
            print(f"{band:<7} {m['subjects']:5d} {m['median_estimated_age_years']:8.1f} {m['height_signed_err_pct']:+10.1f} {m['height_abs_err_pct']:6.1f} {m['mean_p_adult']:8.2f}")
    train = generate(args.subjects, windows_per_subject=1, frames=4, seed=args.seed)
    for name, strength in (("exact", 0.0), ("noisy", 1.0)):
        result["probe"][name] = probe(train, test, strength, args.epochs, args.seed, estimator.min_confidence)
        r = result["probe"][name]
        print(f"probe, adults against 6-17-year-olds, {name} keypoints: held-out accuracy {r['accuracy']:.3f} (chance {r['chance']:.3f}; {r['train']} trained, {r['test']} held out)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
