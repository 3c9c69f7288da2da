"""The released shape: generalised with the real anny body and with SMPL-A (on the synthetic
SMPL-format model), posed into the released joints, and the fitted values left untouched under
mitigation none."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.shapes.mitigation import (
    FOOT_KEYPOINTS,
    check_generalisable,
    clip_shapes_digest,
    compute_released_shapes,
    height_body,
    height_function,
    released_frames,
    released_track,
)
from anonymizer.shapes.records import ReleasedShapes
from anonymizer.body.anny_model import PHENOTYPE_LABELS, POSE_BONES, AnnyBody, years_to_age_param
from anonymizer.core.errors import StageError
from anonymizer.core.records import KEYPOINT_NAMES, Camera, FitFrame, FitTrack, Person2D
from anonymizer.package.session import SessionInfo, fit_batches

CAMERA = Camera(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
AGE_BAND = ReidConfig(mitigation=Mitigation.AGE_BAND)


@pytest.fixture(scope="module")
def body():
    return AnnyBody(dtype=torch.float64)


def _phenotype(body, age_years, target_m, **fixed):
    """A fitted-looking phenotype of the given age whose height parameter makes it ``target_m`` tall."""
    from anonymizer.shapes.generalise import solve_height_param

    pheno = {"gender": 0.5, "age": 0.5, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5, **fixed}
    pheno["age"] = float(years_to_age_param(torch.tensor(age_years, dtype=torch.float64)))
    return solve_height_param(pheno, target_m, height_function(body))


def _track(body, track_id, age_years, height_m, body_model="anny", **fixed):
    pheno = _phenotype(body, age_years, height_m, **fixed)
    return FitTrack(
        track_id=track_id, subject_id=f"s{track_id:015d}", body_model=body_model, pose_bones=list(POSE_BONES), phenotype=pheno,
        age_years=age_years, height_m=height_function(body)(pheno), height_sd_m=0.02, scale_cues=["roster_age"],
        first_frame=0, last_frame=3, n_frames=4, mean_reprojection_error_px=1.5,
    )


def _frames(body, track, n=4, seed=0):
    """FitFrame records posed with the track's fitted shape, as the fit writes them (any body model)."""
    rng = np.random.default_rng(seed)
    orient = body.camera_facing_orient(n).to(torch.float64)
    transl = torch.tensor([[0.1 * i, 0.2, 3.0] for i in range(n)], dtype=torch.float64)
    pose = torch.tensor(rng.normal(0, 0.2, (n, len(body.pose_bones), 3)), dtype=torch.float64)
    shape = torch.tensor([[track.phenotype[k] for k in body.shape_labels]], dtype=torch.float64)
    with torch.no_grad():
        joints = body.pose(shape, orient, transl, pose).keypoints.numpy()
    return [
        FitFrame(
            track_id=track.track_id, frame=i, global_orient=tuple(orient[i].tolist()), transl=tuple(transl[i].tolist()),
            body_pose=pose[i].reshape(-1).tolist(), joints3d=[tuple(p) for p in joints[i]], reprojection_error_px=1.0, observed=True,
        )
        for i in range(n)
    ]


def test_age_band_gives_two_children_of_one_band_the_same_shape_at_the_rounded_height(body):
    # Two different children of the 6-10 band whose heights both round to 1.15 m.
    alice = _track(body, 1, 6.5, 1.131, gender=0.9, muscle=0.3, weight=0.7, proportions=0.2)
    bruno = _track(body, 2, 8.7, 1.168, gender=0.1, muscle=0.7, weight=0.35, proportions=0.8)
    assert alice.phenotype != bruno.phenotype
    a, b = compute_released_shapes([("clipA", alice), ("clipB", bruno)], AGE_BAND, body)
    assert a.generalised and b.generalised
    assert a.phenotype == b.phenotype and a.height_m == b.height_m and a.age_years == b.age_years
    assert a.phenotype != alice.phenotype
    assert a.height_m == pytest.approx(1.15, abs=1e-4)  # rounded to 5 cm
    assert a.height_m == height_function(body)(a.phenotype)  # and it is what the released mesh stands
    assert a.age_years == pytest.approx(8.0, abs=1e-6)  # the band's middle, not the fitted age
    assert a.height_sd_m is None
    assert {k: a.phenotype[k] for k in ("gender", "muscle", "weight", "proportions")} == dict.fromkeys(("gender", "muscle", "weight", "proportions"), 0.5)


