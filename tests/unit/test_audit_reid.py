"""Re-identification: the linkage attack, chance, and the two shape generalisations."""

from __future__ import annotations

import numpy as np
import pytest

from anonymizer.audit.config import Mitigation, ReidConfig
from anonymizer.audit.reid import (
    TrackFeatures,
    age_band_template,
    generalise_shapes,
    linkage_attack,
    mdav_clusters,
    shape_vectors,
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
