"""Tracking benchmark: every person found, once, and nobody invented, on synthetic clips with truth.

Six short clips (640 x 480, 25 fps) of anny people in a textured room, drawn by
:mod:`anonymizer.demo.scene` (a sitting and a lying pose added here), go through the default
MediaPipe detector and the tracker, and are scored by :mod:`anonymizer.track.evaluation` on what
the fit would see (flagged observations included, rejected tracks left out):

* ``crossing``: two children walk past each other, one in front;
* ``hidden``: a child walks behind another who stands still, hidden for a while;
* ``infant_adult``: an infant lies on the floor beside an adult sitting on it;
* ``leave_reenter``: a child walks out of the frame and comes back;
* ``small_far``: a 3-year-old far away, by the back wall, and an adult near the camera;
* ``edge``: a child half outside the frame at its edge, another in full view.

Per clip and in total: MOTA, IDF1, identity switches, fragments per person, false tracks,
frames with two tracks on one person, and the share of frames each person (more than half
visible) is found. With ``/work/shared/realdata/videos`` present (or ``--real DIR``), each video
there is detected and tracked too and its tracks (raw tracklets, after merging, fitted, fitted
per person where the README says how many people it shows) and proposed roles are reported,
keyed ``video-<n>`` in name order; no file name and nothing of the footage is written anywhere. Figures measured on a shared machine are slow.

``--confirmed-child on`` runs everything with the thresholds of a session whose steward confirms
a child (``KeypointsConfig.for_confirmed_child``, ``TrackConfig.for_confirmed_child``) instead;
``both`` runs each clip both ways (rendered once) and reports the confirmed run under
``"confirmed_child"``: that search must not make any clip worse.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/tracking.py [--scenes crossing,hidden] [--real DIR | --no-real] [--cache DIR] [--confirmed-child off|on|both]

The last line printed is one JSON object: ``{"scenes": {name: {...}}, "total": {...}, "real": {...}}``
(with ``both``, also ``"confirmed_child": {"scenes": ..., "total": ..., "real": ...}``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import pickle
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

logger = logging.getLogger("benchmarks.tracking")

REAL_VIDEOS = Path("/work/shared/realdata/videos")
FPS = 25.0


@dataclass(frozen=True)
class Posed:
    """A scene person: a :class:`~anonymizer.demo.scene.Walker` and how it holds itself.

    ``posture``: ``walk`` (the walker as drawn, standing when its gait is 0), ``sit`` (on the floor,
    legs forward) or ``lie`` (on its back, across the image). ``turn_s``: the walker turns back
    at this time (seconds), walking the way it came.
    """

    walker: object
    posture: str = "walk"
    turn_s: float | None = None


def _scenes() -> dict[str, tuple[list[Posed], int]]:
    from anonymizer.demo.scene import Walker

    return {
        "crossing": (
            [
                Posed(Walker(age_years=6.0, start=(-1.4, 3.4), velocity=(1.0, 0.0), yaw_deg=60, gait_hz=1.7, seed=1)),
                Posed(Walker(age_years=8.0, start=(1.4, 4.2), velocity=(-1.0, 0.0), yaw_deg=-60, gait_hz=1.6, gender=0.9, seed=2)),
            ],
            48,
        ),
        "hidden": (
            [
                Posed(Walker(age_years=9.0, start=(0.0, 3.2), yaw_deg=10, gender=0.8, seed=3)),
                Posed(Walker(age_years=5.0, start=(-1.3, 4.4), velocity=(0.9, 0.0), yaw_deg=60, gait_hz=1.8, seed=4)),
            ],
            56,
        ),
        "infant_adult": (
            [
                Posed(Walker(age_years=1.0, start=(-0.55, 2.6), seed=5), posture="lie"),
                Posed(Walker(age_years=32.0, start=(0.6, 3.1), yaw_deg=-35, gender=0.1, seed=6), posture="sit"),
            ],
            24,
        ),
        "leave_reenter": (
            [Posed(Walker(age_years=7.0, start=(1.0, 3.4), velocity=(1.2, 0.0), yaw_deg=70, gait_hz=1.8, seed=7), turn_s=1.35)],
            60,
        ),
        "small_far": (
            [
                Posed(Walker(age_years=3.0, start=(-0.4, 8.3), velocity=(0.25, 0.0), yaw_deg=40, gait_hz=1.4, seed=8)),
                Posed(Walker(age_years=35.0, start=(1.1, 2.8), yaw_deg=-20, gender=0.2, seed=9)),
            ],
            24,
        ),
        "edge": (
            [
                Posed(Walker(age_years=6.0, start=(-1.85, 3.2), yaw_deg=30, seed=10)),
                Posed(Walker(age_years=8.0, start=(0.4, 3.6), yaw_deg=-10, gender=0.9, seed=11)),
            ],
            24,
        ),
    }


def _synth_class():
    """:class:`~anonymizer.demo.scene.SceneSynth` with sitting, lying and turning people."""
    from scipy.spatial.transform import Rotation

    from anonymizer.demo.synth import _sit_pose
    from anonymizer.demo.scene import SceneSynth

    class PosedSynth(SceneSynth):
        def __init__(self, people: list[Posed], **kwargs):
            super().__init__([p.walker for p in people], **kwargs)
            self.people = people

        def _motion(self, person, t, facing):
            posed = self.people[person]
            walker = posed.walker
            yaw = np.full(len(t), math.radians(walker.yaw_deg))
            # Walking back after the turn: the clock runs backwards along the same line.
            travel = t if posed.turn_s is None else np.where(t < posed.turn_s, t, 2 * posed.turn_s - t)
            if posed.turn_s is not None:
                yaw = np.where(t < posed.turn_s, yaw, -yaw)
            tilt = Rotation.identity()
            if posed.posture == "lie":
                # On its back, head to the image's left: yawed to face right, then tipped backwards.
                yaw[:] = math.radians(90.0)
                tilt = Rotation.from_rotvec((-math.pi / 2, 0.0, 0.0))
            orient = np.stack([(Rotation.from_euler("y", -y) * tilt * Rotation.from_rotvec(facing)).as_rotvec() for y in yaw])
            pose = np.stack([_sit_pose(ti, walker.seed) for ti in t]) if posed.posture == "sit" else walker.gait(travel)
            return orient, walker.position(travel), pose

    return PosedSynth


def render_scene(people: list[Posed], n_frames: int):
    """The scene's :class:`~anonymizer.demo.scene.SceneFrame` list."""
    with _synth_class()(people, fps=FPS) as synth:
        return list(synth.frames(n_frames))


