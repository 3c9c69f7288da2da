"""Parquet frame tables: one row per frame of every released session.

The release holds ``data/<split>-<k>-of-<n>.parquet`` (five digits each, the Hugging Face
convention), which ``datasets.load_dataset("parquet", data_files=...)`` loads as they are. The
package stage writes one part per session; assembling the release re-cuts the parts, in
(subject, session, frame) order, into shards of ``rows_per_shard`` rows.

Columns (NB posed bones, K keypoints, P phenotype parameters; arrays are fixed-size lists, so
``datasets`` gives them their shape):

==========================  ===================  ==============================================
column                      type                 meaning
==========================  ===================  ==============================================
subject_id, session_id      string               pseudonyms
frame                       int32                clip frame index
time_s                      float64              seconds from the clip start, frame / fps
body_model                  string               body model of the parameters
phenotype                   float32[P]           shape parameters (labels in the metadata)
phenotype_<label>           float32              each shape parameter by name (``phenotype_age``)
global_orient               float32[3]           axis-angle, radians, camera frame
transl                      float32[3]           metres, camera frame
body_pose                   float32[NB][3]       axis-angle per posed bone, radians
joints3d                    float32[K][3]        metres, camera frame
keypoints2d                 float32[K][3]        x px, y px, confidence; NaN if not detected
has_keypoints               bool                 the subject was detected in the frame
observed                    bool                 False where the frame was interpolated
joints_observed             bool[K]              the fit used a detection of the keypoint
reprojection_error_px       float32              confidence-weighted mean 2D error
fx, fy, cx, cy              float32              pinhole intrinsics, pixels
image_width, image_height   int32                pixels
has_world                   bool                 the session has a gravity-aligned world frame
global_orient_world         float32[3]           axis-angle, radians, world frame; NaN without
transl_world                float32[3]           metres, world frame (z: height above the floor)
joints3d_world              float32[K][3]        metres, world frame; NaN without
==========================  ===================  ==============================================

The world frame (:mod:`anonymizer.package.world`: z up against gravity, the floor z = 0) exists
only for sessions whose camera and floor were calibrated; elsewhere ``has_world`` is False and
the ``*_world`` columns are NaN, never a guessed frame. The columns are in every table so that
sessions with and without a world share one schema (one Hugging Face dataset).

The schema's key-value metadata ``anonymizer`` (JSON) names the table version, the posed bones,
the keypoints and the phenotype labels. Pages carry CRC checksums, checked on every read here;
compression is zstd.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anonymizer.core.errors import StageError
from anonymizer.core.hashing import sha256_file
from anonymizer.package.ledger import FileLedger, SealedOutput
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo

logger = logging.getLogger(__name__)

PARQUET_SCHEMA_VERSION = "1.3.0"  # 1.1.0: joints_observed; 1.2.0: phenotype_<label> columns; 1.3.0: the world frame
METADATA_KEY = b"anonymizer"
DEFAULT_SPLIT = "train"
ROW_GROUP_ROWS = 8192
DEFAULT_ROWS_PER_SHARD = 250_000  # about 200 MB of zstd Parquet for anny
_COMPRESSION = "zstd"


@dataclass(frozen=True)
class TableLayout:
    """What fixes a frame table's shape: the names along each array axis."""

    pose_bones: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    phenotype_labels: tuple[str, ...]

    @classmethod
    def of(cls, info: SessionInfo) -> TableLayout:
        return cls(tuple(info.pose_bones), tuple(info.keypoint_names), tuple(info.phenotype))

    def metadata(self) -> dict[str, Any]:
        return {
            "table_version": PARQUET_SCHEMA_VERSION,
            "pose_bones": list(self.pose_bones),
            "keypoint_names": list(self.keypoint_names),
            "phenotype_labels": list(self.phenotype_labels),
        }

    @classmethod
    def from_metadata(cls, payload: dict[str, Any]) -> TableLayout:
        return cls(
            tuple(payload["pose_bones"]), tuple(payload["keypoint_names"]), tuple(payload["phenotype_labels"])
        )


def _field(name: str, kind: pa.DataType, description: str) -> pa.Field:
    return pa.field(name, kind, nullable=False, metadata={b"description": description.encode("utf-8")})


def _array_type(dims: tuple[int, ...]) -> pa.DataType:
    """Nested fixed-size lists of float32; items named ``element``, as Parquet reads them back."""
    kind: pa.DataType = pa.float32()
    for dim in reversed(dims):
        kind = pa.list_(pa.field("element", kind), dim)
    return kind


