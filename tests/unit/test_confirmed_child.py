"""Lower thresholds for a child the steward confirms in a session: the override names a roster
child (or gives a track the role child), and that clip's keypoints and track stages search with
lower thresholds; every other clip keeps today's."""

from __future__ import annotations


import numpy as np
import pytest

from anonymizer.core.records import FrameDetections
from anonymizer.keypoints.config import KeypointsConfig
from anonymizer.track.clip import track_clip, tracked_frames
from anonymizer.track.config import TrackConfig
from anonymizer.track.evaluation import score_clip
from anonymizer.track.roles import ClipOverrides, Roster, RosterSubject, TrackOverride, confirms_child
from track_scenes import Truth, figure_points, person_from, stick_person

N = 30
ROSTER = Roster(
    subjects=[
        RosterSubject(label="C01", role="child", age_months=9, consent=True),
        RosterSubject(label="M01", role="adult"),
    ]
)


def _overrides(*entries: TrackOverride) -> ClipOverrides:
    return ClipOverrides(track=list(entries))


def test_which_overrides_confirm_a_child():
    assert confirms_child(ROSTER, _overrides(TrackOverride(id=0, subject="C01")))
    assert confirms_child(None, _overrides(TrackOverride(id=2, role="child")))
    assert not confirms_child(ROSTER, _overrides(TrackOverride(id=0, subject="M01"), TrackOverride(id=1, drop=True)))
    assert not confirms_child(ROSTER, _overrides(TrackOverride(id=0, subject="NOBODY")))
    assert not confirms_child(None, _overrides(TrackOverride(id=0, subject="C01")))  # no roster: no role for the label
    assert not confirms_child(ROSTER, None)  # a roster lists a study's children, not a session's


def test_lowered_thresholds_never_raise_one():
    track = TrackConfig().for_confirmed_child()
    assert (track.min_score, track.high_score, track.birth_score, track.flag_keypoint_confidence) == (0.1, 0.35, 0.4, 0.3)
    assert TrackConfig(birth_score=0.3, min_score=0.05).for_confirmed_child().birth_score == 0.3
    assert TrackConfig(birth_score=0.3, min_score=0.05).for_confirmed_child().min_score == 0.05
    assert KeypointsConfig().for_confirmed_child().min_detection_confidence == 0.3
    assert KeypointsConfig(min_detection_confidence=0.2).for_confirmed_child().min_detection_confidence == 0.2
    assert TrackConfig().for_confirmed_child().for_confirmed_child() == TrackConfig().for_confirmed_child()


def _weak_infant_clip(seed: int, jitter: float):
    """An infant lying on a mat, scored and seen weakly (a dim incubator), beside a standing adult."""
    rng = np.random.default_rng(seed)
    frames, truth = [], []
    for t in range(N):
        adult_box = (420.0, 120.0, 540.0, 440.0)
        infant = figure_points((150 + 0.5 * t, 360, 290 + 0.5 * t, 420), confidence=0.4, turn_deg=90)
        infant[:, :2] += rng.uniform(-jitter, jitter, (len(infant), 2))
        frames.append(FrameDetections(frame=t, persons=[stick_person(adult_box), person_from(infant, score=0.45)]))
        adult = np.array(stick_person(adult_box).keypoints)[:, :2]
        truth.append([Truth(0, adult, adult_box), Truth(1, infant[:, :2], (*infant[:, :2].min(0), *infant[:, :2].max(0)))])
    return frames, truth


@pytest.mark.parametrize("seed,jitter", [(0, 0.0), (1, 1.0), (2, 1.5)])
def test_a_weak_infant_is_tracked_with_a_confirmed_childs_thresholds(seed, jitter):
    frames, truth = _weak_infant_clip(seed, jitter)
    plain = score_clip(truth, list(tracked_frames(frames, track_clip(frames, TrackConfig()), include_flagged=True)))
    confirmed = score_clip(truth, list(tracked_frames(frames, track_clip(frames, TrackConfig().for_confirmed_child()), include_flagged=True)))
    assert plain.found_share[1] == 0.0 and plain.found_share[0] == 1.0
    assert confirmed.found_share == {0: 1.0, 1: 1.0}
    for scores in (plain, confirmed):
        assert scores.false_tracks == 0 and scores.double_frames == 0 and scores.id_switches == 0


