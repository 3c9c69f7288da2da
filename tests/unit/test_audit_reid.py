"""Re-identification: the linkage attack, chance, and the two shape generalisations (anny and SMPL-A)."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.audit.reid import TrackFeatures, linkage_attack
from anonymizer.shapes.generalise import (
    SMPLA_ALPHA_RANGE,
    age_band_template,
    generalise_shapes,
    mdav_clusters,
    shape_order,
    shape_vectors,
    solve_alpha,
    solve_height_param,
)


def _years_to_param(years):
    return years / 100.0


def _height_of(phenotype):
    """A fake body: standing height grows with the height and age parameters, metres."""
    return 0.8 + 0.8 * phenotype["height"] + phenotype["age"]


def _tracks(n_people=4, clips_each=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for p in range(n_people):
        pheno = {k: float(rng.uniform(0.2, 0.8)) for k in ("gender", "age", "muscle", "weight", "height", "proportions")}
        height = float(rng.uniform(1.0, 1.4))
        for c in range(clips_each):
            jitter = {k: v + float(rng.normal(0, 0.005)) for k, v in pheno.items()}
            pose = rng.normal(0, 0.3, (20, 48))
            out.append(TrackFeatures(f"s{p}{c}", f"clip{p}{c}", f"P{p}", jitter, height + float(rng.normal(0, 0.003)), 6.0 + p * 0.2, pose))
    return out


def test_distinct_shapes_are_linked_far_above_chance():
    tracks = _tracks()
    result = linkage_attack([t.shape_vector() for t in tracks], [t.person for t in tracks], [t.clip_id for t in tracks], "shape")
    assert result.probes == 8 and result.top1 == 1.0
    assert result.chance == pytest.approx(1 / 7)


def test_unrelated_motion_links_about_as_often_as_chance():
    tracks = _tracks(n_people=10, clips_each=2, seed=4)
    result = linkage_attack([t.motion_vector() for t in tracks], [t.person for t in tracks], [t.clip_id for t in tracks], "motion")
    assert result.top1 <= 0.3


def test_no_probe_without_a_second_clip_of_someone():
    tracks = _tracks(clips_each=1)
    result = linkage_attack([t.shape_vector() for t in tracks], [t.person for t in tracks], [t.clip_id for t in tracks], "shape")
    assert result.probes == 0 and result.top1 is None and result.chance is None


def test_age_band_snapping_removes_the_shape_signal():
    tracks = _tracks()
    config = ReidConfig(mitigation=Mitigation.AGE_BAND, height_round_cm=50.0)
    shapes = generalise_shapes(tracks, config, _years_to_param, _height_of)
    assert all(p["gender"] == 0.5 and p["age"] == pytest.approx(0.08) for p, _ in shapes)  # all in the 6-10 band
    assert {round(h, 6) for _, h in shapes} <= {1.0, 1.5}
    assert all(h == _height_of(p) for p, h in shapes)  # the released height is what the shape stands
    result = linkage_attack(shape_vectors(shapes), [t.person for t in tracks], [t.clip_id for t in tracks], "shape")
    assert result.top1 < 0.5


def test_tied_candidates_count_as_a_random_pick():
    vectors = [np.zeros(2)] * 4
    result = linkage_attack(vectors, ["A", "A", "B", "B"], ["c1", "c2", "c3", "c4"], "shape")
    assert result.top1 == pytest.approx(1 / 3) == pytest.approx(result.chance)


def test_age_band_template_picks_the_band_middle():
    config = ReidConfig()
    assert age_band_template(4.0, config, _years_to_param)["age"] == pytest.approx(0.045)
    assert age_band_template(70.0, config, _years_to_param)["age"] == pytest.approx(0.415)  # last band: 18-65


@pytest.mark.parametrize("n,k", [(7, 3), (12, 3), (5, 2), (2, 3)])
def test_mdav_groups_hold_at_least_k(n, k):
    x = np.random.default_rng(n).normal(size=(n, 3))
    groups = mdav_clusters(x, k)
    assert sorted(i for g in groups for i in g) == list(range(n))
    assert all(len(g) >= min(k, n) for g in groups)


def test_k_anonymous_shapes_are_shared_by_k_subjects():
    tracks = _tracks(n_people=6)
    shapes = generalise_shapes(tracks, ReidConfig(mitigation=Mitigation.K_ANONYMOUS, k=4), _years_to_param, _height_of)
    vectors = [tuple(v) for v in shape_vectors(shapes)]
    assert min(vectors.count(v) for v in vectors) >= 4
    assert all(h == _height_of(p) for p, h in shapes)
    none = generalise_shapes(tracks, ReidConfig(mitigation=Mitigation.NONE), _years_to_param, _height_of)
    assert [p for p, _ in none] == [t.phenotype for t in tracks] and [h for _, h in none] == [t.height_m for t in tracks]


def test_height_parameter_is_solved_to_the_target_or_clamped():
    base = {"gender": 0.5, "age": 0.08, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5}
    assert _height_of(solve_height_param(base, 1.25, _height_of)) == pytest.approx(1.25, abs=1e-6)
    assert solve_height_param(base, 5.0, _height_of)["height"] == pytest.approx(1.0, abs=1e-6)
    assert solve_height_param(base, 0.1, _height_of)["height"] == pytest.approx(0.0, abs=1e-6)


# --- SMPL-A: ten betas and alpha, no age ------------------------------------------------------

SMPLA_LABELS = tuple(f"beta{i}" for i in range(10)) + ("alpha",)


def _smpla_height_of(shape):
    """A fake SMPL-A: an adult of 1.7 m at alpha 0 shrinking along the kid direction, metres."""
    return 1.7 - 0.8 * shape["alpha"] + 0.02 * shape["beta0"]


def _smpla_tracks(n_people=4, clips_each=2, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for p in range(n_people):
        shape = {k: float(rng.normal(0, 1)) for k in SMPLA_LABELS[:-1]} | {"alpha": float(rng.uniform(0.3, 0.8))}
        for c in range(clips_each):
            jitter = {k: v + float(rng.normal(0, 0.005)) for k, v in shape.items()}
            pose = rng.normal(0, 0.3, (20, 69))
            out.append(TrackFeatures(f"s{p}{c}", f"clip{p}{c}", f"P{p}", jitter, _smpla_height_of(jitter), None, pose, body_model="smpl-a"))
    return out


def test_smpla_shape_vectors_are_its_own_labels_and_link_its_tracks():
    tracks = _smpla_tracks()
    assert shape_order("smpl-a") == SMPLA_LABELS
    np.testing.assert_array_equal(tracks[0].shape_vector(), [tracks[0].phenotype[k] for k in SMPLA_LABELS] + [tracks[0].height_m])
    result = linkage_attack([t.shape_vector() for t in tracks], [t.person for t in tracks], [t.clip_id for t in tracks], "shape")
    assert result.probes == 8 and result.top1 == 1.0


def test_smpla_age_band_is_the_mean_shape_at_the_rounded_height():
    tracks = _smpla_tracks()
    config = ReidConfig(mitigation=Mitigation.AGE_BAND, height_round_cm=50.0)
    shapes = generalise_shapes(tracks, config, _years_to_param, _smpla_height_of)
    for (shape, height), track in zip(shapes, tracks):
        assert set(shape) == set(SMPLA_LABELS) and all(shape[k] == 0.0 for k in SMPLA_LABELS[:-1])
        assert height == _smpla_height_of(shape) == pytest.approx(round(track.height_m / 0.5) * 0.5, abs=1e-6)
    result = linkage_attack(shape_vectors(shapes, "smpl-a"), [t.person for t in tracks], [t.clip_id for t in tracks], "shape")
    assert result.top1 < 0.5


def test_smpla_alpha_is_solved_to_the_target_or_ends_at_its_range():
    betas = {k: 0.0 for k in SMPLA_LABELS[:-1]}
    assert _smpla_height_of(solve_alpha(betas, 1.25, _smpla_height_of)) == pytest.approx(1.25, abs=1e-6)
    assert solve_alpha(betas, 5.0, _smpla_height_of)["alpha"] == pytest.approx(SMPLA_ALPHA_RANGE[0], abs=1e-6)
    assert solve_alpha(betas, 0.01, _smpla_height_of)["alpha"] == pytest.approx(SMPLA_ALPHA_RANGE[1], abs=1e-6)


def test_smpla_k_anonymous_shapes_are_shared_by_k_subjects():
    tracks = _smpla_tracks(n_people=6)
    shapes = generalise_shapes(tracks, ReidConfig(mitigation=Mitigation.K_ANONYMOUS, k=4), _years_to_param, _smpla_height_of)
    vectors = [tuple(v) for v in shape_vectors(shapes, "smpl-a")]
    assert min(vectors.count(v) for v in vectors) >= 4
    assert all(set(p) == set(SMPLA_LABELS) and h == _smpla_height_of(p) for p, h in shapes)


def test_tracks_of_two_body_models_are_not_clustered_together():
    mixed = _tracks(n_people=2) + _smpla_tracks(n_people=2)
    for mitigation in (Mitigation.AGE_BAND, Mitigation.K_ANONYMOUS):
        with pytest.raises(ValueError, match="mix body models"):
            generalise_shapes(mixed, ReidConfig(mitigation=mitigation), _years_to_param, _height_of)
    with pytest.raises(ValueError, match="no shape vector"):
        shape_order("other")


def test_the_review_attacks_smpla_tracks_on_their_own_shape_labels():
    from anonymizer.audit.records import ReleasedShape
    from anonymizer.audit.review import measure_reidentification

    tracks = _smpla_tracks()
    config = ReidConfig(mitigation=Mitigation.AGE_BAND, height_round_cm=50.0)
    shapes = generalise_shapes(tracks, config, _years_to_param, _smpla_height_of)
    released = [
        ReleasedShape(
            clip_id=t.clip_id, track_id=0, subject_id=t.subject_id, body_model="smpl-a", generalised=True,
            phenotype=p, height_m=h, height_sd_m=None, age_years=None,
        )
        for t, (p, h) in zip(tracks, shapes)
    ]
    audit = measure_reidentification(tracks, [], released, "age_band", None, 0.3)
    before, after = ({r.features: r for r in results} for results in (audit.before, audit.after))
    assert before["shape"].top1 == 1.0 and after["shape"].top1 < 0.5
    anny = released[0].model_copy(update={"body_model": "anny", "phenotype": dict(_tracks()[0].phenotype)})
    with pytest.raises(ValueError, match="mix body models"):
        measure_reidentification(tracks, [], [anny, *released[1:]], "age_band", None, 0.3)
