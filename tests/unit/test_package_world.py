"""The gravity-aligned world frame: a tilted calibrated camera, a child walking on its floor.

The session is built in the calibration's own world (z up, the floor z = 0) and seen through a
camera tilted down and rolled, so its camera-frame root climbs and drifts; the release's
``world`` trajectory must put the root at one height above z = 0 again, with gravity along -z.
Without a calibration the release must say that there is no world frame and write none.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.spatial.transform import Rotation

from anonymizer.fit.cues import CalibratedCamera, Floor
from anonymizer.package.config import PackageConfig
from anonymizer.package.mcap_shard import TOPIC_TF, iter_decoded, read_session_mcap
from anonymizer.package.session import FrameBatch
from anonymizer.package.stage import PARTS_DIR, SESSIONS_DIR, SUBJECTS_DIR, write_session
from anonymizer.demo.sessions import synthetic_session, with_ids
from anonymizer.package.world import NO_WORLD_REASON, world_frame

N = 40
ROOT_HEIGHT = 0.62  # metres above the floor: a small child's pelvis
CONFIG = PackageConfig(usd=False, bvh=False, gltf=False, mcap_mesh=False, include_mesh_video=False)


def _calibration() -> CalibratedCamera:
    """A camera 1.4 m up, pitched 25 degrees down and rolled 7 degrees, looking along world +y."""
    # OpenCV camera axes in a z-up world looking along +y: x_cam = x, y_cam = -z, z_cam = y.
    level = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    tilt = Rotation.from_euler("xz", [-25.0, 7.0], degrees=True).as_matrix()  # pitch down, then roll
    rotation = tilt @ level  # world -> camera
    centre = np.array([0.3, -0.5, 1.4])
    return CalibratedCamera(
        fx=600.0, fy=600.0, cx=320.0, cy=240.0,
        rotation=tuple(map(tuple, rotation.tolist())), translation=tuple((-rotation @ centre).tolist()),
    )


def _walk(calibration: CalibratedCamera, info) -> tuple[FrameBatch, np.ndarray]:
    """A child walking a curve on the floor, in the camera frame, and its root in the calibration world."""
    t = np.arange(N) / info.fps
    root_world = np.stack([-0.8 + 0.9 * t, 2.5 + 0.6 * np.sin(0.8 * t), np.full(N, ROOT_HEIGHT)], axis=1)
    r = np.asarray(calibration.rotation)
    tr = np.asarray(calibration.translation)
    to_camera = lambda x: x @ r.T + tr  # noqa: E731
    k = info.n_keypoints
    rng = np.random.default_rng(3)
    offsets = rng.normal(scale=0.2, size=(k, 3))
    offsets[-6:, 2] = -ROOT_HEIGHT  # the feet on the floor
    joints_world = root_world[:, None] + offsets[None]
    joints = to_camera(joints_world)
    projected = 600.0 * joints[..., :2] / joints[..., 2:] + np.array([320.0, 240.0])
    heading = Rotation.from_euler("z", (0.3 * t)[:, None])  # turning as it walks, about gravity
    facing = Rotation.from_matrix(np.broadcast_to(r, (N, 3, 3))) * heading  # anny is z up: standing in the world
    batch = FrameBatch(
        frame=np.arange(N, dtype=np.int64),
        global_orient=facing.as_rotvec(),
        transl=to_camera(root_world),
        body_pose=np.zeros((N, info.n_bones, 3)),
        joints3d=joints,
        keypoints2d=np.concatenate([projected, np.ones((N, k, 1))], axis=2),
        has_keypoints=np.ones(N, bool),
        reprojection_error_px=np.ones(N),
        observed=np.ones(N, bool),
    )
    return batch, root_world


@pytest.fixture
def calibrated(tmp_path):
    calibration = _calibration()
    info = synthetic_session(N, fps=25.0)
    batch, root_world = _walk(calibration, info)
    from anonymizer.fit.stage import load_floor, save_floor

    assert load_floor(tmp_path) is None  # a fit without a calibrated camera keeps no floor
    save_floor(tmp_path / "fit", calibration.floor_in_camera())  # as the fit stage does
    floor = load_floor(tmp_path / "fit")  # as the package stage reads it
    info = with_ids(info, "s00000000000000w1", "c00000000000000w1")
    from dataclasses import replace

    info = replace(info, world=world_frame(floor, batch.transl[0]))
    document = write_session(info, [batch], tmp_path, CONFIG, None)
    return calibration, info, batch, root_world, document


def _session_files(folder: Path, info) -> dict[str, Path]:
    return {
        "parquet": folder / PARTS_DIR / info.subject_id / f"{info.session_id}.parquet",
        "npz": folder / SUBJECTS_DIR / info.subject_id / f"{info.session_id}.npz",
        "mcap": folder / SUBJECTS_DIR / info.subject_id / f"{info.session_id}.mcap",
        "json": folder / SESSIONS_DIR / info.subject_id / f"{info.session_id}.json",
    }


def test_the_world_root_walks_at_one_height_above_the_floor(tmp_path, calibrated):
    calibration, info, batch, root_world, document = calibrated
    camera_height = batch.transl @ np.asarray(calibration.floor_in_camera()[0])  # the tilt makes it vary...
    assert np.ptp(batch.transl[:, 1]) > 0.1  # ...and the camera-frame "down" axis is no height at all
    files = _session_files(tmp_path, info)
    table = pq.read_table(files["parquet"])
    transl_world = np.array(table.column("transl_world").to_pylist())
    assert table.column("has_world").to_pylist() == [True] * N
    np.testing.assert_allclose(transl_world[:, 2], ROOT_HEIGHT, atol=1e-3)  # float32 columns: well under a mm
    np.testing.assert_allclose(transl_world[0, :2], 0.0, atol=1e-5)  # origin under the first root
    # Distances along the floor are the calibration world's: the same walk, moved and turned about z.
    steps = np.linalg.norm(np.diff(transl_world[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(steps, np.linalg.norm(np.diff(root_world[:, :2], axis=0), axis=1), atol=1e-5)
    assert np.ptp(camera_height) < 1e-6  # (the floor's normal in the camera is the height axis)
    # Gravity: the calibration world's -z, seen from the camera, is the release world's -z.
    gravity_camera = np.asarray(calibration.rotation) @ np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(info.world.rotation @ gravity_camera, [0.0, 0.0, -1.0], atol=1e-9)
    # The feet stand on z = 0; the joints and the body's orientation are turned the same way.
    joints_world = np.array(table.column("joints3d_world").to_pylist())
    np.testing.assert_allclose(joints_world[:, -6:, 2], 0.0, atol=1e-3)
    orient = Rotation.from_rotvec(np.array(table.column("global_orient_world").to_pylist()))
    body_up = orient.apply([0.0, 0.0, 1.0])  # anny is z up: turning only about gravity keeps it upright
    np.testing.assert_allclose(body_up, np.tile([0.0, 0.0, 1.0], (N, 1)), atol=1e-5)


def test_every_file_states_the_world_frame(tmp_path, calibrated):
    _, info, batch, _, document = calibrated
    files = _session_files(tmp_path, info)
    with np.load(files["npz"], allow_pickle=False) as npz:
        assert list(npz["coordinate_frames"]) == ["camera", "world"]
        assert "gravity" in str(npz["world_frame"]) and "z = 0" in str(npz["world_frame"])
        np.testing.assert_allclose(npz["transl_world"][:, 2], ROOT_HEIGHT, atol=1e-3)
        np.testing.assert_allclose(npz["gravity_world"], [0.0, 0.0, -1.0])
        matrix = npz["world_from_camera"]
    np.testing.assert_allclose(matrix, info.world.matrix)
    saved = json.loads(files["json"].read_text())
    assert saved["coordinate_frames"] == ["camera", "world"] and saved["world_absent"] is None
    np.testing.assert_allclose(saved["world"]["world_from_camera"], matrix, atol=1e-12)
    assert document.world is not None and saved["world"]["gravity"] == [0.0, 0.0, -1.0]
    # MCAP: the camera sits in the world frame, so Foxglove draws the scene gravity-up.
    arrays = read_session_mcap(files["mcap"])
    np.testing.assert_allclose(arrays.world_from_camera, matrix, atol=1e-9)
    (tf,) = [m for raw, m in iter_decoded(files["mcap"]) if raw.topic == TOPIC_TF]
    assert [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms] == [("world", "camera")]
    # The camera's place in the world: 1.4 m above the floor.
    assert tf.transforms[0].translation.z == pytest.approx(1.4, abs=1e-9)


def test_no_floor_means_no_world_and_says_so(tmp_path):
    info = with_ids(synthetic_session(N, fps=25.0), "s00000000000000n1", "c00000000000000n1")
    batch, _ = _walk(_calibration(), info)
    document = write_session(info, [batch], tmp_path, CONFIG, None)
    files = _session_files(tmp_path, info)
    assert document.coordinate_frames == ["camera"] and document.world is None
    assert document.world_absent == NO_WORLD_REASON
    table = pq.read_table(files["parquet"])
    assert not any(table.column("has_world").to_pylist())
    assert np.isnan(np.array(table.column("transl_world").to_pylist())).all()
    with np.load(files["npz"], allow_pickle=False) as npz:
        assert list(npz["coordinate_frames"]) == ["camera"] and str(npz["world_frame"]) == NO_WORLD_REASON
        assert not {"transl_world", "world_from_camera", "gravity_world"} & set(npz.files)
    assert read_session_mcap(files["mcap"]).world_from_camera is None
    (tf,) = [m for raw, m in iter_decoded(files["mcap"]) if raw.topic == TOPIC_TF]
    assert [t.parent_frame_id for t in tf.transforms] == ["camera_upright"]  # a viewing frame, named as one


def test_the_reader_hands_out_both_frames(tmp_path, calibrated):
    from anonymizer.package.assemble import packaged_sessions
    from anonymizer.package.release import build_release
    from anonymizer.package.signing import release_signing_key
    from anonymizer.release import open as open_release

    _, info, batch, _, _ = calibrated
    plain = with_ids(synthetic_session(N, fps=25.0), "s00000000000000n1", "c00000000000000n1")
    write_session(plain, [_walk(_calibration(), plain)[0]], tmp_path / "other", CONFIG, None)
    sessions = packaged_sessions(tmp_path, {}) + packaged_sessions(tmp_path / "other", {})
    root = build_release(CONFIG, sessions, tmp_path / "release", build="b1", signing_key=release_signing_key(b"k" * 32))
    release = open_release(root)
    worlds = {s.session_id: s for s in release.sessions}
    with_world, without = worlds[info.session_id], worlds[plain.session_id]
    assert with_world.coordinate_frames == ("camera", "world") and without.coordinate_frames == ("camera",)
    assert without.world is None and without.world_absent == NO_WORLD_REASON
    np.testing.assert_allclose(with_world.world.world_from_camera, info.world.matrix, atol=1e-12)
    arrays = with_world.arrays(["transl_world", "has_world"])
    np.testing.assert_allclose(arrays["transl_world"][:, 2], ROOT_HEIGHT, atol=1e-3)
    first = next(with_world.frames())
    assert first.transl_world is not None and abs(first.transl_world[2] - ROOT_HEIGHT) < 1e-3
    assert next(without.frames()).transl_world is None
    assert np.isnan(without.arrays(["transl_world"])["transl_world"]).all()
    item = release.torch_dataset(fields=["transl_world"])[0]
    assert item["has_world"] == (release.sessions[0].world is not None)
    # The card says which sessions have a world frame, and why the other has none.
    card = (root / "README.md").read_text()
    assert "1 of 2 sessions also state their motion in a gravity-aligned `world` frame: z up (gravity is -z)" in card
    assert "the other 1 have no gravity-aligned world frame: no calibrated camera and floor were given" in card


def test_world_frame_follows_its_convention_for_a_camera_looking_straight_down():
    floor = Floor(np.array([0.0, 0.0, -1.0]), 2.0)  # the floor 2 m ahead of the lens: the camera looks down at it
    world = world_frame(floor, np.array([0.1, 0.2, 1.5]))
    np.testing.assert_allclose(world.rotation @ np.array([0.0, -1.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-12)  # image up is +y
    np.testing.assert_allclose(world.roots(np.array([[0.1, 0.2, 1.5]])), [[0.0, 0.0, 0.5]], atol=1e-12)
    assert np.linalg.det(world.rotation) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unit"):
        world_frame(Floor(np.array([0.0, 0.0, 2.0]), 0.0), np.zeros(3))
