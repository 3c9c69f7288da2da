"""The fit with the keypoint estimator: size and age from the picture itself, honest SDs, roles
from the estimate, the roster adult's prior, and fine-tuning on a run's own fits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anonymizer.core.records import Role
from anonymizer.fit.aionhmr import choose_start, fit_sequence
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import SubjectPrior
from anonymizer.track.config import RolesConfig
from anonymizer.track.roles import Roster, RosterSubject, TrackEvidence, assign_roles, propose_role


@pytest.fixture(scope="module")
def body():
    from anonymizer.body.anny_model import AnnyBody

    return AnnyBody()


@pytest.fixture(scope="module")
def estimator():
    from anonymizer.estimate.model import KeypointEstimator

    return KeypointEstimator.load()


def _subject_keypoints(body, age, z, action, seed, frames=6, jitter_px=2.0):
    """The default detector's 2D keypoints (+ jitter) of an anny subject ``z`` WHO SD off the
    median height."""
    from anonymizer.demo.synth import SynthSpec, synth_camera, synthesize_truth, who_height_param

    spec = SynthSpec(
        age_years=age, action=action, seconds=frames * 3 / 25, fps=25, width=640, height=480, distance_m=2.5 if age < 3 else 4.0,
        height_param=who_height_param(body, age, z), seed=seed,
    )  # fmt: skip
    truth = synthesize_truth(spec)
    rng = np.random.default_rng(seed)
    # Where the pipeline's default detector (MediaPipe) marks anny's keypoints: its ears sit
    # inside anny's, and the estimator reads that definition (estimate/detector_map.py).
    from anonymizer.estimate.detector_map import load_shipped_map

    true2d = load_shipped_map().apply(torch.as_tensor(np.stack([np.asarray(f.keypoints2d) for f in truth.frames[::3]]))).numpy()
    frames_kp = [np.column_stack([points + rng.normal(0, jitter_px, (23, 2)), np.full(23, 0.9)]) for points in true2d]
    return np.stack(frames_kp), synth_camera(spec), truth.height_m


# Off the median, in poses the start poses were not written for, with a pixel or two of jitter.
SUBJECTS = ((1.0, -1.5, "crawl", 11), (2.5, 1.8, "stand", 12), (8.0, -1.8, "walk", 13), (35.0, 1.5, "arms_up", 14))


@pytest.mark.xfail(
    strict=True,
    reason="issue 12 open: keypoints-only mean |height error| 13.5 % on these four (infant 12, toddler 15, child 9, "
    "adult 18 %) against the 10 % target; benchmarks/fit_accuracy.py measures the same on MediaPipe detections",
)
def test_keypoints_alone_put_infants_and_adults_at_their_size(body, estimator):
    errors = []
    for age, z, action, seed in SUBJECTS:
        keypoints, camera, true_height = _subject_keypoints(body, age, z, action, seed)
        estimate = estimator.estimate(keypoints)
        fit = next(iter(fit_sequence(body, camera, keypoints, FitConfig(), estimate=estimate)))
        error = abs(fit.height_m - true_height) / true_height
        errors.append(error)
        # The reported SD is at least the estimate's (more where the fit moved off it), and it
        # covers the error (2 SD, with room).
        assert fit.height_sd_m >= estimate.height_sd_m * fit.height_m / estimate.height_m * (1 - 1e-9)
        assert abs(fit.height_m - true_height) <= 2.5 * fit.height_sd_m, (age, fit.height_m, true_height, fit.height_sd_m)
        assert fit.age_sd_years is not None and fit.age_sd_years > 0
    assert max(errors) < 0.2 and float(np.mean(errors)) < 0.1, errors


def test_keypoints_alone_tell_an_infant_from_an_adult(body, estimator):
    """What the keypoints alone do reach: an infant fitted infant-sized (not a six-year-old), an
    adult adult-sized, each within 20 % of the truth and inside 2.5 reported SD."""
    fitted = {}
    for age, z, action, seed in SUBJECTS:
        keypoints, camera, true_height = _subject_keypoints(body, age, z, action, seed)
        estimate = estimator.estimate(keypoints)
        fit = next(iter(fit_sequence(body, camera, keypoints, FitConfig(), estimate=estimate)))
        assert abs(fit.height_m - true_height) / true_height < 0.2, (age, fit.height_m, true_height)
        assert abs(fit.height_m - true_height) <= 2.5 * fit.height_sd_m, (age, fit.height_m, true_height, fit.height_sd_m)
        fitted[age] = fit.height_m
    assert fitted[1.0] < 0.9 and fitted[35.0] > 1.35 and fitted[1.0] < fitted[2.5] < fitted[35.0], fitted


def test_without_the_estimator_the_fit_stays_near_its_start(body):
    """What the issue saw: with the fixed start the infant comes out child-sized."""
    keypoints, camera, true_height = _subject_keypoints(body, 1.0, -1.5, "crawl", 11)
    fit = next(iter(fit_sequence(body, camera, keypoints, FitConfig(estimator="none"))))
    assert fit.height_m > 1.3 * true_height


def test_a_fit_moved_off_the_estimate_reports_the_move_in_its_sd(body, estimator):
    """Keypoints only, the SD is the estimate's where the fit kept its height, and grows with how
    far the fit moved it: nothing measured the new size, so the truth may lie at either."""
    import dataclasses

    from anonymizer.fit.aionhmr import _keypoints_only_height_sd

    keypoints, _, _ = _subject_keypoints(body, 8.0, 1.0, "walk", 21)
    estimate = estimator.estimate(keypoints)
    rel = estimate.height_sd_m / estimate.height_m
    assert _keypoints_only_height_sd(estimate.height_m, estimate) == pytest.approx(estimate.height_sd_m, rel=1e-9)
    for moved in (0.8, 0.9, 1.1, 1.25):
        height = estimate.height_m * moved
        sd = _keypoints_only_height_sd(height, estimate)
        # Both the estimate's reading and the fit's height lie inside the reported spread.
        assert sd / height > rel and abs(height - estimate.height_m) <= sd * 1.0001, (moved, sd)
    # A confident estimate that the fit left far behind is no longer confident.
    sharp = dataclasses.replace(estimate, height_sd_m=0.02 * estimate.height_m)
    assert _keypoints_only_height_sd(0.7 * estimate.height_m, sharp) > 0.3 * 0.7 * estimate.height_m


def test_age_starts_only_with_an_estimate_and_without_a_scale_cue(body, estimator):
    keypoints, camera, _ = _subject_keypoints(body, 2.5, 0.0, "stand", 3, frames=3)
    config = FitConfig()
    estimate = estimator.estimate(keypoints)
    assert choose_start(body, camera, keypoints, config, prior=SubjectPrior(age_months=30), estimate=estimate) is None
    assert choose_start(body, camera, keypoints, config, floor=(np.array([0.0, -1.0, 0.0]), 1.0), estimate=estimate) is None
    assert choose_start(body, camera, keypoints, config.model_copy(update={"age_starts_years": ()}), estimate=estimate) is None
    assert choose_start(body, camera, keypoints, config) is None, "reprojection alone cannot compare sizes"
    start = choose_start(body, camera, keypoints, config, estimate=estimate)
    assert start is not None and start.shape == (len(body.shape_labels),)


def test_a_roster_age_outranks_the_estimate(body, estimator):
    keypoints, camera, _ = _subject_keypoints(body, 2.5, 0.0, "stand", 4, frames=3)
    estimate = estimator.estimate(keypoints)
    fit = next(iter(fit_sequence(body, camera, keypoints, FitConfig(), prior=SubjectPrior(age_months=30), estimate=estimate)))
    from anonymizer.body.growth import height_for_age

    assert fit.cues[0].value == "roster_age"
    assert fit.height_sd_m == pytest.approx(height_for_age(30)[1], rel=1e-6)
    assert fit.age_sd_years == pytest.approx(FitConfig().age_prior_sd_years)


def test_roles_come_from_the_estimate_with_a_confidence():
    config = RolesConfig()
    adult = TrackEvidence(track_id=0, subject_id="a", apparent_age_years=12.0, height_m=1.4, adult_probability=0.93)
    child = TrackEvidence(track_id=1, subject_id="b", apparent_age_years=19.0, height_m=1.6, adult_probability=0.2)
    assert propose_role(adult, config) == Role.ADULT and propose_role(child, config) == Role.CHILD
    roles = [d.role for d in assign_roles([adult, child], config)]
    assert roles[0].role_confidence == pytest.approx(0.93) and roles[1].role_confidence == pytest.approx(0.8)
    assert not roles[0].confirmed and not roles[1].confirmed
    # Without an estimate the apparent age still decides, with no confidence claimed.
    plain = TrackEvidence(track_id=2, subject_id="c", apparent_age_years=30.0, height_m=1.7)
    assert propose_role(plain, config) == Role.ADULT
    assert assign_roles([plain], config)[0].role.role_confidence is None


def test_a_roster_adult_without_age_is_proposed_for_the_adult_track():
    roster = Roster(subjects=[
        RosterSubject(label="MUM", role=Role.ADULT, consent=False),
        RosterSubject(label="KID", role=Role.CHILD, age_months=26, consent=True),
    ])  # fmt: skip
    tracks = [
        TrackEvidence(track_id=0, subject_id="x", apparent_age_years=2.3, height_m=0.88, adult_probability=0.03),
        TrackEvidence(track_id=1, subject_id="y", apparent_age_years=30.0, height_m=1.66, adult_probability=0.97),
    ]
    decisions = assign_roles(tracks, RolesConfig(), roster)
    assert decisions[1].label == "MUM" and decisions[1].role.role == Role.ADULT and decisions[1].role.confirmed
    assert decisions[0].label == "KID" and not decisions[0].role.confirmed, "a child is only proposed"


def test_a_roster_adult_without_age_gives_an_adult_prior():
    from anonymizer.fit.stage import ADULT_PRIOR_YEARS, FitCues
    from anonymizer.track.roles import ClipOverrides, TrackOverride

    roster = Roster(subjects=[RosterSubject(label="MUM", role=Role.ADULT)])
    cues = FitCues(roster=roster, overrides=ClipOverrides(track=[TrackOverride(id=3, subject="MUM")]))
    prior = cues.prior_for(3)
    assert prior.age_months == ADULT_PRIOR_YEARS * 12 and prior.age_sd_years > 5


def test_an_adult_prior_moves_the_fit_to_adult_size(body):
    from anonymizer.fit.stage import ADULT_PRIOR_SD_YEARS, ADULT_PRIOR_YEARS

    keypoints, camera, true_height = _subject_keypoints(body, 35.0, 0.0, "stand", 5, frames=3)
    prior = SubjectPrior(age_months=ADULT_PRIOR_YEARS * 12, age_sd_years=ADULT_PRIOR_SD_YEARS)
    fit = next(iter(fit_sequence(body, camera, keypoints, FitConfig(estimator="none"), prior=prior)))
    assert fit.age_years > 17 and abs(fit.height_m - true_height) / true_height < 0.1


def _write_archive(work, body, scale_cues):
    """Sealed track and fit outputs of four clips of two synthetic subjects each, written with
    the stage store and each stage's own writers."""
    from anonymizer.core.artifacts import StageStore
    from anonymizer.core.records import FitFrame, FitTrack, Person2D, TrackedFrame, TrackedPerson
    from anonymizer.estimate.augment import corrupt
    from anonymizer.estimate.synthetic import generate
    from anonymizer.fit.stage import FitOutput
    from anonymizer.track.stage import TrackOutput

    data = generate(8, windows_per_subject=1, frames=8, seed=21, body=body)
    points, _ = corrupt(torch.as_tensor(data.keypoints3d), torch.as_tensor(data.focal), torch.Generator().manual_seed(0), strength=0.5)
    store = StageStore(work)
    labels = ("gender", "age", "muscle", "weight", "height", "proportions")
    for clip in range(4):
        track_key, fit_key = f"track{clip:04d}", f"fit{clip:04d}"
        people = (2 * clip, 2 * clip + 1)
        with store.writing("track", track_key, code_version="t", unit=f"clip{clip}", inputs=[], config={}) as writer:
            TrackOutput.write_frames(writer.folder, [
                TrackedFrame(frame=f, persons=[
                    TrackedPerson(track_id=t, person=Person2D(box=(0.0, 0.0, 10.0, 10.0), score=0.9, keypoints=[tuple(map(float, p)) for p in points[i, f].tolist()]))
                    for t, i in enumerate(people)
                ])
                for f in range(8)
            ])  # fmt: skip
        with store.writing("fit", fit_key, code_version="f", unit=f"clip{clip}", inputs=[track_key], config={}) as writer:
            tracks = [
                FitTrack(
                    track_id=t, subject_id=f"s{i}", body_model="anny", pose_bones=[], phenotype=dict(zip(labels, map(float, data.phenotype[i]))),
                    age_years=float(data.age_years[i]), height_m=float(data.height_m[i]), height_sd_m=0.03, scale_cues=list(scale_cues),
                    first_frame=0, last_frame=7, n_frames=8, mean_reprojection_error_px=3.0,
                )
                for t, i in enumerate(people)
            ]  # fmt: skip
            FitOutput.write_tracks(writer.folder, tracks)
            FitOutput.write_frames(writer.folder, [
                FitFrame(
                    track_id=t, frame=f, global_orient=tuple(map(float, data.global_orient[i, f])), transl=(0.0, 0.0, 3.0),
                    body_pose=data.body_pose[i, f].reshape(-1).tolist(), joints3d=[(0.0, 0.0, 3.0)] * 23, reprojection_error_px=3.0, observed=True,
                )
                for f in range(8)
                for t, i in enumerate(people)
            ])  # fmt: skip