def test_k_anonymous_tracks_share_one_shape_and_its_standing_height(body):
    tracks = [_track(body, i, 4.0 + i, 1.0 + 0.05 * i, gender=0.1 * i) for i in range(4)]
    shapes = compute_released_shapes([(f"clip{i}", t) for i, t in enumerate(tracks)], ReidConfig(mitigation=Mitigation.K_ANONYMOUS, k=2), body)
    for s in shapes:
        same = [o for o in shapes if o.phenotype == s.phenotype]
        assert len(same) >= 2 and s.height_m == pytest.approx(height_function(body)(s.phenotype))


def test_released_joints_are_the_released_shape_posed_with_the_feet_kept(body):
    track = _track(body, 1, 7.0, 1.272, weight=0.9, proportions=0.1)
    records = _frames(body, track)
    (shape,) = compute_released_shapes([("clip", track)], AGE_BAND, body)
    released = list(released_frames(body, shape, records))
    assert [r.frame for r in released] == [r.frame for r in records]
    orient = torch.tensor([r.global_orient for r in released], dtype=torch.float64)
    transl = torch.tensor([r.transl for r in released], dtype=torch.float64)
    pose = torch.tensor([r.body_pose for r in released], dtype=torch.float64).reshape(len(released), -1, 3)
    pheno = torch.tensor([[shape.phenotype[k] for k in PHENOTYPE_LABELS]], dtype=torch.float64)
    with torch.no_grad():
        expected = body.pose(pheno, orient, transl, pose).keypoints.numpy()
    joints = np.array([r.joints3d for r in released])
    fitted = np.array([r.joints3d for r in records])
    np.testing.assert_allclose(joints, expected, atol=1e-9)
    assert np.abs(joints - fitted).max() > 0.01  # the shape did change the joints
    np.testing.assert_allclose(joints[:, FOOT_KEYPOINTS].mean(1), fitted[:, FOOT_KEYPOINTS].mean(1), atol=1e-9)
    for r, f in zip(released, records):
        assert (r.global_orient, r.body_pose, r.observed, r.reprojection_error_px) == (f.global_orient, f.body_pose, f.observed, f.reprojection_error_px)
    assert released_track(track, shape).phenotype == shape.phenotype and released_track(track, shape).height_m == shape.height_m


def test_mitigation_none_packages_the_fitted_values(body):
    track = _track(body, 3, 5.0, 1.09, muscle=0.2)
    records = _frames(body, track, seed=3)
    (shape,) = compute_released_shapes([("clip", track)], ReidConfig(mitigation=Mitigation.NONE), None)
    assert not shape.generalised and released_track(track, shape) is track
    assert list(released_frames(body, shape, records)) == records
    info = SessionInfo.from_fit(released_track(track, shape), "clip", 25.0, CAMERA, KEYPOINT_NAMES, shape)
    assert info == SessionInfo.from_fit(track, "clip", 25.0, CAMERA, KEYPOINT_NAMES)
    assert (info.phenotype, info.height_m, info.height_sd_m, info.age_years) == (track.phenotype, track.height_m, track.height_sd_m, track.age_years)
    person = Person2D(box=(0.0, 0.0, 10.0, 10.0), score=0.9, keypoints=[(1.0, 2.0, 0.9)] * len(KEYPOINT_NAMES))
    (batch,) = fit_batches(info, released_frames(body, shape, records), [(0, person)])
    np.testing.assert_array_equal(batch.joints3d, np.array([r.joints3d for r in records]))
    np.testing.assert_array_equal(batch.transl, np.array([r.transl for r in records]))