def test_the_runner_searches_harder_only_where_a_child_is_confirmed(tmp_path):
    """Two still images with the same imported detections (a weak infant and an adult); the
    steward's override of the first names a track as the roster child. Only that clip's
    keypoints and track units get the lower thresholds, and only there is the infant tracked."""
    import cv2

    from anonymizer.core.pseudonym import clip_pseudonym
    from anonymizer.detect.importers import write_anonymizer
    from anonymizer.fit.stage import make_fit_cues
    from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
    from anonymizer.pipeline.executor import InlineExecutor
    from anonymizer.pipeline.runner import run_pipeline, source_digest
    from anonymizer.track.clip import TrackingSummary
    from anonymizer.track.stage import SUMMARY_FILE

    secret = b"confirmed-child-test-secret-0123"
    frames, _ = _weak_infant_clip(0, 0.0)
    private = tmp_path / "private"
    sources = []
    for name, shade in (("confirmed.png", 90), ("plain.png", 100)):
        source = private / name
        source.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(source), np.full((480, 640, 3), shade, np.uint8))
        write_anonymizer(source.with_name(name + ".keypoints.json"), [FrameDetections(frame=0, persons=frames[0].persons)])
        sources.append(source)
    roster = private / "roster.csv"
    roster.write_text("label,role,age_months,sex,height_cm,consent\nC01,child,9,,,yes\n", encoding="utf-8")
    overrides = private / "overrides"
    overrides.mkdir()
    confirmed_id = clip_pseudonym(secret, source_digest(sources[0]))
    (overrides / f"{confirmed_id}.toml").write_text('[[track]]\nid = 1\nsubject = "C01"\n', encoding="utf-8")

    seen: dict[tuple[str, str], object] = {}

    class UpToTheFit(InlineExecutor):
        """Runs the stages up to the track for real; every later unit fails (not under test)."""

        def run(self, fn, units, on_progress):
            def unit(spec, progress):
                seen[(spec.stage, spec.clip_id)] = spec
                if spec.stage not in ("ingest", "keypoints", "track"):
                    raise RuntimeError("not under test")
                return fn(spec, progress)

            return super().run(unit, units, on_progress)

    config = PipelineConfig(executor=ExecutorConfig(kind="inline"), keypoints=KeypointsConfig(detector="import"))
    out = tmp_path / "out"
    run_pipeline(config, sources, out, private / "map", secret, executor=UpToTheFit(), fit_cues=make_fit_cues(None, roster, overrides))
    plain_id = clip_pseudonym(secret, source_digest(sources[1]))
    assert seen[("keypoints", confirmed_id)].config.min_detection_confidence == 0.3
    assert seen[("keypoints", plain_id)].config.min_detection_confidence == 0.5
    assert seen[("track", confirmed_id)].config == TrackConfig().for_confirmed_child()
    assert seen[("track", plain_id)].config == TrackConfig()
    people = {}
    for clip_id in (confirmed_id, plain_id):
        spec = seen[("track", clip_id)]
        summary = TrackingSummary.model_validate_json((out / "work" / "track" / spec.key / SUMMARY_FILE).read_text(encoding="utf-8"))
        people[clip_id] = [t for t in summary.tracks if t.rejected is None]
    assert len(people[confirmed_id]) == 2 and len(people[plain_id]) == 1


def test_a_rerun_with_a_confirmed_child_keeps_the_ids_the_steward_named(tmp_path):
    """The steward looks at a plain run of a clip: an adult (track 0), a sibling who walks in at
    frame 5 (track 1) and a child seen weakly until frame 10, tracked only from there (track 2),
    and names track 2 as the roster child. The rerun's lower thresholds track the child from
    frame 0, ahead of the sibling; track 2 must still be the child, not the sibling."""
    import cv2

    from anonymizer.core.pseudonym import clip_pseudonym
    from anonymizer.detect.importers import write_anonymizer
    from anonymizer.fit.stage import make_fit_cues
    from anonymizer.pipeline.config import ExecutorConfig, PipelineConfig
    from anonymizer.pipeline.executor import InlineExecutor
    from anonymizer.pipeline.runner import run_pipeline, source_digest
    from anonymizer.track.clip import TrackingSummary
    from anonymizer.track.stage import SUMMARY_FILE

    secret = b"confirmed-child-ids-secret-01234"
    private = tmp_path / "private"
    source = private / "session"
    source.mkdir(parents=True)
    frames = []
    for t in range(20):
        cv2.imwrite(str(source / f"{t:04d}.png"), np.full((480, 640, 3), 80 + t, np.uint8))
        persons = [stick_person((420.0, 120.0, 540.0, 440.0))]
        child = (240.0 + t, 200.0, 320.0 + t, 440.0)
        persons.append(stick_person(child) if t >= 10 else stick_person(child, score=0.45, confidence=0.4))
        if t >= 5:
            persons.append(stick_person((40.0 + 2 * t, 160.0, 140.0 + 2 * t, 440.0)))
        frames.append(FrameDetections(frame=t, persons=persons))
    write_anonymizer(private / "session.keypoints.json", frames)
    roster = private / "roster.csv"
    roster.write_text("label,role,age_months,sex,height_cm,consent\nC01,child,30,,,yes\n", encoding="utf-8")
    overrides = private / "overrides"
    overrides.mkdir()
    clip_id = clip_pseudonym(secret, source_digest(source))
    track_keys = []

    class UpToTheTrack(InlineExecutor):
        def run(self, fn, units, on_progress):
            def unit(spec, progress):
                if spec.stage not in ("ingest", "keypoints", "track"):
                    raise RuntimeError("not under test")
                if spec.stage == "track":
                    track_keys.append(spec.key)
                return fn(spec, progress)

            return super().run(unit, units, on_progress)

    config = PipelineConfig(executor=ExecutorConfig(kind="inline"), keypoints=KeypointsConfig(detector="import"))
    out = tmp_path / "out"

    def tracks_of_run() -> dict[int, tuple[int, int]]:
        run_pipeline(config, [source], out, private / "map", secret, executor=UpToTheTrack(), fit_cues=make_fit_cues(None, roster, overrides))
        summary = TrackingSummary.model_validate_json((out / "work" / "track" / track_keys[-1] / SUMMARY_FILE).read_text(encoding="utf-8"))
        return {t.track_id: (t.first_frame, t.observed_frames) for t in summary.tracks if t.rejected is None}

    assert tracks_of_run() == {0: (0, 20), 1: (5, 15), 2: (10, 10)}
    (overrides / f"{clip_id}.toml").write_text('[[track]]\nid = 2\nsubject = "C01"\n', encoding="utf-8")
    assert tracks_of_run() == {0: (0, 20), 1: (5, 15), 2: (0, 20)}
    assert len(set(track_keys)) == 2
