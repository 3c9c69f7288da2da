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

:class:`SessionNpzWriter` keeps no frame in memory: each per-frame array is appended, batch by
batch, to a raw file in a folder beside the ``.npz`` being written, and at close every entry is
deflated into the zip from those files in chunks, so memory stays flat in the session's length
(the bytes are those :func:`write_npz` gives for the whole arrays).
"""

from __future__ import annotations

import io
import math
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Callable

import numpy as np

from anonymizer.core.hashing import sha256_file
from anonymizer.core.sealing import discard, staging_path
from anonymizer.package.ledger import FileLedger, SealedOutput
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo
from anonymizer.package.world import CAMERA, GRAVITY_WORLD, NO_WORLD_REASON, WORLD, WORLD_FRAME_TEXT
from anonymizer.release.layout import CAMERA_FRAME

# 1.1.0: coordinate_frames, world_frame and the world-frame trajectories; 1.2.0: age_band_years
NPZ_VERSION = "1.2.0"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # the zip format's earliest date: no real time
_COMPRESS_LEVEL = 6  # np.savez_compressed's (zlib's default)
_PER_FRAME = ("frame", "global_orient", "body_pose", "transl", "joints3d", "keypoints2d", "observed")
REQUIRED_KEYS = (*_PER_FRAME, "phenotype", "phenotype_labels", "fps", "pose_bones", "keypoint_names", "coordinate_frame", "coordinate_frames")
_PER_FRAME_WORLD = ("global_orient_world", "transl_world", "joints3d_world")
SPOOL_CHUNK_BYTES = 1 << 20  # read back from a spooled array per deflate call


@dataclass(frozen=True)
class _PerFrame:
    """A per-frame entry: what one batch contributes to it, stored as ``dtype``."""

    dtype: type
    rows: Callable[[FrameBatch], np.ndarray]  # batch -> (T, ...) values


def _batch_field(name: str) -> Callable[[FrameBatch], np.ndarray]:
    return lambda batch: getattr(batch, name)


def _layout(info: SessionInfo) -> dict[str, np.ndarray | _PerFrame]:
    """Every entry of a session's ``.npz``, in the order they are written: per-frame ones as
    :class:`_PerFrame`, the others as their array."""
    cam = info.camera
    layout: dict[str, np.ndarray | _PerFrame] = {
        "global_orient": _PerFrame(np.float32, _batch_field("global_orient")),
        "body_pose": _PerFrame(np.float32, _batch_field("body_pose")),
        "transl": _PerFrame(np.float32, _batch_field("transl")),
        "joints3d": _PerFrame(np.float32, _batch_field("joints3d")),
        "keypoints2d": _PerFrame(np.float32, _batch_field("keypoints2d")),
        "frame": _PerFrame(np.int64, _batch_field("frame")),
        "observed": _PerFrame(bool, _batch_field("observed")),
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
    }
    world = info.world
    if world is None:
        layout["coordinate_frames"] = np.array([CAMERA], dtype=np.str_)
        layout["world_frame"] = np.array(NO_WORLD_REASON, dtype=np.str_)
        return layout
    layout.update({
        "coordinate_frames": np.array([CAMERA, WORLD], dtype=np.str_),
        "world_frame": np.array(WORLD_FRAME_TEXT, dtype=np.str_),
        "global_orient_world": _PerFrame(np.float32, lambda b: world.orientations(b.global_orient)),
        "transl_world": _PerFrame(np.float32, lambda b: world.translations(b.transl)),
        "joints3d_world": _PerFrame(np.float32, lambda b: world.points(b.joints3d)),
        "world_from_camera": world.matrix,
        "gravity_world": np.array(GRAVITY_WORLD, np.float64),
    })
    return layout


def session_npz_arrays(info: SessionInfo, batches: list[FrameBatch]) -> dict[str, np.ndarray]:
    """The arrays of a session's ``.npz``, in the order they are written, held in memory (for
    reading a short session; :class:`SessionNpzWriter` streams instead)."""
    return {
        name: np.concatenate([entry.rows(b) for b in batches]).astype(entry.dtype, copy=False) if isinstance(entry, _PerFrame) else entry
        for name, entry in _layout(info).items()
    }


def _zip_entry(name: str, size: int) -> zipfile.ZipInfo:
    """The entry of ``<name>.npy``, ``size`` bytes uncompressed: fixed date and attributes."""
    entry = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
    entry.compress_type = zipfile.ZIP_DEFLATED
    entry.external_attr = 0o644 << 16
    # ZipFile.open takes the level from the entry alone; writestr(compresslevel=) sets this same
    # attribute (Python 3.13 keeps the name as an alias of compress_level).
    entry._compresslevel = _COMPRESS_LEVEL
    # Known before the data: ZipFile decides from it whether the entry needs ZIP64 fields, as writestr does.
    entry.file_size = size
    return entry


def _write_array(archive: zipfile.ZipFile, name: str, array: np.ndarray) -> None:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, np.asarray(array, order="C"), allow_pickle=False)  # ascontiguousarray turns 0-d into 1-d
    data = buffer.getvalue()
    with archive.open(_zip_entry(name, len(data)), "w") as target:
        target.write(data)


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed``'s format with fixed zip dates and attributes (reproducible bytes)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=_COMPRESS_LEVEL) as archive:
        for name, array in arrays.items():
            _write_array(archive, name, array)


class _Spool:
    """One per-frame array appended to a raw file (C order, its dtype), batch by batch."""

    def __init__(self, path: Path, entry: _PerFrame):
        self.path = path
        self.entry = entry
        self.rows = 0
        self.row_shape: tuple[int, ...] | None = None
        self._file: BinaryIO | None = open(path, "xb")

    def append(self, batch: FrameBatch) -> None:
        rows = np.ascontiguousarray(self.entry.rows(batch), dtype=self.entry.dtype)
        if self.row_shape is None:
            self.row_shape = rows.shape[1:]
        elif rows.shape[1:] != self.row_shape:
            raise ValueError(f"{self.path.name}: rows of shape {rows.shape[1:]} after {self.row_shape}")
        assert self._file is not None
        self._file.write(rows.data)
        self.rows += len(rows)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def write_entry(self, archive: zipfile.ZipFile, name: str) -> None:
        """Deflate ``<name>.npy`` into ``archive``: np.save's header, then the spooled bytes."""
        self.close()
        header = io.BytesIO()
        shape = (self.rows, *(self.row_shape or ()))
        # What np.lib.format.write_array writes ahead of a C-ordered array (version 1.0 fits every
        # header of this layout).
        np.lib.format.write_array_header_1_0(
            header, {"descr": np.lib.format.dtype_to_descr(np.dtype(self.entry.dtype)), "fortran_order": False, "shape": shape}
        )
        with archive.open(_zip_entry(name, header.tell() + self.path.stat().st_size), "w") as target, open(self.path, "rb") as source:
            target.write(header.getvalue())
            shutil.copyfileobj(source, target, SPOOL_CHUNK_BYTES)


