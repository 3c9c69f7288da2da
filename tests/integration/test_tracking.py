"""Two anny children cross paths in front of an adult: detection and tracking against ground truth.

The clip (4 s, 25 fps, 640 x 480) is rendered with :mod:`anonymizer.demo.scene`: a
6-year-old walks right in front, an 8-year-old walks left behind, and they cross mid-clip; the
6-year-old then passes in front of an adult who shuffles left at the back. Frames go through the
default MediaPipe multi-person detector and the tracker, then are scored with ``motmetrics``,
matching a tracked person to a true one by keypoints (OKS >= 0.5, as pose-tracking benchmarks
do), flagged observations included: they are tracked, only kept out of the fit.

The crossings must not pass by luck of the pixels: every bar holds for variants of the clip too,
each rendered once per module: other clothing and gait phases, the people a few centimetres
apart from where they were (which once gave two identity switches where the child passes the
adult), the other offscreen OpenGL backend where this machine has it, and the detections jittered
by up to 1.5 px before tracking.
"""

from __future__ import annotations

import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from anonymizer.core.records import FrameDetections
from anonymizer.detect.similarity import box_iou
from anonymizer.track.clip import TrackFlag, track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.evaluation import COUNTED_VISIBLE, FOUND_VISIBLE, MIN_OKS, mot_accumulator, oks_to_truth

pytestmark = pytest.mark.slow

N_FRAMES = 100
# MIN_OKS, COUNTED_VISIBLE and FOUND_VISIBLE: how a tracked person matches a true one, and when a
# true person counts, as benchmarks/tracking.py scores them (anonymizer.track.evaluation).


# Per scene: (x, z) start of each walker and clothing / gait-phase seeds.
SCENES = {
    "as-drawn": {"starts": ((-1.7, 3.6), (1.7, 4.3), (2.2, 5.6)), "seeds": (1, 2, 3)},
    "other-seeds": {"starts": ((-1.7, 3.6), (1.7, 4.3), (2.2, 5.6)), "seeds": (11, 12, 13)},
    "shifted": {"starts": ((-1.75, 3.6), (1.66, 4.3), (2.25, 5.6)), "seeds": (1, 2, 3)},
}
JITTER_PX = 1.5
# Each variant: (scene, OpenGL backend or None for this process's own, keypoint jitter px).
VARIANTS = {
    "as-drawn": ("as-drawn", None, 0.0),
    "as-drawn-jittered": ("as-drawn", None, JITTER_PX),
    "other-seeds": ("other-seeds", None, 0.0),
    "shifted": ("shifted", None, 0.0),
    "other-backend": ("as-drawn", "other", 0.0),
}
_RENDER_CHILD = """
import pickle, sys
from anonymizer.render.offscreen import select_backend
select_backend(sys.argv[1])
sys.path.insert(0, sys.argv[2])
from test_tracking import render_scene
with open(sys.argv[3], "wb") as out:
    pickle.dump(render_scene(sys.argv[4]), out)
"""


def render_scene(scene: str) -> list:
    """The scene's frames (:class:`~anonymizer.demo.scene.SceneFrame`), in this process."""
    from anonymizer.demo.scene import SceneSynth, Walker

    starts, seeds = SCENES[scene]["starts"], SCENES[scene]["seeds"]
    walkers = [
        Walker(age_years=6.0, start=starts[0], velocity=(0.85, 0.0), yaw_deg=60, gait_hz=1.7, seed=seeds[0]),
        Walker(age_years=8.0, start=starts[1], velocity=(-0.85, 0.0), yaw_deg=-60, gait_hz=1.6, gender=0.9, seed=seeds[1]),
        Walker(age_years=35.0, start=starts[2], velocity=(-0.15, 0.0), yaw_deg=-20, gait_hz=0.8, gender=0.2, seed=seeds[2]),
    ]
    with SceneSynth(walkers, fps=25.0) as synth:
        return list(synth.frames(N_FRAMES))


def _other_backend_frames(scene: str, tmp_path) -> list:
    """The scene rendered by the OpenGL backend this process does not run (a platform is chosen
    once per process, so in a child process); skips where that backend is missing."""
    from anonymizer.render.offscreen import _egl_usable, _osmesa_usable, select_backend

    other = "osmesa" if select_backend("auto") == "egl" else "egl"
    if not (_osmesa_usable() if other == "osmesa" else _egl_usable()):
        pytest.skip(f"no {other} OpenGL backend on this machine")
    out = tmp_path / "frames.pickle"
    subprocess.run([sys.executable, "-c", _RENDER_CHILD, other, str(Path(__file__).parent), str(out), scene], check=True)
    with open(out, "rb") as stream:
        return pickle.load(stream)


_detected: dict[tuple[str, str | None], tuple[list, list]] = {}


def _jittered(detections: list[FrameDetections], amplitude: float, seed: int = 0) -> list[FrameDetections]:
    """Every keypoint and box edge moved by up to ``amplitude`` px, uniformly at random."""
    from anonymizer.core.records import Person2D

    rng = np.random.default_rng(seed)
    out = []
    for frame in detections:
        persons = []
        for person in frame.persons:
            points = np.array(person.keypoints, dtype=np.float64)
            points[:, :2] += rng.uniform(-amplitude, amplitude, (len(points), 2))
            box = np.array(person.box) + rng.uniform(-amplitude, amplitude, 4)
            persons.append(Person2D(box=tuple(map(float, box)), score=person.score, keypoints=[tuple(map(float, p)) for p in points]))
        out.append(FrameDetections(frame=frame.frame, persons=persons))
    return out