def test_a_changed_mitigation_changes_the_clip_digest():
    def digest(config):
        return clip_shapes_digest(ReleasedShapes(mitigation=config, fit_keys=["f"], shapes=[]), "clip")

    assert digest(AGE_BAND) != digest(ReidConfig(mitigation=Mitigation.NONE)) != digest(ReidConfig(mitigation=Mitigation.K_ANONYMOUS))
    assert digest(AGE_BAND) == digest(ReidConfig())


def test_a_body_model_without_a_generalisation_is_refused_unless_mitigation_is_none(body):
    other = _track(body, 4, 6.0, 1.1, body_model="other")
    with pytest.raises(StageError, match="anny and smpl-a shapes only"):
        check_generalisable("clip", [other], AGE_BAND)
    with pytest.raises(StageError, match="anny and smpl-a shapes only"):
        compute_released_shapes([("clip", other)], ReidConfig(mitigation=Mitigation.K_ANONYMOUS), body)
    check_generalisable("clip", [other], ReidConfig(mitigation=Mitigation.NONE))
    (shape,) = compute_released_shapes([("clip", other)], ReidConfig(mitigation=Mitigation.NONE), None)
    assert shape.phenotype == other.phenotype


# --- SMPL-A (the synthetic SMPL-format model) ------------------------------------------------


@pytest.fixture(scope="module")
def smpla_files(tmp_path_factory):
    from synthetic_smpl import write_synthetic_smpl

    return write_synthetic_smpl(tmp_path_factory.mktemp("smpl"))


@pytest.fixture(scope="module")
def smpla(smpla_files):
    """The body the runner solves released heights with, for an SMPL-A fit config."""
    from anonymizer.fit.config import FitConfig

    config = FitConfig(body_model="smpl-a", model_path=smpla_files.model_path, kid_template_path=smpla_files.kid_template_path)
    return height_body(config)


def _smpla_track(body, track_id, betas, height_m):
    """A fitted-looking SMPL-A track: the given betas, alpha solved so it stands ``height_m`` tall."""
    from anonymizer.shapes.generalise import solve_alpha

    shape = solve_alpha({f"beta{i}": float(b) for i, b in enumerate(betas)}, height_m, height_function(body))
    return FitTrack(
        track_id=track_id, subject_id=f"s{track_id:015d}", body_model="smpl-a", pose_bones=list(body.pose_bones), phenotype=shape,
        age_years=None, height_m=height_function(body)(shape), height_sd_m=0.02, scale_cues=["measured_height"],
        first_frame=0, last_frame=3, n_frames=4, mean_reprojection_error_px=1.5,
    )


def test_the_shape_orders_are_the_body_models_own_labels(smpla):
    from anonymizer.shapes.generalise import SHAPE_ORDERS

    assert smpla.name == "smpl-a" and smpla.dtype == torch.float64 and smpla.device.type == "cpu"
    assert SHAPE_ORDERS == {"anny": PHENOTYPE_LABELS, "smpl-a": smpla.shape_labels}


def test_smpla_age_band_releases_the_mean_shape_at_the_rounded_height(smpla):
    # Two children of different build whose heights both round to 1.15 m: SMPL-A has no age,
    # so the band is the height step alone.
    ada = _smpla_track(smpla, 1, [0.8, -0.5, 0.3, 0, 0, 0.2, 0, 0, 0, 0], 1.131)
    ben = _smpla_track(smpla, 2, [-0.6, 0.4, -0.2, 0.1, 0, 0, 0, 0, 0.3, 0], 1.168)
    assert ada.phenotype != ben.phenotype
    a, b = compute_released_shapes([("clipA", ada), ("clipB", ben)], AGE_BAND, smpla)
    assert a.generalised and b.generalised and a.body_model == b.body_model == "smpl-a"
    assert a.phenotype == b.phenotype and a.height_m == b.height_m
    assert set(a.phenotype) == set(smpla.shape_labels)
    assert all(a.phenotype[f"beta{i}"] == 0.0 for i in range(10))  # SMPL's mean shape
    assert a.phenotype["alpha"] != ada.phenotype["alpha"]
    assert a.height_m == pytest.approx(1.15, abs=1e-4)  # rounded to 5 cm
    assert a.height_m == height_function(smpla)(a.phenotype)  # and it is what the released mesh stands
    assert a.age_years is None and a.height_sd_m is None
    assert released_track(ada, a).phenotype == a.phenotype and released_track(ada, a).age_years is None