class SessionNpzWriter(SealedOutput):
    """Context manager writing one session's ``.npz`` with memory flat in its length: batches go
    to raw files in ``<name>.npz.arrays.incomplete/`` beside it, deflated into the zip at close
    and removed."""

    def __init__(self, path: str | Path, info: SessionInfo, ledger: FileLedger | None = None):
        super().__init__(path, ledger)
        self.info = info
        self._sequence = FrameSequence(info)
        self._layout = _layout(info)
        self._spool_dir = staging_path(self.path.with_name(self.path.name + ".arrays"))
        self._spools: dict[str, _Spool] = {}

    def _open(self) -> None:
        discard(self._spool_dir)  # a killed writer's leftover
        self._spool_dir.mkdir(parents=True)
        self._spools = {
            name: _Spool(self._spool_dir / f"{name}.raw", entry) for name, entry in self._layout.items() if isinstance(entry, _PerFrame)
        }

    def write(self, batch: FrameBatch) -> None:
        self._sequence.admit(batch)
        for spool in self._spools.values():
            spool.append(batch)

    def _finish(self) -> tuple[int, str]:
        try:
            self._sequence.require_complete()
            with zipfile.ZipFile(self.tmp, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=_COMPRESS_LEVEL) as archive:
                for name, entry in self._layout.items():
                    if isinstance(entry, _PerFrame):
                        self._spools[name].write_entry(archive, name)
                    else:
                        _write_array(archive, name, entry)
        finally:
            self._abort()
        return self.tmp.stat().st_size, sha256_file(self.tmp)

    def _abort(self) -> None:
        for spool in self._spools.values():
            spool.close()
        self._spools = {}
        discard(self._spool_dir)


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