@pytest.fixture(scope="module", params=list(VARIANTS))
def clip(request, tmp_path_factory):
    from anonymizer.detect.config import MediaPipeConfig
    from anonymizer.detect.mediapipe_tasks import MediaPipePoseDetector

    scene, backend, jitter = VARIANTS[request.param]
    if (scene, backend) not in _detected:
        frames = render_scene(scene) if backend is None else _other_backend_frames(scene, tmp_path_factory.mktemp("frames"))
        with MediaPipePoseDetector(MediaPipeConfig()) as detector:
            detections = [FrameDetections(frame=frame.index, persons=detector.detect(frame.image)) for frame in frames]
        _detected[(scene, backend)] = ([frame.people for frame in frames], detections)
    truth, detections = _detected[(scene, backend)]
    if jitter:
        detections = _jittered(detections, jitter)
    result = track_clip(detections, TrackConfig())
    return {"truth": truth, "detections": detections, "result": result, "tracked": list(tracked_frames(detections, result, include_flagged=True))}


def _accumulate(clip):
    return mot_accumulator(clip["truth"], clip["tracked"])


def test_no_identity_switch_and_everyone_found(clip):
    import motmetrics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # motmetrics' pandas idioms warn under pandas 3
        accumulator = _accumulate(clip)
        metrics = motmetrics.metrics.create().compute(accumulator, metrics=["mota", "idf1", "num_switches", "num_misses", "num_false_positives"], name="crossing")
    row = metrics.iloc[0]
    print(f"\ncrossing clip: MOTA {row['mota']:.3f}  IDF1 {row['idf1']:.3f}  ID switches {int(row['num_switches'])}  misses {int(row['num_misses'])}  false positives {int(row['num_false_positives'])}")
    assert int(row["num_switches"]) == 0
    events = accumulator.mot_events
    matched = events[events.Type.isin(["MATCH", "SWITCH"])]
    for person in range(3):
        ids = set(matched[matched.OId == person].HId)
        assert len(ids) == 1, f"person {person} carried track ids {sorted(ids)}"
        frames_shown = [t for t, people in enumerate(clip["truth"]) if people[person].visible_fraction > FOUND_VISIBLE]
        found_in = set(matched[matched.OId == person].index.get_level_values(0))
        share = np.mean([t in found_in for t in frames_shown])
        print(f"person {person}: track {int(ids.pop())}, found in {share:.0%} of the {len(frames_shown)} frames it is more than half visible")
        assert share >= 0.95
    assert row["mota"] > 0.8 and row["idf1"] > 0.85


def test_what_the_fit_gets_is_right_and_the_crossing_is_flagged(clip):
    """Observations written for the fit are the right person's; those of the crossing are flagged."""
    summary = clip["result"].summary
    people_tracks = [t for t in summary.tracks if not t.is_fragment and t.rejected is None]
    assert len(people_tracks) == 3 and all(t.first_frame <= 1 and t.last_frame == N_FRAMES - 1 for t in people_tracks)
    # Which true person each track is: the one its observations match most often.
    owner = {}
    for track in people_tracks:
        votes = np.zeros(3)
        for people, tracked in zip(clip["truth"], clip["tracked"]):
            for t in tracked.persons:
                if t.track_id == track.track_id:
                    votes[int(np.argmax(_oks_to_truth(people, t.person)))] += 1
        owner[track.track_id] = int(np.argmax(votes))
    assert sorted(owner.values()) == [0, 1, 2]
    written = list(tracked_frames(clip["detections"], clip["result"]))
    good = [(w.frame, p) for w in written for p in w.persons]
    right = [_oks_to_truth(clip["truth"][frame], p.person)[owner[p.track_id]] >= MIN_OKS for frame, p in good]
    print(f"\nobservations written for the fit: {len(good)}, right person's keypoints: {np.mean(right):.1%}")
    assert np.mean(right) >= 0.97
    for track in people_tracks:
        flagged = {f.frame for f in track.flagged}
        in_file = {w.frame for w in written for p in w.persons if p.track_id == track.track_id}
        assert not flagged & in_file and len(in_file) == track.good_frames
    # Frames where the children overlap most (true boxes IoU >= 0.6): both observations are flagged.
    crossing = [t for t, people in enumerate(clip["truth"]) if box_iou(np.array([people[0].box]), np.array([people[1].box]))[0, 0] >= 0.6]
    children = [tid for tid, person in owner.items() if person in (0, 1)]
    overlap_flags = {(f.frame, t.track_id) for t in people_tracks for f in t.flagged if TrackFlag.OVERLAP in f.reasons}
    seen_together = [t for t in crossing if all(any(p.track_id == c for p in clip["tracked"][t].persons) for c in children)]
    print(f"crossing frames {crossing[0]}-{crossing[-1]}, both children detected in {len(seen_together)}")
    assert crossing and all((t, c) in overlap_flags for t in seen_together for c in children)


def _oks_to_truth(people, person) -> np.ndarray:
    """(3,) OKS of one detection against each true person of its frame."""
    return oks_to_truth(people, np.asarray(person.keypoints))