def test_smpla_k_anonymous_releases_cluster_means_of_betas_and_alpha(smpla):
    rng = np.random.default_rng(5)
    tracks = [_smpla_track(smpla, i, rng.normal(0, 0.5, 10), 1.0 + 0.06 * i) for i in range(5)]
    shapes = compute_released_shapes([(f"clip{i}", t) for i, t in enumerate(tracks)], ReidConfig(mitigation=Mitigation.K_ANONYMOUS, k=2), smpla)
    for s in shapes:
        members = [t for t, o in zip(tracks, shapes) if o.phenotype == s.phenotype]
        assert len(members) >= 2
        for label in smpla.shape_labels:
            assert s.phenotype[label] == pytest.approx(np.mean([t.phenotype[label] for t in members]), abs=1e-12)
        assert s.height_m == pytest.approx(height_function(smpla)(s.phenotype)) and s.age_years is None
    assert len({tuple(s.phenotype.values()) for s in shapes}) == 2  # five tracks, k = 2: two clusters


def test_smpla_released_joints_are_the_released_shape_posed_with_the_feet_kept(smpla):
    track = _smpla_track(smpla, 1, [1.0, -0.8, 0.5, 0, 0, 0, 0, 0, 0, 0], 1.27)
    records = _frames(smpla, track)
    (shape,) = compute_released_shapes([("clip", track)], AGE_BAND, smpla)
    released = list(released_frames(smpla, shape, records))
    orient = torch.tensor([r.global_orient for r in released], dtype=torch.float64)
    transl = torch.tensor([r.transl for r in released], dtype=torch.float64)
    pose = torch.tensor([r.body_pose for r in released], dtype=torch.float64).reshape(len(released), -1, 3)
    params = torch.tensor([[shape.phenotype[k] for k in smpla.shape_labels]], dtype=torch.float64)
    with torch.no_grad():
        expected = smpla.pose(params, orient, transl, pose).keypoints.numpy()
    joints = np.array([r.joints3d for r in released])
    fitted = np.array([r.joints3d for r in records])
    np.testing.assert_allclose(joints, expected, atol=1e-9)
    assert np.abs(joints - fitted).max() > 0.01  # the shape did change the joints
    np.testing.assert_allclose(joints[:, FOOT_KEYPOINTS].mean(1), fitted[:, FOOT_KEYPOINTS].mean(1), atol=1e-9)
    for r, f in zip(released, records):
        assert (r.global_orient, r.body_pose, r.frame) == (f.global_orient, f.body_pose, f.frame)


def test_a_run_generalises_the_fits_of_its_own_body_model_only(body, smpla):
    anny_track = _track(body, 1, 6.0, 1.1)
    smpla_track = _smpla_track(smpla, 2, [0.0] * 10, 1.1)
    with pytest.raises(StageError, match="one body model"):
        compute_released_shapes([("clipA", anny_track), ("clipB", smpla_track)], AGE_BAND, smpla)
    with pytest.raises(StageError, match="one body model"):
        compute_released_shapes([("clipB", smpla_track)], ReidConfig(mitigation=Mitigation.K_ANONYMOUS), body)


def test_the_card_states_the_mitigation_applied():
    from anonymizer.package.card import shape_text

    assert "not generalised" in shape_text(ReidConfig(mitigation=Mitigation.NONE))
    assert "age band" in shape_text(AGE_BAND) and "5 cm" in shape_text(AGE_BAND)
    assert "k = 4" in shape_text(ReidConfig(mitigation=Mitigation.K_ANONYMOUS, k=4))
    assert "not recorded" in shape_text(None)
    smpla = shape_text(AGE_BAND, "smpl-a")
    assert "mean shape (all betas 0)" in smpla and "no age is stated" in smpla and "band edges" not in smpla
    assert "betas and `alpha`" in shape_text(ReidConfig(mitigation=Mitigation.K_ANONYMOUS), "smpl-a")