@dataclass(frozen=True)
class Setting:
    """One way of running detection and tracking: the pipeline's defaults, or a confirmed child's."""

    name: str  # "plain" or "confirmed_child"
    keypoints: object  # anonymizer.keypoints.config.KeypointsConfig
    track: object  # anonymizer.track.config.TrackConfig


def settings(mode: str) -> list[Setting]:
    """The settings ``--confirmed-child`` asks for (``off``, ``on`` or ``both``), plain first."""
    from anonymizer.keypoints.config import KeypointsConfig
    from anonymizer.track.config import TrackConfig

    plain = Setting("plain", KeypointsConfig(), TrackConfig())
    confirmed = Setting("confirmed_child", KeypointsConfig().for_confirmed_child(), TrackConfig().for_confirmed_child())
    return {"off": [plain], "on": [confirmed], "both": [plain, confirmed]}[mode]


def detect(images, keypoints=None) -> list:
    """Detections of every frame by the keypoints stage's detector (default config), in order."""
    from anonymizer.core.records import FrameDetections
    from anonymizer.detect.registry import create_detector
    from anonymizer.keypoints.config import KeypointsConfig

    with create_detector(keypoints or KeypointsConfig()) as detector:
        return [FrameDetections(frame=index, persons=detector.detect(image)) for index, image in images]


