"""Scale cues fix a child's size; windows stitch long tracks without jumps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from anonymizer.body.anny_model import POSE_BONES, AnnyBody, years_to_age_param
from anonymizer.core.errors import ConfigError
from anonymizer.fit.aionhmr import fit_sequence, fit_track
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import CalibratedCamera, ScaleCue, SubjectPrior, combine_sd, load_calibration
from anonymizer.body.growth import height_for_age
from anonymizer.fit.losses import bisquare, project
from anonymizer.fit.priors import joint_limit_penalty


def test_who_height_for_age_matches_published_medians():
    # WHO Child Growth Standards: boys 12 months 75.7 cm, girls 60 months 109.4 cm.
    assert height_for_age(12, "male")[0] == pytest.approx(0.757, abs=0.001)
    assert height_for_age(60, "female")[0] == pytest.approx(1.094, abs=0.001)
    # WHO Growth Reference 2007: boys 10 y 137.8 cm (S about 0.046).
    median, sd = height_for_age(120, "male")
    assert median == pytest.approx(1.378, abs=0.002) and sd == pytest.approx(0.0637, abs=0.002)
    mixed_median, mixed_sd = height_for_age(180)
    assert height_for_age(180, "female")[0] < mixed_median < height_for_age(180, "male")[0]
    assert mixed_sd > height_for_age(180, "female")[1]
    assert height_for_age(40 * 12, "male")[0] == pytest.approx(height_for_age(228, "male")[0])


def test_bisquare_is_quadratic_then_flat():
    r2 = torch.tensor([1.0, 4.0, 1e6, 1e8])
    out = bisquare(r2, sigma=10.0, c=4.6851)
    assert out[0] == pytest.approx(0.5, rel=0.02) and out[1] == pytest.approx(2.0, rel=0.02)
    assert out[2] == pytest.approx(out[3]) == pytest.approx(100 * 4.6851 ** 2 / 6)


def test_joint_limits_penalise_a_backward_knee_only():
    pose = torch.zeros(2, len(POSE_BONES), 3)
    knee = POSE_BONES.index("lowerleg01.L")
    pose[0, knee, 0] = 1.5  # a natural bend
    pose[1, knee, 0] = -0.6  # hyper-extension
    penalty = joint_limit_penalty(pose, POSE_BONES)
    assert penalty[0] == 0 and penalty[1] == pytest.approx(0.25)


def test_floor_in_camera_frame(tmp_path):
    # Camera 1.2 m above the floor (z-up world), looking along world +y, level.
    rot = ((1, 0, 0), (0, 0, -1), (0, 1, 0))
    calib = CalibratedCamera(fx=500, fy=500, cx=320, cy=240, rotation=rot, translation=(0.0, 1.2, 0.0))
    n, d = calib.floor_in_camera()
    floor_point_world = np.array([0.3, 4.0, 0.0])
    x_cam = np.asarray(rot) @ floor_point_world + np.array([0.0, 1.2, 0.0])
    assert n @ x_cam + d == pytest.approx(0.0)
    assert n @ np.array([0.0, 0.0, 3.0]) + d == pytest.approx(1.2)  # the camera's optical axis is 1.2 m up
    path = tmp_path / "cam.toml"
    path.write_text("fx = 500\nfy = 500\ncx = 320\ncy = 240\nrotation = [[1,0,0],[0,1,0],[0,0,2]]\n")
    with pytest.raises(ConfigError, match="rotation"):
        load_calibration(path)
    assert combine_sd(0.03, 0.04) == pytest.approx(0.024)


@pytest.fixture(scope="module")
def body():
    return AnnyBody()


def _scene(body, age_years, frames, calibration):
    """A child standing on the floor of a calibrated camera, shifting its weight."""
    camera = calibration.camera(640, 480)
    n, d = calibration.floor_in_camera()
    pheno = torch.tensor([[0.5, float(years_to_age_param(torch.tensor(age_years))), 0.5, 0.5, 0.5, 0.5]])
    orient = body.camera_facing_orient(frames)
    pose = torch.zeros(frames, len(POSE_BONES), 3)
    pose[:, POSE_BONES.index("upperarm01.R"), 1] = torch.linspace(0.0, 1.0, frames)
    with torch.no_grad():
        out = body.pose(pheno, orient, torch.zeros(frames, 3), pose, vertices=True)
        heights = out.vertices @ torch.as_tensor(n, dtype=torch.float32) + d
        lift = -heights.min(1).values  # put the lowest vertex on the floor
        transl = torch.as_tensor(n, dtype=torch.float32)[None] * lift[:, None] + torch.tensor([0.2, 0.0, 3.0]) * torch.tensor([1.0, 0.0, 1.0])
        # Keep the body on the floor while moving it to 3 m: slide along the floor plane.
        joints = body.pose(pheno, orient, transl, pose).keypoints
        verts = body.pose(pheno, orient, transl, pose, vertices=True).vertices
        assert float((verts @ torch.as_tensor(n, dtype=torch.float32) + d).min()) == pytest.approx(0.0, abs=0.02)
    uv = project(joints, camera.fx, camera.fy, camera.cx, camera.cy)
    observed = torch.cat([uv, torch.full((frames, 23, 1), 0.9)], dim=-1).numpy()
    return camera, (n, d), observed, float(body.height(pheno)[0])


def test_camera_and_floor_fix_a_childs_height(body):
    calib = CalibratedCamera(fx=600, fy=600, cx=320, cy=240, rotation=((1, 0, 0), (0, 0, -1), (0, 1, 0)), translation=(0.0, 1.0, 0.0))
    camera, floor, observed, true_height = _scene(body, 4.0, 6, calib)
    config = FitConfig(init_age_years=10.0)  # start far from the truth on purpose
    keypoints_only = fit_track(body, camera, observed, config)
    with_floor = fit_track(body, camera, observed, config, floor=floor)
    assert keypoints_only.cues == [ScaleCue.KEYPOINTS]
    assert with_floor.cues == [ScaleCue.CAMERA_FLOOR]
    assert abs(with_floor.height_m - true_height) < 0.03 * true_height
    assert abs(with_floor.height_m - true_height) < abs(keypoints_only.height_m - true_height)
    assert with_floor.height_sd_m < keypoints_only.height_sd_m


def test_roster_height_prior_sets_the_size(body):
    calib = CalibratedCamera(fx=600, fy=600, cx=320, cy=240, rotation=((1, 0, 0), (0, 0, -1), (0, 1, 0)), translation=(0.0, 1.0, 0.0))
    camera, _, observed, true_height = _scene(body, 4.0, 4, calib)
    result = fit_track(body, camera, observed, FitConfig(), prior=SubjectPrior(age_months=48, sex="male", height_m=true_height))
    assert result.cues == [ScaleCue.MEASURED_HEIGHT]
    assert abs(result.height_m - true_height) < 0.02
    assert result.height_sd_m == pytest.approx(0.01)
    assert abs(result.age_years - 4.0) < 1.0


def test_windows_cover_every_frame_once_without_a_jump(body):
    calib = CalibratedCamera(fx=600, fy=600, cx=320, cy=240, rotation=((1, 0, 0), (0, 0, -1), (0, 1, 0)), translation=(0.0, 1.0, 0.0))
    camera, _, observed, _ = _scene(body, 6.0, 14, calib)
    config = FitConfig(window_frames=6, window_overlap=2, shape_frames=4, stage1_iterations=10, stage2_iterations=20)
    pieces = list(fit_sequence(body, camera, observed, config))
    frames = np.concatenate([p.frames for p in pieces])
    assert frames.tolist() == list(range(14))
    assert len({tuple(np.round(p.phenotype, 6)) for p in pieces}) == 1  # one shape for the track
    joints = np.concatenate([p.joints3d for p in pieces])
    steps = np.linalg.norm(np.diff(joints, axis=0), axis=-1).max(axis=1)
    assert steps.max() < 0.08  # metres between consecutive frames: no jump at window borders
    assert math.isfinite(pieces[0].height_sd_m)


@pytest.mark.parametrize("window", [6, 0])
def test_the_fit_counts_frames_during_a_window_and_ends_at_the_total(body, window):
    calib = CalibratedCamera(fx=600, fy=600, cx=320, cy=240, rotation=((1, 0, 0), (0, 0, -1), (0, 1, 0)), translation=(0.0, 1.0, 0.0))
    camera, _, observed, _ = _scene(body, 6.0, 14, calib)
    config = FitConfig(window_frames=window, window_overlap=2, shape_frames=4, stage1_iterations=10, stage2_iterations=20)
    events: list = []
    pieces = []
    for piece in fit_sequence(body, camera, observed, config, progress=lambda n: events.append(n)):
        pieces.append(piece)
        events.append(("piece", len(piece.frames)))
    counts = [e for e in events if not isinstance(e, tuple)]
    assert all(isinstance(n, int) and n > 0 for n in counts)
    assert sum(counts) == 14  # ends exactly at the total
    done, final = 0, 0
    for event in events:
        if isinstance(event, tuple):
            final += event[1]
            assert done == final  # a piece's frames are all counted by the time it is yielded
        else:
            done += event
            assert done <= 14
    # The counter moves inside each window, before its piece is done: more counts than pieces,
    # and the first count comes before the first piece's frames are all fitted.
    assert len(counts) >= 2 * len(pieces)
    assert counts[0] < pieces[0].frames.size
    # Progress only: the same fit, bit for bit, with or without it.
    quiet = list(fit_sequence(body, camera, observed, config))
    assert len(quiet) == len(pieces)
    for a, b in zip(quiet, pieces):
        for name in ("frames", "global_orient", "transl", "body_pose", "joints3d", "error_px", "phenotype"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_floor_terms_hold_the_lowest_sole_and_forbid_only_real_penetration():
    from anonymizer.fit.problem import SOLE_POINTS as _SOLE_POINTS, floor_terms

    config = FitConfig()
    offsets = torch.tensor([0.02, 0.02, 0.025, 0.025, 0.03, 0.03])  # toes lower than heels at rest
    heights = torch.full((1, 23), 0.5)
    heights[0, list(_SOLE_POINTS)] = offsets
    contact, below = floor_terms(heights, offsets, config.floor_contact_scale_m)
    assert float(contact) == pytest.approx(0.0, abs=1e-9) and float(below) == 0.0
    # A walker's toe rolling off the floor, 3 mm up (under half its rest height): no penetration
    # cost, and contact is about where the floor is, whatever the other points do.
    toe_off = heights.clone()
    toe_off[0, _SOLE_POINTS[0]] = 0.003
    toe_off[0, list(_SOLE_POINTS[1:])] += 0.1  # the rest of that foot and the other foot lifted
    contact, below = floor_terms(toe_off, offsets, config.floor_contact_scale_m)
    assert float(below) == 0.0
    assert 0.1 < float(contact) < 0.5  # 1.7 cm under its rest height: within the robust scale
    # A point 1 cm below the floor costs one unit per cm^2; the feet lifted 10 cm cost contact.
    sunk = heights.clone()
    sunk[0, 0] = -0.01
    assert float(floor_terms(sunk, offsets, config.floor_contact_scale_m)[1]) == pytest.approx(1.0, rel=1e-5)
    lifted = heights.clone()
    lifted[0, list(_SOLE_POINTS)] = offsets + 0.1
    assert float(floor_terms(lifted, offsets, config.floor_contact_scale_m)[0]) > 0.9
