"""Real footage check: the pipeline's keypoint, track and fit stages on real images and videos.

Reads ``../shared/realdata`` (see its README: real infants, children and adults, with ground-truth
keypoints or known ages) when it exists, and skips cleanly when it does not: those files never
enter the repository, a fixture or a log. Each input runs as a steward's first run would: the
default detector, tracker and fit, no roster and no camera. Per person found it prints:

- found: whether a track matches each annotated person (OKS >= 0.3 on the labelled points);
- PCK@0.05 and PCK@0.1 of the detector and of the fit's projected keypoints against the ground
  truth (normaliser: the longest side of the box around the labelled points, as the README says);
- the fitted standing height against the range the README gives for the person's apparent age;
- the role proposed, with the estimator's confidence.

These few files are a check, not a training set: nothing is tuned to them.

    .venv/bin/python benchmarks/real_images.py [--data ../shared/realdata]

The last line is one JSON object: {"skipped": true} without the data, else {"people": [...],
"inside_range": n, "with_range": n, "fit_pck10_mean": x, "detector_pck10_mean": x}.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

# What the data's README says a good result is: (label, relative path, expected people with a
# standing-height range in metres, or None where the README gives none).
EXPECTED = (
    ("nycu-infant-375", "images/Train_000_00000375.jpg", [(0.50, 0.80)]),
    ("nycu-infant-525", "images/Train_000_00000525.jpg", [(0.50, 0.80)]),
    ("nycu-infant-925", "images/Train_000_00000925.jpg", [(0.50, 0.80)]),
    ("youth-baseball", "images/youth_baseball_coco_000000196141.jpg", None),
    ("girl-sitting-7y", "images/girl_sitting_example2.png", [(1.10, 1.35)]),
    ("boy-crouching-10y", "images/child_baseball_catch_COCO_val2014_000000000474.jpg", [(1.25, 1.50)]),
    ("infant-cake-1y", "images/infant_cake_COCO_val2014_000000000428.jpg", [(0.65, 0.85)]),
    ("toddler-26mo-and-mother", "videos/toddler_26mo_tearing_paper.mp4", [(0.80, 0.95), (1.50, 1.80)]),
    ("adult-running", "videos/adult_running_side.mp4", [(1.50, 1.85)]),
)


def _oks_match(found: np.ndarray, truth: np.ndarray) -> float:
    """Object keypoint similarity of (17, 3) found and truth keypoints on the labelled points."""
    from anonymizer.detect.similarity import oks

    labelled = truth[:, 2] > 0
    if labelled.sum() < 2:
        return 0.0
    pts = truth[labelled, :2]
    area = float(np.prod(pts.max(0) - pts.min(0)))
    t = np.column_stack([truth[:, :2], labelled.astype(float)])[None]
    f = np.column_stack([found[:, :2], (found[:, 2] > 0.3).astype(float)])[None]
    # COCO-17 only: pad both to the 23-point layout oks() expects.
    pad = np.zeros((1, 6, 3))
    return float(oks(np.concatenate([t, pad], 1), np.concatenate([f, pad], 1), np.array([max(area, 1.0)]))[0, 0])


def _pck(pred: np.ndarray, truth: np.ndarray, threshold: float) -> float:
    labelled = truth[:, 2] > 0
    pts = truth[labelled, :2]
    norm = float((pts.max(0) - pts.min(0)).max())
    dist = np.linalg.norm(pred[labelled, :2] - truth[labelled, :2], axis=1)
    return float((dist <= threshold * norm).mean())


def run_input(path: Path, components) -> dict:
    """Detect, track and fit one image or video as the pipeline's stages do."""
    import torch

    from anonymizer.core.records import FrameDetections
    from anonymizer.fit.aionhmr import default_camera, fit_sequence
    from anonymizer.fit.losses import project
    from anonymizer.ingest.source import iter_frames, probe_source
    from anonymizer.track.clip import track_clip, tracked_frames
    from anonymizer.track.roles import TrackEvidence, propose_role

    config, body, estimator = components
    probe = probe_source(path, config.ingest)
    detections = []
    started = time.perf_counter()
    from anonymizer.detect.registry import create_detector

    with create_detector(config.keypoints) as detector:
        for index, frame in iter_frames(path, probe, config.ingest):
            detections.append(FrameDetections(frame=index, persons=detector.detect(frame)))
    detect_s = time.perf_counter() - started
    result = track_clip(detections, config.track)
    per_track: dict[int, dict[int, np.ndarray]] = {}
    for frame in tracked_frames(detections, result):
        for tracked in frame.persons:
            per_track.setdefault(tracked.track_id, {})[frame.frame] = np.asarray(tracked.person.keypoints)
    camera = default_camera(probe.width, probe.height, config.fit)
    min_frames = min(config.track.min_track_frames, len(detections))
    tracks = []
    for track_id, observations in sorted(per_track.items()):
        usable = {f: k for f, k in sorted(observations.items()) if int((k[:, 2] >= config.fit.min_keypoint_confidence).sum()) >= config.fit.min_visible_keypoints}
        if len(usable) < min_frames:
            continue
        frames = np.array(sorted(usable))
        keypoints = np.stack([usable[f] for f in frames])
        estimate = estimator.estimate(keypoints)
        fit = next(iter(fit_sequence(body, camera, keypoints, config.fit, estimate=estimate)))
        uv = project(torch.as_tensor(fit.joints3d), camera.fx, camera.fy, camera.cx, camera.cy).numpy()
        evidence = TrackEvidence(track_id=track_id, subject_id=str(track_id), apparent_age_years=fit.age_years, height_m=fit.height_m, adult_probability=estimate.adult_probability)
        role = propose_role(evidence, config.track.roles)
        p = estimate.adult_probability
        tracks.append({
            "track": track_id, "frames": frames, "keypoints": keypoints, "fit_uv": uv, "height_m": fit.height_m,
            "height_sd_m": fit.height_sd_m, "age_years": fit.age_years, "role": role.value,
            "role_confidence": p if role.value == "adult" else 1 - p, "estimated_height_m": estimate.height_m,
        })  # fmt: skip
    return {"frames": len(detections), "raw_tracks": len(per_track), "tracks": tracks, "detect_s": detect_s}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "realdata")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if not args.data.is_dir():
        print(f"no real data at {args.data}; skipped")
        print(json.dumps({"skipped": True}))
        return
    import torch

    torch.set_num_threads(args.threads)
    from anonymizer.body.registry import load_body_model
    from anonymizer.fit.stage import load_estimator
    from anonymizer.pipeline.config import PipelineConfig

    config = PipelineConfig()
    components = (config, load_body_model("anny"), load_estimator(config.fit))
    truth_all = json.loads((args.data / "keypoints_coco17.json").read_text(encoding="utf-8"))
    people = []
    print(f"{'input':<24} {'person':>6} {'found':>5} {'det PCK05/10':>13} {'fit PCK05/10':>13} {'height m':>13} {'range m':>11} {'role':>12}")
    for label, rel, ranges in EXPECTED:
        path = args.data / rel
        if not path.exists():
            continue
        out = run_input(path, components)
        tracks = out["tracks"]
        truths = [np.asarray(t) for t in truth_all.get(rel, [])]
        used: set[int] = set()
        rows = []
        if truths:
            # Annotated people: match each to the track of best keypoint similarity (frame 0).
            for k, truth in enumerate(truths):
                scores = [(_oks_match(t["keypoints"][0][:17], truth), i) for i, t in enumerate(tracks) if i not in used]
                best = max(scores, default=(0.0, None))
                row = {"input": label, "person": k, "found": best[0] >= 0.3}
                if row["found"]:
                    t = tracks[best[1]]
                    used.add(best[1])
                    row.update(det_pck05=_pck(t["keypoints"][0][:17], truth, 0.05), det_pck10=_pck(t["keypoints"][0][:17], truth, 0.1),
                               fit_pck05=_pck(t["fit_uv"][0][:17], truth, 0.05), fit_pck10=_pck(t["fit_uv"][0][:17], truth, 0.1),
                               height_m=t["height_m"], height_sd_m=t["height_sd_m"], role=t["role"], role_confidence=t["role_confidence"])  # fmt: skip
                if ranges:
                    row["range_m"] = ranges[min(k, len(ranges) - 1)]
                rows.append(row)
            extra = [t for i, t in enumerate(tracks) if i not in used]
        else:
            # Known people without keypoints: the expected ones by size order (the README's order).
            ordered = sorted(tracks, key=lambda t: -len(t["frames"]))[: len(ranges or [])]
            ordered.sort(key=lambda t: t["height_m"])
            for k, expected in enumerate(ranges or []):
                row = {"input": label, "person": k, "found": k < len(ordered), "range_m": expected}
                if row["found"]:
                    t = ordered[k]
                    used.add(id(t))
                    row.update(height_m=t["height_m"], height_sd_m=t["height_sd_m"], role=t["role"], role_confidence=t["role_confidence"], frames=len(t["frames"]))
                rows.append(row)
            extra = [t for t in tracks if id(t) not in used]
        for row in rows:
            if "range_m" in row and "height_m" in row:
                lo, hi = row["range_m"]
                row["inside_range"] = lo <= row["height_m"] <= hi
            det = f"{row['det_pck05']:.2f}/{row['det_pck10']:.2f}" if "det_pck05" in row else "-"
            fit = f"{row['fit_pck05']:.2f}/{row['fit_pck10']:.2f}" if "fit_pck05" in row else "-"
            height = f"{row['height_m']:.2f}+-{row['height_sd_m']:.2f}" if "height_m" in row else "-"
            rng = f"{row['range_m'][0]:.2f}-{row['range_m'][1]:.2f}" if "range_m" in row else "-"
            mark = "" if row.get("inside_range", True) else " OUT"
            role = f"{row['role']} {row['role_confidence']:.2f}" if "role" in row else "-"
            print(f"{label:<24} {row['person']:>6} {str(row['found']):>5} {det:>13} {fit:>13} {height:>13} {rng:>11} {role:>12}{mark}")
        print(f"{label:<24} frames {out['frames']}, raw tracks {out['raw_tracks']}, fitted {len(tracks)}, unmatched fitted tracks {len(extra)}"
              + "".join(f"; extra track {t['track']}: {t['height_m']:.2f} m {t['role']}" for t in extra))  # fmt: skip
        people.extend(rows)
    with_range = [p for p in people if "inside_range" in p]
    det = [p["det_pck10"] for p in people if "det_pck10" in p]
    fit = [p["fit_pck10"] for p in people if "fit_pck10" in p]
    summary = {
        "people": people,
        "found": sum(p["found"] for p in people),
        "expected": len(people),
        "inside_range": sum(p["inside_range"] for p in with_range),
        "with_range": len(with_range),
        "detector_pck10_mean": round(float(np.mean(det)), 3) if det else None,
        "fit_pck10_mean": round(float(np.mean(fit)), 3) if fit else None,
    }
    print(f"\nfound {summary['found']}/{summary['expected']}; height inside range {summary['inside_range']}/{summary['with_range']}; "
          f"PCK@0.1 detector {summary['detector_pck10_mean']} fit {summary['fit_pck10_mean']}")  # fmt: skip
    print(json.dumps(summary, default=float))


if __name__ == "__main__":
    main()
