"""The session ``.npz`` writer streams: byte for byte what the in-memory writer it replaced wrote,
with no frame held until close, and nothing of its spool left behind."""

from __future__ import annotations

import io
import math
import tracemalloc
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from anonymizer.core.errors import StageError
from anonymizer.demo.sessions import synthetic_batches, synthetic_session, with_ids
from anonymizer.fit.cues import CalibratedCamera
from anonymizer.package import npz as npz_module
from anonymizer.package.npz import SessionNpzWriter, session_npz_arrays, verify_npz
from anonymizer.package.world import CAMERA, GRAVITY_WORLD, NO_WORLD_REASON, WORLD, WORLD_FRAME_TEXT, world_frame
from anonymizer.release.layout import CAMERA_FRAME


def _reference_npz(path: Path, info, batches) -> None:
    """The writer before it streamed (npz 1.2.0, kept here as the reference): every batch held,
    each array stacked and written with ``ZipFile.writestr``."""
    def stack(name, dtype):
        return np.concatenate([getattr(b, name) for b in batches]).astype(dtype, copy=False)

    cam, world = info.camera, info.world
    arrays = {
        "global_orient": stack("global_orient", np.float32),
        "body_pose": stack("body_pose", np.float32),
        "transl": stack("transl", np.float32),
        "joints3d": stack("joints3d", np.float32),
        "keypoints2d": stack("keypoints2d", np.float32),
        "frame": stack("frame", np.int64),
        "observed": stack("observed", bool),
        "phenotype": np.array(list(info.phenotype.values()), np.float32),
        "phenotype_labels": np.array(list(info.phenotype), dtype=np.str_),
        "pose_bones": np.array(info.pose_bones, dtype=np.str_),
        "keypoint_names": np.array(info.keypoint_names, dtype=np.str_),
        "fps": np.array(info.fps, np.float64),
        "mocap_framerate": np.array(info.fps, np.float64),
        "intrinsics": np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], np.float32),
        "image_size": np.array([cam.width, cam.height], np.int64),
        "body_model": np.array(info.body_model, dtype=np.str_),
        "surface_model_type": np.array(info.body_model, dtype=np.str_),
        "gender": np.array("neutral", dtype=np.str_),
        "age_years": np.array(math.nan if info.age_years is None else info.age_years, np.float64),
        "height_m": np.array(info.height_m, np.float64),
        "age_band_years": np.array(info.age_band_years or (math.nan, math.nan), np.float64),
        "coordinate_frame": np.array(CAMERA_FRAME, dtype=np.str_),
        "npz_version": np.array("1.2.0", dtype=np.str_),
    }
    if world is None:
        arrays.update(coordinate_frames=np.array([CAMERA], dtype=np.str_), world_frame=np.array(NO_WORLD_REASON, dtype=np.str_))
    else:
        arrays.update(
            coordinate_frames=np.array([CAMERA, WORLD], dtype=np.str_),
            world_frame=np.array(WORLD_FRAME_TEXT, dtype=np.str_),
            global_orient_world=np.concatenate([world.orientations(b.global_orient) for b in batches]).astype(np.float32),
            transl_world=np.concatenate([world.translations(b.transl) for b in batches]).astype(np.float32),
            joints3d_world=np.concatenate([world.points(b.joints3d) for b in batches]).astype(np.float32),
            world_from_camera=world.matrix,
            gravity_world=np.array(GRAVITY_WORLD, np.float64),
        )
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(array, order="C"), allow_pickle=False)
            entry = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            entry.compress_type = zipfile.ZIP_DEFLATED
            entry.external_attr = 0o644 << 16
            archive.writestr(entry, buffer.getvalue(), compresslevel=6)


def _world_info(info):
    """``info`` with the world frame of a camera 1.4 m up, pitched 25 degrees down."""
    from scipy.spatial.transform import Rotation

    level = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    rotation = Rotation.from_euler("x", -25.0, degrees=True).as_matrix() @ level
    calibration = CalibratedCamera(
        fx=600.0, fy=600.0, cx=320.0, cy=240.0,
        rotation=tuple(map(tuple, rotation.tolist())), translation=tuple((-rotation @ np.array([0.0, -0.5, 1.4])).tolist()),
    )
    return replace(info, world=world_frame(calibration.floor_in_camera(), np.array([0.1, 0.2, 2.5])))


def _write(path: Path, info, batches) -> Path:
    with SessionNpzWriter(path, info) as writer:
        for batch in batches:
            writer.write(batch)
    return path


@pytest.mark.parametrize("world", [False, True], ids=["camera-only", "with-world"])
@pytest.mark.parametrize("batch_size", [7, 64, 1024])
def test_the_streaming_writer_writes_the_bytes_of_the_in_memory_one(tmp_path, monkeypatch, world, batch_size):
    info = replace(with_ids(synthetic_session(300, first_frame=4), "s1", "c1"), age_years=7.5, age_band_years=(6.0, 10.0))
    info = _world_info(info) if world else info
    batches = list(synthetic_batches(info, batch_size=batch_size, seed=2))
    _reference_npz(tmp_path / "reference.npz", info, batches)
    # Small read-back chunks, so the deflate of one entry spans many calls.
    monkeypatch.setattr(npz_module, "SPOOL_CHUNK_BYTES", 1000)
    written = _write(tmp_path / "c1.npz", info, batches)
    assert written.read_bytes() == (tmp_path / "reference.npz").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c1.npz", "reference.npz"]  # the spool is gone
    assert verify_npz(written, 300) == []
    held = session_npz_arrays(info, batches)  # the in-memory arrays, for a short session
    with np.load(written, allow_pickle=False) as npz:
        assert list(npz.files) == list(held)
        for name, array in held.items():
            np.testing.assert_array_equal(npz[name], array)


def test_a_failed_or_incomplete_session_leaves_no_spool(tmp_path):
    info = with_ids(synthetic_session(50), "s1", "c1")
    batches = list(synthetic_batches(info, batch_size=16))
    with pytest.raises(StageError, match="frames written"):
        _write(tmp_path / "c1.npz", info, batches[:-1])
    with pytest.raises(RuntimeError, match="stopped"):
        with SessionNpzWriter(tmp_path / "c1.npz", info) as writer:
            writer.write(batches[0])
            raise RuntimeError("stopped")
    assert list(tmp_path.iterdir()) == []


def _traced_peak_mb(tmp_path: Path, frames: int) -> float:
    """Peak Python-traced memory above the start while writing a session of ``frames`` frames."""
    info = with_ids(synthetic_session(frames), "s1", f"c{frames}")
    tracemalloc.start()
    try:
        start = tracemalloc.get_traced_memory()[0]
        _write(tmp_path / f"c{frames}.npz", info, synthetic_batches(info, batch_size=512))
        return (tracemalloc.get_traced_memory()[1] - start) / 1e6
    finally:
        tracemalloc.stop()


def test_memory_is_flat_in_the_session_length(tmp_path):
    """Ten times the frames, about the same peak: no batch is kept. Measured 3.5 MB at 2,000
    frames and 3.8 MB at 20,000 (one 512-frame batch, the 1 MB read-back buffer); the writer
    that kept its batches peaked at 7.4 and 63.6 MB."""
    short, long = _traced_peak_mb(tmp_path, 2000), _traced_peak_mb(tmp_path, 20_000)
    assert long - short < 2.0, (short, long)
