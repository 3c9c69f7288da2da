"""Fit accuracy over a generated suite of anny subjects, poses, distances and scale cues.

Each clip is rendered (textured room, skin and clothes), run through the real keypoint detector
(by default the keypoint stage's default, MediaPipe multi-person with follow crops; ``--detector
blazepose`` for the legacy single-person graph) and fitted under each cue setting: keypoints only
(the pipeline's default without roster or camera: the keypoint estimator's start and prior, and
the age starts), roster age, and calibrated camera + floor. ``--oracle-2d`` fits the true 2D
keypoints instead (every point, confidence 1): the gap between the two runs is what the detector
costs, the rest is the fit's own error.

Subjects are drawn off the WHO median: each age group's clips cycle through height z-scores
-2, +1.5, -1, +2, 0, -1.5, +1, +0.5 (so the roster's median height is not the truth), and the
table reports per-subject errors, not only signed means that cancel: mean, SD and worst
|height error| %, and the share of subjects whose true height lies within +-2 reported SD.
Prints a table and, as the last line, one JSON object {"<cue>": {"<age group>": {"pa_mpjpe_mm",
"mpjpe_mm", "aphd_pct", "height_abs_err_pct", "height_abs_err_pct_sd", "height_abs_err_pct_worst",
"within_2sd", "ahd_m", "pck05", "pck10", "clips"}}}.
Targets: PA-MPJPE <= 30 mm for every age group; mean |height error| <= 10 % with keypoints only,
<= 5 % with roster age, <= 3 % with camera + floor.

    .venv/bin/python benchmarks/fit_accuracy.py [--frames 6] [--quick] [--detector stage|blazepose] [--oracle-2d]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

SUITE = {
    # age group: (age in years, poses, distances in metres)
    "infant": (1.0, ("crawl", "sit"), (2.0, 3.0)),
    "toddler": (2.5, ("stand", "walk", "arms_up", "sit"), (2.5, 3.5)),
    "child": (8.0, ("stand", "walk", "arms_up", "sit"), (3.0, 4.5)),
    "adult": (30.0, ("stand", "walk", "arms_up", "sit"), (3.5, 5.0)),
}
CUES = ("keypoints", "roster_age", "camera_floor")
Z_SCORES = (-2.0, 1.5, -1.0, 2.0, 0.0, -1.5, 1.0, 0.5)
TARGET_HEIGHT_PCT = {"keypoints": 10.0, "roster_age": 5.0, "camera_floor": 3.0}


def run_clip(body, detector, estimator, age, action, distance, z, frames, config, oracle_2d=False):
    import torch

    from anonymizer.demo.synth import SynthSpec, iter_frames, synth_calibration, who_height_param
    from anonymizer.fit.aionhmr import fit_sequence
    from anonymizer.fit.cues import SubjectPrior
    from anonymizer.fit.losses import project
    from anonymizer.metrics.height import ahd_m, aphd_pct
    from anonymizer.metrics.pose import BODY_JOINTS, mpjpe_mm, pa_mpjpe_mm, pck

    # Subjects z SD off the WHO median for their age (anny's average-height child is taller).
    height_param = who_height_param(body, age, z)
    spec = SynthSpec(age_years=age, action=action, distance_m=distance, seconds=frames * 3 / 25, fps=25, width=640, height=480, seed=int(age * 10 + distance), height_param=height_param)
    calibration = synth_calibration(spec)
    camera = calibration.camera(spec.width, spec.height)
    observed, truths = [], []
    if hasattr(detector, "reset"):
        detector.reset()
    for image, truth in iter_frames(spec, list(range(0, frames * 3, 3))):
        if oracle_2d:
            observed.append(np.column_stack([np.asarray(truth.keypoints2d), np.ones(len(truth.keypoints2d))]))
            truths.append(truth)
            continue
        people = detector.detect(image)
        if people:
            # The subject is the only person in the clip: take the largest detection.
            largest = max(people, key=lambda p: (p.box[2] - p.box[0]) * (p.box[3] - p.box[1]))
            observed.append(np.asarray(largest.keypoints))
            truths.append(truth)
    if len(observed) < 2:
        return None
    keypoints = np.stack(observed)
    true3d = np.stack([np.asarray(t.joints3d) for t in truths])
    true2d = np.stack([np.asarray(t.keypoints2d) for t in truths])
    boxes = np.concatenate([true2d.min(1), true2d.max(1)], axis=1)

    from anonymizer.demo.synth import child_phenotype

    true_height = float(body.height(child_phenotype(spec))[0])
    results = {}
    estimate = estimator.estimate(keypoints) if estimator is not None else None
    for cue in CUES:
        kwargs = {}
        if cue == "roster_age":
            kwargs["prior"] = SubjectPrior(age_months=age * 12)
        if cue == "camera_floor":
            kwargs["floor"] = calibration.floor_in_camera()
        # What the fit stage runs: the estimate, and the age starts where no cue fixes the size.
        fit = next(iter(fit_sequence(body, camera, keypoints, config, estimate=estimate, **kwargs)))
        pred2d = project(torch.as_tensor(fit.joints3d), camera.fx * fit.focal_scale, camera.fy * fit.focal_scale, camera.cx, camera.cy).numpy()
        body_idx = list(BODY_JOINTS)
        results[cue] = {
            "pa_mpjpe_mm": pa_mpjpe_mm(fit.joints3d, true3d),
            "mpjpe_mm": mpjpe_mm(fit.joints3d, true3d),
            "aphd_pct": aphd_pct([fit.height_m], [true_height]),
            "ahd_m": ahd_m([fit.height_m], [true_height]),
            "pck05": pck(pred2d[:, body_idx], true2d[:, body_idx], boxes, 0.05),
            "pck10": pck(pred2d[:, body_idx], true2d[:, body_idx], boxes, 0.1),
            "height_sd_m": fit.height_sd_m,
            "height_abs_err_pct": abs(fit.height_m - true_height) / true_height * 100,
            "within_2sd": float(abs(fit.height_m - true_height) <= 2 * fit.height_sd_m),
            "z": z,
        }
    return {"detected": len(observed), "results": results}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=6, help="frames per clip")
    parser.add_argument("--quick", action="store_true", help="one pose and one distance per age group")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--detector", choices=("stage", "blazepose"), default="stage", help="the keypoint stage's default detector, or the legacy single-person graph")
    parser.add_argument("--oracle-2d", action="store_true", help="fit the true 2D keypoints instead of detections")
    parser.add_argument("--no-estimator", action="store_true", help="the fit without the keypoint estimator (fixed start at init_age_years)")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.body.registry import load_body_model
    from anonymizer.fit.config import FitConfig
    from anonymizer.detect.config import DetectorKind
    from anonymizer.detect.registry import create_detector
    from anonymizer.keypoints.config import KeypointsConfig

    body = load_body_model("anny")
    config = FitConfig(estimator="none") if args.no_estimator else FitConfig()
    from anonymizer.fit.stage import load_estimator

    estimator = load_estimator(config)
    per_cue: dict[str, dict[str, list[dict]]] = {c: {g: [] for g in SUITE} for c in CUES}
    started = time.perf_counter()
    print(f"{'group':<8} {'pose':<8} {'dist':>5} {'z':>4} {'det':>4}  " + "  ".join(f"{c:>27}" for c in CUES))
    print("H: APHD, the signed height error (true - fitted) / true, so + where the fit is too short; '!' where the truth lies outside +-2 reported SD")
    keypoints_config = KeypointsConfig() if args.detector == "stage" else KeypointsConfig(detector=DetectorKind.MEDIAPIPE_BLAZEPOSE)
    print(f"2D input: {'true keypoints (oracle)' if args.oracle_2d else keypoints_config.detector.value}")
    with create_detector(keypoints_config) as detector:
        for group, (age, poses, distances) in SUITE.items():
            for pose in poses[:1] if args.quick else poses:
                for distance in distances[:1] if args.quick else distances:
                    z = Z_SCORES[len(per_cue[CUES[0]][group]) % len(Z_SCORES)]
                    clip = run_clip(body, detector, estimator, age, pose, distance, z, args.frames, config, args.oracle_2d)
                    if clip is None:
                        print(f"{group:<8} {pose:<8} {distance:5.1f}    0  (person not detected; clip left out)")
                        continue
                    cells = []
                    for cue in CUES:
                        r = clip["results"][cue]
                        per_cue[cue][group].append(r)
                        cells.append(f"PA {r['pa_mpjpe_mm']:5.1f} H {r['aphd_pct']:+6.1f}%{'' if r['within_2sd'] else '!'} PCK {r['pck10']:.2f}")
                    print(f"{group:<8} {pose:<8} {distance:5.1f} {z:+4.1f} {clip['detected']:4d}  " + "  ".join(f"{c:>27}" for c in cells), flush=True)
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for cue in CUES:
        summary[cue] = {}
        for group, rows in per_cue[cue].items():
            if not rows:
                continue
            summary[cue][group] = {k: round(float(np.mean([r[k] for r in rows])), 3) for k in ("pa_mpjpe_mm", "mpjpe_mm", "aphd_pct", "height_abs_err_pct", "within_2sd", "ahd_m", "pck05", "pck10")}
            errors = [r["height_abs_err_pct"] for r in rows]
            summary[cue][group]["height_abs_err_pct_sd"] = round(float(np.std(errors)), 3)
            summary[cue][group]["height_abs_err_pct_worst"] = round(float(np.max(errors)), 3)
            summary[cue][group]["clips"] = len(rows)
    print(f"\n{'cue':<13} {'group':<8} {'PA-MPJPE':>9} {'MPJPE':>7} {'APHD %':>7} {'|H| %':>6} {'SD':>5} {'worst':>6} {'in2SD':>6} {'PCK05':>6} {'PCK10':>6}  target |H|")
    for cue, groups in summary.items():
        for group, m in groups.items():
            ok = "ok" if m["height_abs_err_pct"] <= TARGET_HEIGHT_PCT[cue] and m["pa_mpjpe_mm"] <= 30 else "MISSED"
            print(
                f"{cue:<13} {group:<8} {m['pa_mpjpe_mm']:9.1f} {m['mpjpe_mm']:7.1f} {m['aphd_pct']:+7.2f} {m['height_abs_err_pct']:6.2f} "
                f"{m['height_abs_err_pct_sd']:5.2f} {m['height_abs_err_pct_worst']:6.2f} {m['within_2sd']:6.2f} {m['pck05']:6.2f} {m['pck10']:6.2f}  "
                f"<= {TARGET_HEIGHT_PCT[cue]:.0f} % {ok}"
            )
    print(f"({time.perf_counter() - started:.0f} s)")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