def _bool_list(k: int) -> pa.DataType:
    """A fixed-size list of ``k`` booleans, items named ``element`` like :func:`_array_type`'s."""
    return pa.list_(pa.field("element", pa.bool_()), k)


def phenotype_column(label: str) -> str:
    """The column of one named shape parameter."""
    return f"phenotype_{label}"


def frame_schema(layout: TableLayout) -> pa.Schema:
    """The Arrow schema of a frame table of this layout, with its metadata."""
    f32 = pa.float32()
    vec3 = _array_type((3,))
    nb, k, p = len(layout.pose_bones), len(layout.keypoint_names), len(layout.phenotype_labels)
    fields = [
        _field("subject_id", pa.string(), "pseudonymous subject id"),
        _field("session_id", pa.string(), "pseudonymous session (clip) id"),
        _field("frame", pa.int32(), "frame index in the clip, from 0"),
        _field("time_s", pa.float64(), "seconds from the clip start, frame / fps"),
        _field("body_model", pa.string(), "body model the parameters belong to"),
        _field("phenotype", _array_type((p,)), "body-model shape parameters, in phenotype_labels order"),
        # The same values by name: a table viewer or DataFrame shows "age", not element 1 of 6.
        *(_field(phenotype_column(label), f32, f"body-model shape parameter {label!r}") for label in layout.phenotype_labels),
        _field("global_orient", vec3, "axis-angle of the body, radians, camera frame"),
        _field("transl", vec3, "translation of the body, metres, camera frame"),
        _field("body_pose", _array_type((nb, 3)), "axis-angle per posed bone, radians, pose_bones order"),
        _field("joints3d", _array_type((k, 3)), "3D keypoints, metres, camera frame, keypoint_names order"),
        _field("keypoints2d", _array_type((k, 3)), "x px, y px, confidence 0-1; NaN where not detected"),
        _field("has_keypoints", pa.bool_(), "the subject was detected in this frame"),
        _field("observed", pa.bool_(), "False where the frame was interpolated, not fitted"),
        _field(
            "joints_observed", _bool_list(k),
            "per keypoint: True where the fit used a detection of it; False where out of view, rejected as a detector "
            "error or interpolated, so the priors and neighbouring frames placed it",
        ),
        _field("reprojection_error_px", f32, "confidence-weighted mean 2D error, pixels"),
        _field("fx", f32, "focal length, pixels"),
        _field("fy", f32, "focal length, pixels"),
        _field("cx", f32, "principal point, pixels"),
        _field("cy", f32, "principal point, pixels"),
        _field("image_width", pa.int32(), "pixels"),
        _field("image_height", pa.int32(), "pixels"),
        _field("has_world", pa.bool_(), "the session has a gravity-aligned world frame (a calibrated camera and floor)"),
        _field("global_orient_world", vec3, "axis-angle of the body, radians, world frame (z up, floor z = 0); NaN without one"),
        _field("transl_world", vec3, "translation of the body, metres, world frame; NaN without one"),
        _field("joints3d_world", _array_type((k, 3)), "3D keypoints, metres, world frame, keypoint_names order; NaN without one"),
    ]
    metadata = {METADATA_KEY: json.dumps(layout.metadata(), sort_keys=True).encode("utf-8")}
    return pa.schema(fields, metadata=metadata)


def _fixed(values: np.ndarray, dims: tuple[int, ...]) -> pa.Array:
    """(N, *dims) float32 array -> nested fixed-size lists."""
    out: pa.Array = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1))
    for depth in range(len(dims) - 1, -1, -1):
        out = pa.FixedSizeListArray.from_arrays(out, type=_array_type(dims[depth:]))
    return out


def _joints_observed(batch: FrameBatch, k: int) -> pa.Array:
    """(N,) fixed-size lists of K booleans; fit records without the flags read as every keypoint
    of a fitted frame."""
    flags = batch.joints_observed if batch.joints_observed is not None else np.repeat(batch.observed[:, None], k, axis=1)
    return pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(flags, dtype=bool).reshape(-1)), type=_bool_list(k))


