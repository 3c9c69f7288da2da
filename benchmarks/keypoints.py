"""Keypoint detector benchmark: frames/s and people found, 640 x 480, with 1, 3 and 6 people.

Each scene is a short clip of anny people (mostly children, one adult in four) walking slowly in
a textured room, rendered first (not timed) by :mod:`anonymizer.demo.scene`; each detector
then runs over every frame in order, as the keypoints stage does. Besides frames/s it reports the
share of true people more than half visible that a detection matches (OKS >= 0.5), since a fast
detector that misses children is no use here.

Detectors: ``mediapipe`` (the default: MediaPipe Tasks, follow crops, tiles), ``mediapipe_confirmed_child``
(the same with a confirmed child's lower detector threshold), ``mediapipe_fullframe``
(the whole frame only: the fastest MediaPipe setting), ``blazepose`` (the legacy single-person
graph) and, given ``--onnx-detector`` and ``--onnx-pose`` (local files; none ship with the
project), ``onnx_topdown``.

    .venv/bin/python benchmarks/keypoints.py [--frames 30] [--people 1,3,6] [--detectors mediapipe,blazepose]
        [--onnx-detector D.onnx --onnx-pose P.onnx]

Besides wall-clock frames/s, each detector's frames per second of the process's own CPU time
(``*_cpu_fps``) and the 1-minute load average before and after: on a shared machine the wall
figure is the machine's, the CPU one about the detector's.

The last line printed is one JSON object:
``{"mediapipe_fps": {"1": .., "3": .., "6": ..}, "mediapipe_found": {...}, ...}``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

PEOPLE = (1, 3, 6)
WIDTH, HEIGHT = 640, 480


def walking_group(n_people: int, seed: int):
    from anonymizer.demo.scene import Walker

    rng = np.random.default_rng(seed)
    walkers = []
    xs = np.linspace(-1.0, 1.0, n_people) if n_people > 1 else np.zeros(1)
    for i in range(n_people):
        adult = i % 4 == 3
        depth = float(rng.uniform(3.0, 5.5)) if n_people > 1 else 3.5
        half_width = depth * math.tan(math.radians(30.0)) * 0.75
        direction = 1.0 if rng.uniform() < 0.5 else -1.0
        walkers.append(
            Walker(
                age_years=float(rng.uniform(25, 45)) if adult else float(rng.uniform(3, 11)),
                start=(float(xs[i] * half_width), depth),
                velocity=(0.3 * direction, 0.0),
                yaw_deg=float(direction * rng.uniform(20, 50)),
                gait_hz=1.2,
                gender=float(rng.uniform(0, 1)),
                seed=seed * 31 + i,
            )
        )
    return walkers


def render(n_people: int, n_frames: int, seed: int):
    from anonymizer.demo.scene import SceneSynth

    with SceneSynth(walking_group(n_people, seed), WIDTH, HEIGHT) as synth:
        return list(synth.frames(n_frames))


def found_share(frames, detections) -> float:
    from anonymizer.detect.similarity import oks

    hits = total = 0
    for frame, people in zip(frames, detections):
        shown = [p for p in frame.people if p.visible_fraction > 0.5]
        if not shown:
            continue
        total += len(shown)
        if not people:
            continue
        truth = np.array([np.column_stack([p.keypoints_px, np.ones(23)]) for p in shown])
        area = np.array([(p.box[2] - p.box[0]) * (p.box[3] - p.box[1]) for p in shown])
        hits += int((oks(truth, np.array([p.keypoints for p in people]), area).max(1) >= 0.5).sum())
    return hits / max(total, 1)


def make_detectors(args):
    from anonymizer.detect.config import DetectorKind, MediaPipeConfig, OnnxTopDownConfig
    from anonymizer.keypoints.config import KeypointsConfig

    configs = {
        "mediapipe": KeypointsConfig(),
        # A session whose steward confirms a child: the person detector's lower threshold.
        "mediapipe_confirmed_child": KeypointsConfig().for_confirmed_child(),
        "mediapipe_fullframe": KeypointsConfig(mediapipe=MediaPipeConfig(tile_grid=1, follow_previous=False)),
        "blazepose": KeypointsConfig(detector=DetectorKind.MEDIAPIPE_BLAZEPOSE),
    }
    if args.onnx_detector and args.onnx_pose:
        configs["onnx_topdown"] = KeypointsConfig(
            detector=DetectorKind.ONNX_TOPDOWN, onnx=OnnxTopDownConfig(detector_model=args.onnx_detector, pose_model=args.onnx_pose)
        )
    return configs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="frames per scene")
    parser.add_argument("--onnx-detector", default=None)
    parser.add_argument("--onnx-pose", default=None)
    parser.add_argument("--people", default=",".join(map(str, PEOPLE)), help="comma-separated people per scene")
    parser.add_argument("--detectors", default=None, help="comma-separated detectors (default: all)")
    args = parser.parse_args()

    from anonymizer.detect.registry import create_detector

    scenes = {}
    for n in [int(p) for p in args.people.split(",")]:
        started = time.perf_counter()
        scenes[n] = render(n, args.frames, seed=n)
        print(f"rendered {args.frames} frames with {n} people in {time.perf_counter() - started:.1f} s", flush=True)
    figures: dict[str, object] = {
        "cpu_count": os.cpu_count(), "frames_per_scene": args.frames, "width": WIDTH, "height": HEIGHT,
        "load_average_1min_before": round(os.getloadavg()[0], 2),
    }
    if not (args.onnx_detector and args.onnx_pose):
        figures["onnx_topdown_fps"] = None  # no weights ship with the project: give local files to measure
    detectors = make_detectors(args)
    if args.detectors:
        detectors = {name: detectors[name] for name in args.detectors.split(",")}
    for name, config in detectors.items():
        fps, cpu_fps, found = {}, {}, {}
        for n, frames in scenes.items():
            with create_detector(config) as detector:
                detector.detect(frames[0].image)  # warm-up, and the bundle build on a fresh machine
                if hasattr(detector, "reset"):
                    detector.reset()
                started, cpu_started = time.perf_counter(), time.process_time()
                detections = [detector.detect(frame.image) for frame in frames]
                elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu_started
            fps[str(n)] = round(len(frames) / elapsed, 2)
            # Frames per second of this process's own CPU time (all its threads): on a machine
            # shared with other work, about what the detector gives where it has the cores to itself.
            cpu_fps[str(n)] = round(len(frames) / max(cpu, 1e-9), 2)
            found[str(n)] = round(found_share(frames, detections), 3)
            print(f"{name}: {n} people: {fps[str(n)]:.1f} frames/s ({cpu_fps[str(n)]:.1f} per CPU second), found {found[str(n)]:.0%} of people more than half visible", flush=True)
        figures[f"{name}_fps"] = fps
        figures[f"{name}_cpu_fps"] = cpu_fps
        figures[f"{name}_found"] = found
    figures["load_average_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(figures, sort_keys=True))


if __name__ == "__main__":
    main()