def run_scene(name: str, people: list[Posed], n_frames: int, cache: Path | None = None, runs: list[Setting] | None = None) -> dict[str, dict]:
    """Figures of one scene per setting (``runs``, default the plain one), keyed by setting name."""
    from anonymizer.track.clip import track_clip, tracked_frames
    from anonymizer.track.evaluation import score_clip

    runs = runs or settings("off")
    started = time.perf_counter()
    frames = None
    out = {}
    for setting in runs:
        began = time.perf_counter()
        suffix = "" if setting.name == "plain" else f"-{setting.name}"
        cached = cache / f"{name}-{n_frames}{suffix}.pickle" if cache is not None else None
        render_s = 0.0
        if cached is not None and cached.exists():
            # Truth and detections only (no image): to try tracker changes without rendering again.
            with open(cached, "rb") as stream:
                truth, detections = pickle.load(stream)
            detect_s = 0.0
        else:
            if frames is None:
                frames = render_scene(people, n_frames)
                render_s = time.perf_counter() - began
            detected = time.perf_counter()
            detections = detect(((f.index, f.image) for f in frames), setting.keypoints)
            detect_s = time.perf_counter() - detected
            truth = [f.people for f in frames]
            if cached is not None:
                cache.mkdir(parents=True, exist_ok=True)
                with open(cached, "wb") as stream:
                    pickle.dump((truth, detections), stream)
        result = track_clip(detections, setting.track)
        tracked = list(tracked_frames(detections, result, include_flagged=True))
        scores = score_clip(truth, tracked)
        figures = {
            "frames": n_frames,
            "people": len(people),
            "mota": round(scores.mota, 3),
            "idf1": round(scores.idf1, 3),
            "id_switches": scores.id_switches,
            "fragments_per_person": {str(k): v for k, v in scores.fragments_per_person.items()},
            "false_tracks": scores.false_tracks,
            "double_frames": scores.double_frames,
            "found_share": {str(k): round(v, 3) for k, v in scores.found_share.items()},
            "tracks_written": scores.tracks,
            "rejected_tracks": len(result.rejected),
            "render_s": round(render_s, 1),
            "detect_s": round(detect_s, 1),
        }
        logger.info("%s (%s): %s", name, setting.name, figures)
        out[setting.name] = figures
    logger.debug("%s: %.1f s", name, time.perf_counter() - started)
    return out


def expected_people(folder: Path) -> dict[str, int]:
    """Video file name -> how many people the realdata README says a good result tracks
    ("two tracks (toddler, adult)", "one track, adult"), read from the README beside ``folder``
    so that no real file's name is written here."""
    readme = folder.parent / "README.md"
    if not readme.is_file():
        return {}
    counts = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5}
    out = {}
    for line in readme.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        name = re.fullmatch(r"`videos/([^`]+)`", cells[0]) if cells else None
        tracks = re.search(r"\b(" + "|".join(counts) + r") tracks?\b", cells[-1]) if name else None
        if name and tracks:
            out[name.group(1)] = counts[tracks.group(1)]
    return out


def run_real(folder: Path, runs: list[Setting] | None = None) -> dict[str, dict]:
    """Tracks and proposed roles of each video in ``folder``, keyed ``video-1``, ``video-2``, ...
    in name order (counts only: no pixel, name or path of a real file is kept or logged).

    Per video: raw tracklets of the online tracker, tracks after merging (people, fragments and
    rejected ones), tracks fitted, and, where the README says how many people the video shows,
    fitted tracks per person (1.0 is one track each). Keyed by setting name (``runs``, default
    the plain one), then by video."""
    from anonymizer.ingest.config import IngestConfig
    from anonymizer.ingest.source import iter_frames, probe_source
    from anonymizer.track.clip import track_clip

    runs = runs or settings("off")
    expected = expected_people(folder)
    out: dict[str, dict] = {setting.name: {} for setting in runs}
    for (number, video), setting in ((v, s) for v in enumerate(sorted(folder.glob("*.mp4")), 1) for s in runs):
        key = f"video-{number}"
        config = IngestConfig()
        probe = probe_source(video, config)
        started = time.perf_counter()
        detections = detect(iter_frames(video, probe, config), setting.keypoints)
        detected = time.perf_counter()
        result = track_clip(detections, setting.track)
        tracks = result.summary.tracks
        people = [t for t in tracks if t.rejected is None and not t.is_fragment]
        known = expected.get(video.name)
        out[setting.name][key] = {
            "frames": result.summary.frames,
            "raw_tracklets": sum(t.merged_fragments for t in tracks),
            "tracks_after_merging": len(tracks),
            "tracks_fitted": len(people),
            "people_expected": known,
            "fitted_tracks_per_person": round(len(people) / known, 2) if known else None,
            "good_frames": sum(t.good_frames for t in people),
            "tracks": [
                {"id": t.track_id, "frames": f"{t.first_frame}-{t.last_frame}", "observed": t.observed_frames, "good": t.good_frames, "height_px": round(t.median_height_px)}
                for t in people
            ],
            "fragments_not_fitted": sum(1 for t in tracks if t.rejected is None and t.is_fragment),
            "rejected": {reason: sum(1 for t in tracks if t.rejected is not None and t.rejected.value == reason) for reason in sorted({t.rejected.value for t in tracks if t.rejected})},
            "roles": _roles(detections, result),
            "detect_fps": round(result.summary.frames / max(detected - started, 1e-9), 2),
            "seconds": round(time.perf_counter() - started, 1),
        }
        logger.info("%s (%s): %s", key, setting.name, out[setting.name][key])
    return out