def batch_table(info: SessionInfo, batch: FrameBatch, schema: pa.Schema) -> pa.Table:
    """One batch of one session as rows of the frame table."""
    n = len(batch)
    cam = info.camera
    pheno = np.broadcast_to(np.array(list(info.phenotype.values()), np.float32), (n, len(info.phenotype)))
    columns = {
        "subject_id": pa.array([info.subject_id] * n, pa.string()),
        "session_id": pa.array([info.session_id] * n, pa.string()),
        "frame": pa.array(batch.frame.astype(np.int32)),
        "time_s": pa.array(batch.frame / info.fps),
        "body_model": pa.array([info.body_model] * n, pa.string()),
        "phenotype": _fixed(pheno, (len(info.phenotype),)),
        **{phenotype_column(label): pa.array(np.full(n, value, np.float32)) for label, value in info.phenotype.items()},
        "global_orient": _fixed(batch.global_orient, (3,)),
        "transl": _fixed(batch.transl, (3,)),
        "body_pose": _fixed(batch.body_pose, (info.n_bones, 3)),
        "joints3d": _fixed(batch.joints3d, (info.n_keypoints, 3)),
        "keypoints2d": _fixed(batch.keypoints2d, (info.n_keypoints, 3)),
        "has_keypoints": pa.array(batch.has_keypoints),
        "observed": pa.array(batch.observed),
        "joints_observed": _joints_observed(batch, info.n_keypoints),
        "reprojection_error_px": pa.array(batch.reprojection_error_px.astype(np.float32)),
        "fx": pa.array(np.full(n, cam.fx, np.float32)),
        "fy": pa.array(np.full(n, cam.fy, np.float32)),
        "cx": pa.array(np.full(n, cam.cx, np.float32)),
        "cy": pa.array(np.full(n, cam.cy, np.float32)),
        "image_width": pa.array(np.full(n, cam.width, np.int32)),
        "image_height": pa.array(np.full(n, cam.height, np.int32)),
        **_world_columns(info, batch),
    }
    return pa.Table.from_arrays([columns[f.name] for f in schema], schema=schema)


def _world_columns(info: SessionInfo, batch: FrameBatch) -> dict[str, pa.Array]:
    """The ``*_world`` columns of a batch: its trajectories in the session's world, NaN without one."""
    n, k = len(batch), info.n_keypoints
    world = info.world
    if world is None:
        orient, transl, joints = np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full((n, k, 3), np.nan)
    else:
        orient, transl, joints = world.orientations(batch.global_orient), world.translations(batch.transl), world.points(batch.joints3d)
    return {
        "has_world": pa.array(np.full(n, world is not None)),
        "global_orient_world": _fixed(orient, (3,)),
        "transl_world": _fixed(transl, (3,)),
        "joints3d_world": _fixed(joints, (k, 3)),
    }


def _writer(where: Path, schema: pa.Schema) -> pq.ParquetWriter:
    return pq.ParquetWriter(
        str(where), schema, compression=_COMPRESSION, write_page_checksum=True, write_statistics=True
    )


