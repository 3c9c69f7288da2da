"""Fit accuracy over a generated suite of anny subjects, poses, distances and scale cues.

Each clip is rendered (textured room, skin and clothes), run through the real keypoint detector
(by default the keypoint stage's default, MediaPipe multi-person with follow crops; ``--detector
blazepose`` for the legacy single-person graph) and fitted under each cue setting: keypoints only
(as the paper), roster age, and calibrated camera + floor. ``--oracle-2d`` fits the true 2D
keypoints instead (every point, confidence 1): the gap between the two runs is what the detector
costs, the rest is the fit's own error. Prints a table and, as the last line, one JSON object
{"<cue>": {"<age group>": {"pa_mpjpe_mm", "mpjpe_mm", "aphd_pct", "ahd_m", "pck05", "pck10", "clips"}}}.
Targets: PA-MPJPE <= 30 mm for every age group; |APHD| <= 3 % with camera + floor; <= 8 % with
roster age alone.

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


def run_clip(body, detector, age, action, distance, z, frames, config, oracle_2d=False):
    import torch

    from anonymizer.demo.synth import SynthSpec, iter_frames, synth_calibration, who_height_param
    from anonymizer.fit.aionhmr import fit_track
    from anonymizer.fit.cues import SubjectPrior
    from anonymizer.fit.losses import project
    from anonymizer.metrics.height import ahd_m, aphd_pct
    from anonymizer.metrics.pose import BODY_JOINTS, mpjpe_mm, pa_mpjpe_mm, pck

    # Subjects as tall as the WHO median for their age (anny's average-height child is taller),
    # shifted by +-0.5 SD between the two distances, so heights vary as in a real cohort.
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
    for cue in CUES:
        kwargs = {}
        if cue == "roster_age":
            kwargs["prior"] = SubjectPrior(age_months=age * 12)
        if cue == "camera_floor":
            kwargs["floor"] = calibration.floor_in_camera()
        fit = fit_track(body, camera, keypoints, config, **kwargs)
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
        }
    return {"detected": len(observed), "results": results}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=6, help="frames per clip")
    parser.add_argument("--quick", action="store_true", help="one pose and one distance per age group")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--detector", choices=("stage", "blazepose"), default="stage", help="the keypoint stage's default detector, or the legacy single-person graph")
    parser.add_argument("--oracle-2d", action="store_true", help="fit the true 2D keypoints instead of detections")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.body.anny_model import AnnyBody
    from anonymizer.fit.config import FitConfig
    from anonymizer.detect.config import DetectorKind
    from anonymizer.detect.registry import create_detector
    from anonymizer.keypoints.config import KeypointsConfig

    body = AnnyBody()
    config = FitConfig()
    per_cue: dict[str, dict[str, list[dict]]] = {c: {g: [] for g in SUITE} for c in CUES}
    started = time.perf_counter()
    print(f"{'group':<8} {'pose':<8} {'dist':>5} {'det':>4}  " + "  ".join(f"{c:>26}" for c in CUES))
    keypoints_config = KeypointsConfig() if args.detector == "stage" else KeypointsConfig(detector=DetectorKind.MEDIAPIPE_BLAZEPOSE)
    print(f"2D input: {'true keypoints (oracle)' if args.oracle_2d else keypoints_config.detector.value}")
    with create_detector(keypoints_config) as detector:
        for group, (age, poses, distances) in SUITE.items():
            for pose in poses[:1] if args.quick else poses:
                for k, distance in enumerate(distances[:1] if args.quick else distances):
                    clip = run_clip(body, detector, age, pose, distance, (-0.5, 0.5)[k % 2], args.frames, config, args.oracle_2d)
                    if clip is None:
                        print(f"{group:<8} {pose:<8} {distance:5.1f}    0  (person not detected; clip left out)")
                        continue
                    cells = []
                    for cue in CUES:
                        r = clip["results"][cue]
                        per_cue[cue][group].append(r)
                        cells.append(f"PA {r['pa_mpjpe_mm']:5.1f} APHD {r['aphd_pct']:+6.1f}% PCK {r['pck10']:.2f}")
                    print(f"{group:<8} {pose:<8} {distance:5.1f} {clip['detected']:4d}  " + "  ".join(f"{c:>26}" for c in cells))
    summary: dict[str, dict[str, dict[str, float]]] = {}
    for cue in CUES:
        summary[cue] = {}
        for group, rows in per_cue[cue].items():
            if not rows:
                continue
            summary[cue][group] = {k: round(float(np.mean([r[k] for r in rows])), 3) for k in ("pa_mpjpe_mm", "mpjpe_mm", "aphd_pct", "ahd_m", "pck05", "pck10")}
            summary[cue][group]["clips"] = len(rows)
    print(f"\n{'cue':<13} {'group':<8} {'PA-MPJPE':>9} {'MPJPE':>7} {'APHD %':>7} {'AHD m':>6} {'PCK05':>6} {'PCK10':>6}")
    for cue, groups in summary.items():
        for group, m in groups.items():
            print(f"{cue:<13} {group:<8} {m['pa_mpjpe_mm']:9.1f} {m['mpjpe_mm']:7.1f} {m['aphd_pct']:+7.2f} {m['ahd_m']:6.3f} {m['pck05']:6.2f} {m['pck10']:6.2f}")
    print(f"({time.perf_counter() - started:.0f} s)")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