def _roles(detections, result) -> dict:
    """Per fitted track: the role proposed from the keypoint estimator's adult probability, as
    :func:`anonymizer.track.roles.propose_role` proposes it without a roster, with the estimated
    height (m) and age (years), from the observations the fit would get."""
    from anonymizer.estimate.model import KeypointEstimator
    from anonymizer.track.clip import tracked_frames

    estimator = KeypointEstimator.load(None)
    per_track: dict[int, list[np.ndarray]] = {}
    for frame in tracked_frames(detections, result):
        for tracked in frame.persons:
            per_track.setdefault(tracked.track_id, []).append(np.asarray(tracked.person.keypoints))
    roles = {}
    for track in result.summary.tracks:
        points = per_track.get(track.track_id, [])
        if track.rejected is not None or track.is_fragment or len(points) < 4:
            continue
        estimate = estimator.estimate(np.stack(points))
        role = "adult" if estimate.adult_probability >= 0.5 else "child"
        roles[str(track.track_id)] = {"role": role, "height_m": round(estimate.height_m, 2), "age_years": round(estimate.age_years, 1)}
    return roles


def _total(results: dict[str, dict]) -> dict:
    persons = [(s, p) for s in results.values() for p in s["fragments_per_person"]]
    return {
        "mota_mean": round(float(np.mean([s["mota"] for s in results.values()])), 3),
        "idf1_mean": round(float(np.mean([s["idf1"] for s in results.values()])), 3),
        "id_switches": sum(s["id_switches"] for s in results.values()),
        "fragments_per_person": round(float(np.mean([s["fragments_per_person"][p] for s, p in persons])), 3),
        "false_tracks": sum(s["false_tracks"] for s in results.values()),
        "double_frames": sum(s["double_frames"] for s in results.values()),
        "found_share_min": round(float(np.nanmin([v for s in results.values() for v in s["found_share"].values()])), 3),
    }


def main() -> None:
    scenes = _scenes()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=",".join(scenes), help="comma-separated scene names (empty: none)")
    parser.add_argument("--real", type=Path, default=REAL_VIDEOS, help="folder of real videos (skipped when absent)")
    parser.add_argument("--no-real", action="store_true", help="skip the real videos")
    parser.add_argument("--cache", type=Path, help="keep each synthetic scene's truth and detections here and reuse them")
    parser.add_argument("--confirmed-child", choices=("off", "on", "both"), default="off", help="thresholds of a session with a confirmed child")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    runs = settings(args.confirmed_child)
    names = [n for n in args.scenes.split(",") if n]
    per_scene = {name: run_scene(name, *scenes[name], cache=args.cache, runs=runs) for name in names}
    real: dict[str, dict] = {setting.name: {} for setting in runs}
    if args.no_real:
        logger.info("real videos: skipped (--no-real)")
    elif args.real.is_dir():
        real = run_real(args.real, runs)
    else:
        logger.info("real videos: %s absent, skipped", args.real)
    report = {}
    for setting in runs:
        results = {name: figures[setting.name] for name, figures in per_scene.items()}
        part = {"scenes": results, "total": _total(results) if results else {}, "real": real[setting.name]}
        if setting.name == runs[0].name:
            report.update(part)
        else:
            report[setting.name] = part
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