class SessionParquetWriter(SealedOutput):
    """Context manager writing one session's part of the frame table, batch by batch.

    Rows are buffered into row groups of :data:`ROW_GROUP_ROWS`, so memory holds one row group.
    """

    def __init__(self, path: str | Path, info: SessionInfo, ledger: FileLedger | None = None):
        super().__init__(path, ledger)
        self.info = info
        self.schema = frame_schema(TableLayout.of(info))
        self._sequence = FrameSequence(info)
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._writer: pq.ParquetWriter | None = None

    def _open(self) -> None:
        self._writer = _writer(self.tmp, self.schema)

    def write(self, batch: FrameBatch) -> None:
        assert self._writer is not None, "use SessionParquetWriter as a context manager"
        self._sequence.admit(batch)
        self._pending.append(batch_table(self.info, batch, self.schema))
        self._pending_rows += len(batch)
        if self._pending_rows >= ROW_GROUP_ROWS:
            self._flush()

    def _flush(self) -> None:
        assert self._writer is not None
        if self._pending:
            self._writer.write_table(pa.concat_tables(self._pending), row_group_size=ROW_GROUP_ROWS)
        self._pending, self._pending_rows = [], 0

    def _finish(self) -> tuple[int, str]:
        assert self._writer is not None
        self._sequence.require_complete()
        self._flush()
        self._writer.close()
        self._writer = None
        return self.tmp.stat().st_size, sha256_file(self.tmp)

    def _abort(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def shard_name(split: str, index: int, total: int) -> str:
    """``<split>-<index>-of-<total>.parquet``, five digits each."""
    return f"{split}-{index:05d}-of-{total:05d}.parquet"


class _ShardWriter(SealedOutput):
    def __init__(self, path: Path, schema: pa.Schema, ledger: FileLedger | None):
        super().__init__(path, ledger)
        self.schema = schema
        self.writer: pq.ParquetWriter | None = None

    def _open(self) -> None:
        self.writer = _writer(self.tmp, self.schema)

    def _finish(self) -> tuple[int, str]:
        assert self.writer is not None
        self.writer.close()
        return self.tmp.stat().st_size, sha256_file(self.tmp)

    def _abort(self) -> None:
        if self.writer is not None:
            self.writer.close()


def reshard(
    parts: Iterable[Path],
    data_dir: Path,
    *,
    split: str = DEFAULT_SPLIT,
    rows_per_shard: int = DEFAULT_ROWS_PER_SHARD,
    ledger: FileLedger | None = None,
) -> list[Path]:
    """Re-cut session parts (in the order given) into ``data_dir/<split>-k-of-n.parquet``.

    Every part must have the same schema. Streams one row group at a time. Returns the shards.
    """
    parts = list(parts)
    if not parts:
        return []
    files = [pq.ParquetFile(str(p)) for p in parts]
    schema = files[0].schema_arrow
    for path, file in zip(parts, files):
        if not file.schema_arrow.equals(schema, check_metadata=True):
            raise StageError("package", "release", f"{path.name}: frame table schema differs from {parts[0].name}")
    total_rows = sum(f.metadata.num_rows for f in files)
    n_shards = max(1, math.ceil(total_rows / rows_per_shard))
    data_dir.mkdir(parents=True, exist_ok=True)
    shards = [data_dir / shard_name(split, i, n_shards) for i in range(n_shards)]
    index, written = 0, 0
    current = _ShardWriter(shards[0], schema, ledger).__enter__()
    try:
        for file in files:
            for group in range(file.num_row_groups):
                table = file.read_row_group(group)
                start = 0
                while start < table.num_rows:
                    if written == rows_per_shard:
                        current.__exit__(None, None, None)
                        index, written = index + 1, 0
                        current = _ShardWriter(shards[index], schema, ledger).__enter__()
                    take = min(table.num_rows - start, rows_per_shard - written)
                    assert current.writer is not None
                    current.writer.write_table(table.slice(start, take), row_group_size=ROW_GROUP_ROWS)
                    start += take
                    written += take
    except BaseException as exc:
        current.__exit__(type(exc), exc, exc.__traceback__)
        raise
    current.__exit__(None, None, None)
    assert index == n_shards - 1
    return shards



def verify_parquet(path: str | Path) -> list[str]:
    """Every problem with one frame-table file: footer, schema, page CRCs and values."""
    path = Path(path)
    try:
        file = pq.ParquetFile(str(path), page_checksum_verification=True)
        metadata = file.schema_arrow.metadata or {}
        payload = json.loads(metadata[METADATA_KEY])
    except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
        return [f"{path}: not a readable frame table ({type(exc).__name__}: {exc})"]
    if payload.get("table_version") != PARQUET_SCHEMA_VERSION:
        return [f"{path}: table version {payload.get('table_version')!r}, this code reads {PARQUET_SCHEMA_VERSION}"]
    try:
        expected = frame_schema(TableLayout.from_metadata(payload))
    except (KeyError, TypeError) as exc:
        return [f"{path}: unreadable table metadata ({exc})"]
    if not file.schema_arrow.equals(expected, check_metadata=True):
        return [f"{path}: schema differs from frame table version {PARQUET_SCHEMA_VERSION}"]
    problems: list[str] = []
    try:
        for group in range(file.num_row_groups):
            table = file.read_row_group(group)
            for name in ("global_orient", "transl", "body_pose", "joints3d", "reprojection_error_px", "phenotype"):
                values = _flat(table.column(name))
                if not np.isfinite(values).all():
                    problems.append(f"{path}: row group {group}: non-finite {name}")
            frames = table.column("frame").to_numpy()
            sessions = table.column("session_id").to_numpy(zero_copy_only=False)
            same = sessions[1:] == sessions[:-1]
            if np.any(np.diff(frames)[same] != 1):
                problems.append(f"{path}: row group {group}: frames of a session are not consecutive")
    except (OSError, pa.ArrowException) as exc:
        problems.append(f"{path}: damaged ({type(exc).__name__}: {exc})")
    return problems


def _flat(column: pa.ChunkedArray) -> np.ndarray:
    """The leaf values of a (nested fixed-size list) float column."""
    array = column.combine_chunks()
    while pa.types.is_fixed_size_list(array.type):
        array = array.flatten()
    return array.to_numpy(zero_copy_only=False)
