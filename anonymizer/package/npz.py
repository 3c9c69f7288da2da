"""A session as one AMASS-like ``.npz``: the arrays motion-learning code loads with ``np.load``.

AMASS users open one ``.npz`` per sequence and find the pose, translation, shape and frame rate
in it; this file is that for one session of one subject, beside its other shards
(``subjects/<subject>/<session>.npz``). ``np.load(path)`` reads it without ``allow_pickle``
(every string is a fixed-width unicode array, never an object array).

=====================  ================  =====================================================
key                    shape, dtype      meaning
=====================  ================  =====================================================
global_orient          (T, 3) float32    axis-angle of the body, radians, camera frame
body_pose              (T, NB, 3) f32    axis-angle per posed bone (``pose_bones``), radians
transl                 (T, 3) float32    metres, camera frame
joints3d               (T, K, 3) f32     3D keypoints (``keypoint_names``), metres, camera frame
keypoints2d            (T, K, 3) f32     x px, y px, confidence; NaN where not detected
frame                  (T,) int64        clip frame index
observed               (T,) bool         False where the frame was interpolated
phenotype              (P,) float32      shape parameters of the body model ...
phenotype_labels       (P,) str          ... and their names
fps, mocap_framerate   () float64        frames per second (AMASS's name too)
intrinsics             (3, 3) float32    pinhole K of the source camera, pixels
image_size             (2,) int64        width, height, pixels
body_model             () str            ``anny`` or ``smpl-a`` (``surface_model_type`` too)
gender                 () str            ``neutral``: one body model for every subject; any
                                         sex the shape carries is a phenotype value
age_years, height_m    () float64        released apparent age (NaN: none) and standing height
age_band_years         (2,) float64      [low, high) years of the age band holding age_years
                                         (the run's band edges; NaN, NaN: no age)
coordinate_frame       () str            what the positions are expressed in, in words
coordinate_frames      (F,) str          ``camera``, and ``world`` where the session has one
world_frame            () str            the world frame's convention, or why there is none
global_orient_world    (T, 3) float32    world frame (z up against gravity, floor z = 0) ...
transl_world           (T, 3) float32    ... metres; z of the root is its height above floor
joints3d_world         (T, K, 3) f32     ... only where the camera and floor were calibrated
world_from_camera      (4, 4) float64    x_world = M @ (x_camera, 1)
gravity_world          (3,) float64      (0, 0, -1)
=====================  ================  =====================================================

The ``*_world`` keys and the last two exist only with a world frame
(:mod:`anonymizer.package.world`); without one ``coordinate_frames`` is ``["camera"]`` and
``world_frame`` says why, rather than a guessed frame.

The file is a zip written entry by entry with a fixed date and order, so the same session gives
the same bytes and no build time enters a release (``np.savez`` stamps the current time).
"""

from __future__ import annotations

import io
import math
import zipfile
from pathlib import Path

import numpy as np

from anonymizer.core.hashing import sha256_file
from anonymizer.package.ledger import FileLedger, SealedOutput
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo
from anonymizer.package.world import CAMERA, GRAVITY_WORLD, NO_WORLD_REASON, WORLD, WORLD_FRAME_TEXT
from anonymizer.release.layout import CAMERA_FRAME

# 1.1.0: coordinate_frames, world_frame and the world-frame trajectories; 1.2.0: age_band_years
NPZ_VERSION = "1.2.0"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the zip format's earliest date: no real time
_PER_FRAME = ("frame", "global_orient", "body_pose", "transl", "joints3d", "keypoints2d", "observed")
REQUIRED_KEYS = (*_PER_FRAME, "phenotype", "phenotype_labels", "fps", "pose_bones", "keypoint_names", "coordinate_frame", "coordinate_frames")
_PER_FRAME_WORLD = ("global_orient_world", "transl_world", "joints3d_world")


def session_npz_arrays(info: SessionInfo, batches: list[FrameBatch]) -> dict[str, np.ndarray]:
    """The arrays of a session's ``.npz``, in the order they are written."""
    def stack(name: str, dtype) -> np.ndarray:
        return np.concatenate([getattr(b, name) for b in batches]).astype(dtype, copy=False)

    cam = info.camera
    return {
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
        "npz_version": np.array(NPZ_VERSION, dtype=np.str_),
        **_world_arrays(info, batches),
    }


def _world_arrays(info: SessionInfo, batches: list[FrameBatch]) -> dict[str, np.ndarray]:
    world = info.world
    if world is None:
        return {"coordinate_frames": np.array([CAMERA], dtype=np.str_), "world_frame": np.array(NO_WORLD_REASON, dtype=np.str_)}
    return {
        "coordinate_frames": np.array([CAMERA, WORLD], dtype=np.str_),
        "world_frame": np.array(WORLD_FRAME_TEXT, dtype=np.str_),
        "global_orient_world": np.concatenate([world.orientations(b.global_orient) for b in batches]).astype(np.float32),
        "transl_world": np.concatenate([world.translations(b.transl) for b in batches]).astype(np.float32),
        "joints3d_world": np.concatenate([world.points(b.joints3d) for b in batches]).astype(np.float32),
        "world_from_camera": world.matrix,
        "gravity_world": np.array(GRAVITY_WORLD, np.float64),
    }


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed``'s format with fixed zip dates and attributes (reproducible bytes)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=6) as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(array, order="C"), allow_pickle=False)  # ascontiguousarray turns 0-d into 1-d
            entry = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            entry.compress_type = zipfile.ZIP_DEFLATED
            entry.external_attr = 0o644 << 16
            archive.writestr(entry, buffer.getvalue(), compresslevel=6)


class SessionNpzWriter(SealedOutput):
    """Context manager writing one session's ``.npz``; batches are kept until close (a session's
    arrays are a few MB: 16 bones and 23 keypoints are about 800 bytes a frame)."""

    def __init__(self, path: str | Path, info: SessionInfo, ledger: FileLedger | None = None):
        super().__init__(path, ledger)
        self.info = info
        self._sequence = FrameSequence(info)
        self._batches: list[FrameBatch] = []

    def _open(self) -> None:
        self._batches = []

    def write(self, batch: FrameBatch) -> None:
        self._sequence.admit(batch)
        self._batches.append(batch)

    def _finish(self) -> tuple[int, str]:
        self._sequence.require_complete()
        write_npz(self.tmp, session_npz_arrays(self.info, self._batches))
        self._batches = []
        return self.tmp.stat().st_size, sha256_file(self.tmp)

    def _abort(self) -> None:
        self._batches = []


def verify_npz(path: str | Path, expected_frames: int | None = None) -> list[str]:
    """Problems with a session ``.npz``: unreadable without pickles, a key missing, per-frame
    arrays of another length than the session's."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in REQUIRED_KEYS if k not in npz.files]
            if missing:
                return [f"{path}: lacks {', '.join(missing)}"]
            lengths = {k: len(npz[k]) for k in _PER_FRAME + tuple(k for k in _PER_FRAME_WORLD if k in npz.files)}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        return [f"{path}: unreadable .npz ({exc})"]
    wrong = {k: n for k, n in lengths.items() if n != (expected_frames if expected_frames is not None else lengths["frame"])}
    if wrong:
        return [f"{path}: per-frame arrays of {wrong} frames, the session has {expected_frames or lengths['frame']}"]
    return []