def test_fine_tuning_on_a_runs_fits_reports_before_and_after(tmp_path, body):
    """Fine-tuned with one of four clips held back: weights that load, a report with both scores."""
    import json

    from anonymizer.estimate.model import KeypointEstimator
    from anonymizer.fit.finetune import REPORT_FILE, finetune

    _write_archive(tmp_path / "work", body, ["roster_age"])
    report = finetune(tmp_path / "work", tmp_path / "tuned", epochs=3)
    assert report["clips_held_back"] == 1 and report["clips_trained"] == 3
    assert report["windows_trained"] == 3 * 2 * 2
    for side in ("held_back_before", "held_back_after"):
        assert report[side]["windows"] == 4 and np.isfinite(report[side]["height_abs_err_pct"])
    tuned = KeypointEstimator.load(tmp_path / "tuned" / "aionhmr-b-kp.safetensors")
    assert tuned.meta["fine_tuned"]["epochs"] == 3
    assert min(tuned.meta["sd_calibration"]) >= 1.0
    assert json.loads((tmp_path / "tuned" / REPORT_FILE).read_text())["held_back_after"] == report["held_back_after"]


def test_fits_sized_by_keypoints_alone_teach_nothing_about_size(tmp_path, body):
    from anonymizer.core.errors import InputError
    from anonymizer.fit.finetune import collect, finetune

    _write_archive(tmp_path / "work", body, ["keypoints"])
    with pytest.raises(InputError, match="0 clip"):
        finetune(tmp_path / "work", tmp_path / "tuned", epochs=1)
    assert len(collect(tmp_path / "work", include_keypoints_only=True)) == 4
