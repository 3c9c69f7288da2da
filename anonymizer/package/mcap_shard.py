"""A subject's MCAP shard: fitted body parameters and 2D keypoints, one message per frame.

Layout of one file (one subject of one clip):

- channel ``/body/params``, schema ``anonymizer.BodyParams`` (:class:`BodyParamsMessage`);
- channel ``/keypoints/2d``, schema ``anonymizer.Keypoints2D`` (:class:`Keypoints2DMessage`);
- message encoding ``json``, schema encoding ``jsonschema`` with the JSON schema embedded, so the
  file can be checked without this code; zstd-compressed chunks with CRCs, a data-section CRC and
  a summary CRC;
- ``log_time`` = ``publish_time`` = nanoseconds from the clip start (``frame / fps``), so the
  first frame is at 0. No wall-clock time is written anywhere: a capture date could identify a
  child. Messages are written in time order.

The writer streams: memory holds one chunk (1 MiB) however long the clip. The file is written
under a temporary name and renamed when whole. The reader turns CRC validation on, which the
``mcap`` reader leaves off by default (a corrupted chunk would otherwise read through silently),
and raises :class:`~anonymizer.core.errors.VerificationError` naming the file.
"""

from __future__ import annotations

import heapq
import json
import logging
import os
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Iterable, Iterator

import zstandard
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.stream_reader import CRCValidationError
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel, ValidationError

from anonymizer.core.errors import StageError, VerificationError
from anonymizer.core.hashing import canonical_json, sha256_file
from anonymizer.core.records import KEYPOINT_NAMES, ClipInfo, FitFrame, FitTrack, Person2D
from anonymizer.package.messages import (
    MODELS_BY_SCHEMA_NAME,
    BodyParamsMessage,
    Keypoints2DMessage,
    message_json_schema,
    schema_version_from_id,
)

logger = logging.getLogger(__name__)

TOPIC_BODY_PARAMS = "/body/params"
TOPIC_KEYPOINTS_2D = "/keypoints/2d"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
CHUNK_SIZE = 1 << 20  # bytes of uncompressed messages per chunk

_TOPIC_MODELS: dict[str, type[BaseModel]] = {
    TOPIC_BODY_PARAMS: BodyParamsMessage,
    TOPIC_KEYPOINTS_2D: Keypoints2DMessage,
}

# Footer record: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8) + crc (4),
# followed by the 8-byte closing magic.
_MAGIC_LEN = 8
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
_DATA_END_LEN = 1 + 8 + 4  # opcode, length, data_section_crc
_OPCODE_FOOTER = 0x02
_OPCODE_DATA_END = 0x0F

# What a damaged file can make the mcap reader raise; anything else is a bug and propagates.
_DECODE_ERRORS = (
    McapError,
    CRCValidationError,
    zstandard.ZstdError,
    struct.error,
    EOFError,
    OverflowError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
)


def frame_time_ns(frame: int, fps: float) -> int:
    """Nanoseconds from the clip start to ``frame`` at ``fps`` frames per second.

    Rounded rather than truncated, so that e.g. frame 7 at 10 fps is exactly 700 ms and not one
    nanosecond short from floating-point error.
    """
    return round(frame * 1e9 / fps)


class SubjectMcapWriter:
    """Context manager that writes one subject's MCAP shard as messages arrive.

    ``add_body`` and ``add_keypoints`` must be called in non-decreasing frame order. On a clean
    exit the file is finished, renamed into place and :attr:`summary` holds the message counts,
    size and SHA-256; on an exception the partial file is removed.
    """

    def __init__(self, path: str | Path, clip: ClipInfo, track: FitTrack):
        self.path = Path(path)
        self.clip = clip
        self.track = track
        self.summary: dict[str, Any] = {}
        self._tmp = self.path.with_name(self.path.name + ".incomplete")
        self._handle: IO[bytes] | None = None
        self._writer: Writer | None = None
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {TOPIC_BODY_PARAMS: 0, TOPIC_KEYPOINTS_2D: 0}
        self._last_frame = -1

    def __enter__(self) -> SubjectMcapWriter:
        self._handle = open(self._tmp, "wb")
        self._writer = Writer(
            self._handle,
            chunk_size=CHUNK_SIZE,
            compression=CompressionType.ZSTD,
            enable_crcs=True,
            enable_data_crcs=True,
        )
        self._writer.start(profile="", library="anonymizer")
        for topic, model in _TOPIC_MODELS.items():
            schema_id = self._writer.register_schema(
                name=model.SCHEMA_NAME,
                encoding=SCHEMA_ENCODING,
                data=canonical_json(message_json_schema(model)),
            )
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=schema_id
            )
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._writer is not None and self._handle is not None
        try:
            if exc_type is None:
                self._writer.finish()
                self._handle.flush()
                os.fsync(self._handle.fileno())
        finally:
            self._handle.close()
        if exc_type is not None:
            self._tmp.unlink(missing_ok=True)
            return
        os.replace(self._tmp, self.path)
        self.summary = {
            "messages": dict(self._counts),
            "bytes": self.path.stat().st_size,
            "sha256": sha256_file(self.path),
        }
        logger.debug("wrote %s: %s", self.path.name, self._counts)

    def _check_frame(self, frame: int) -> None:
        if not 0 <= frame < self.clip.n_frames:
            raise StageError(
                "package", self.clip.clip_id, f"frame {frame} outside 0..{self.clip.n_frames - 1}"
            )
        if frame < self._last_frame:
            raise StageError(
                "package", self.clip.clip_id, f"frame {frame} after frame {self._last_frame}"
            )
        self._last_frame = frame

    def _add(self, topic: str, frame: int, message: BaseModel) -> None:
        assert self._writer is not None, "use SubjectMcapWriter as a context manager"
        time_ns = frame_time_ns(frame, self.clip.fps)
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=time_ns,
            publish_time=time_ns,
            data=message.model_dump_json().encode("utf-8"),
            sequence=self._counts[topic],
        )
        self._counts[topic] += 1

    def add_body(self, fit: FitFrame) -> None:
        """Write the fitted parameters of one frame of this track."""
        if fit.track_id != self.track.track_id:
            raise StageError(
                "package", self.clip.clip_id, f"frame of track {fit.track_id} in a shard of track "
                f"{self.track.track_id}"
            )
        self._check_frame(fit.frame)
        message = BodyParamsMessage(
            clip_id=self.clip.clip_id,
            subject_id=self.track.subject_id,
            frame=fit.frame,
            time_s=fit.frame / self.clip.fps,
            body_model=self.track.body_model,
            pose_bones=self.track.pose_bones,
            phenotype=self.track.phenotype,
            global_orient=fit.global_orient,
            transl=fit.transl,
            body_pose=fit.body_pose,
            joints3d=fit.joints3d,
            reprojection_error_px=fit.reprojection_error_px,
            observed=fit.observed,
        )
        self._add(TOPIC_BODY_PARAMS, fit.frame, message)

    def add_keypoints(self, frame: int, person: Person2D) -> None:
        """Write the 2D keypoints (pixels) of this subject in one frame."""
        self._check_frame(frame)
        message = Keypoints2DMessage(
            clip_id=self.clip.clip_id,
            subject_id=self.track.subject_id,
            frame=frame,
            time_s=frame / self.clip.fps,
            keypoint_names=list(KEYPOINT_NAMES),
            keypoints=person.keypoints,
            image_width=self.clip.width,
            image_height=self.clip.height,
        )
        self._add(TOPIC_KEYPOINTS_2D, frame, message)


def write_subject_mcap(
    path: str | Path,
    clip: ClipInfo,
    track: FitTrack,
    frames: Iterable[FitFrame],
    keypoints2d: Iterable[tuple[int, Person2D]],
) -> dict[str, Any]:
    """Write one subject's shard from two streams, each in non-decreasing frame order.

    The streams are merged by frame as they are consumed, so neither is held in memory.
    Returns the summary: ``{"messages": {topic: count}, "bytes": int, "sha256": str}``.
    """
    bodies = ((fit.frame, 0, fit) for fit in frames)
    points = ((frame, 1, person) for frame, person in keypoints2d)
    with SubjectMcapWriter(path, clip, track) as writer:
        for frame, kind, item in heapq.merge(bodies, points, key=lambda entry: entry[:2]):
            if kind == 0:
                writer.add_body(item)
            else:
                writer.add_keypoints(frame, item)
    return writer.summary


@dataclass(frozen=True)
class RawMessage:
    """One message as stored: topic, schema name, embedded schema (parsed), time and JSON bytes."""

    topic: str
    schema_name: str
    schema: dict[str, Any]
    log_time: int  # ns from the clip start
    publish_time: int  # ns from the clip start
    data: bytes  # the message, JSON


class _BoundedFile:
    """A file whose reads never ask for more than what is left.

    A damaged length field can claim exabytes; the mcap reader would ask the file for all of it
    at once and fail with ``MemoryError`` instead of a short read that it reports as damage.
    """

    def __init__(self, handle: IO[bytes], size: int):
        self._handle = handle
        self._size = size

    def read(self, size: int = -1) -> bytes:
        left = max(0, self._size - self._handle.tell())
        return self._handle.read(left if size is None or size < 0 else min(size, left))


def _check_end_records(path: Path) -> None:
    """Check the records the mcap reader trusts blindly: the footer, its summary CRC, DataEnd.

    The reader never checks the summary CRC, and it skips records of unknown opcode, so one
    flipped bit in the DataEnd opcode would silently skip the data-section CRC check.
    """
    size = path.stat().st_size
    footer_at = size - _MAGIC_LEN - _FOOTER_LEN
    if footer_at < _MAGIC_LEN + _DATA_END_LEN:
        raise VerificationError([f"{path}: too short to be an MCAP file ({size} bytes)"])
    with open(path, "rb") as handle:
        handle.seek(footer_at)
        footer = handle.read(_FOOTER_LEN)
        opcode, length, summary_start, _summary_offset_start, summary_crc = struct.unpack(
            "<BQQQI", footer
        )
        if opcode != _OPCODE_FOOTER or length != _FOOTER_LEN - 9:
            raise VerificationError([f"{path}: no MCAP footer at the end of the file"])
        data_end_at = (summary_start or footer_at) - _DATA_END_LEN
        if not _MAGIC_LEN <= data_end_at <= footer_at - _DATA_END_LEN:
            raise VerificationError([f"{path}: summary offset {summary_start} outside the file"])
        handle.seek(data_end_at)
        opcode, length = struct.unpack("<BQ", handle.read(9))
        if opcode != _OPCODE_DATA_END or length != 4:
            raise VerificationError([f"{path}: no DataEnd record before the summary"])
        if summary_crc == 0:
            return
        handle.seek(data_end_at + _DATA_END_LEN)
        crc = zlib.crc32(handle.read(footer_at - data_end_at - _DATA_END_LEN))
        crc = zlib.crc32(footer[:-4], crc)
    if crc != summary_crc:
        raise VerificationError([f"{path}: summary CRC mismatch"])


def iter_mcap_messages(path: str | Path) -> Iterator[RawMessage]:
    """Every message of an MCAP file in file order, with every CRC the file carries checked.

    Chunk CRCs and the data-section CRC are checked while streaming; the footer, DataEnd and
    summary CRC first.
    Raises :class:`VerificationError` naming the file if any check fails or a record is damaged.
    """
    path = Path(path)
    _check_end_records(path)
    schemas: dict[int, dict[str, Any]] = {}
    try:
        size = path.stat().st_size
        with open(path, "rb") as handle:
            # A record longer than the file is damage; the default limit (4 GiB) would try to
            # allocate it first.
            reader = NonSeekingReader(
                _BoundedFile(handle, size),  # type: ignore[arg-type]
                validate_crcs=True, record_size_limit=size
            )
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema is None or schema.encoding != SCHEMA_ENCODING:
                    raise VerificationError(
                        [f"{path}: channel {channel.topic} has no {SCHEMA_ENCODING} schema"]
                    )
                if channel.message_encoding != MESSAGE_ENCODING:
                    raise VerificationError(
                        [f"{path}: channel {channel.topic} is encoded as "
                         f"{channel.message_encoding!r}, not {MESSAGE_ENCODING!r}"]
                    )
                if schema.id not in schemas:
                    schemas[schema.id] = json.loads(schema.data)
                yield RawMessage(
                    topic=channel.topic,
                    schema_name=schema.name,
                    schema=schemas[schema.id],
                    log_time=message.log_time,
                    publish_time=message.publish_time,
                    data=message.data,
                )
    except _DECODE_ERRORS as exc:
        raise VerificationError([f"{path}: damaged MCAP ({type(exc).__name__}: {exc})"]) from exc
    except ValueError as exc:  # JSON of an embedded schema
        raise VerificationError([f"{path}: unreadable embedded schema ({exc})"]) from exc


def read_mcap_schemas(path: str | Path) -> dict[str, dict[str, Any]]:
    """Schema name -> embedded JSON schema of every schema an MCAP file declares.

    Read from the summary section (its CRC checked), without decoding the messages; a file
    without a summary is read through.
    """
    path = Path(path)
    _check_end_records(path)
    try:
        with open(path, "rb") as handle:
            summary = SeekingReader(handle, validate_crcs=True).get_summary()
            if summary is not None:
                return {s.name: json.loads(s.data) for s in summary.schemas.values()}
    except _DECODE_ERRORS as exc:
        raise VerificationError([f"{path}: damaged MCAP ({type(exc).__name__}: {exc})"]) from exc
    except ValueError as exc:
        raise VerificationError([f"{path}: unreadable embedded schema ({exc})"]) from exc
    return {raw.schema_name: raw.schema for raw in iter_mcap_messages(path)}


def read_subject_mcap(path: str | Path) -> Iterator[tuple[str, BaseModel]]:
    """Yield ``(topic, message)`` for every message of a shard, CRCs checked.

    Messages come in file order, which is time order for shards :class:`SubjectMcapWriter`
    writes.

    Each message is parsed into the model its schema names; a damaged file, an unknown schema,
    a schema version this code does not read, or a message that does not parse raises
    :class:`VerificationError` naming the file.
    """
    path = Path(path)
    for raw in iter_mcap_messages(path):
        model = MODELS_BY_SCHEMA_NAME.get(raw.schema_name)
        if model is None or _TOPIC_MODELS.get(raw.topic) is not model:
            raise VerificationError(
                [f"{path}: unexpected schema {raw.schema_name!r} on topic {raw.topic!r}"]
            )
        version = schema_version_from_id(str(raw.schema.get("$id", "")))
        if version != model.SCHEMA_VERSION:
            raise VerificationError(
                [f"{path}: {raw.schema_name} version {version} cannot be read "
                 f"(this code reads {model.SCHEMA_VERSION})"]
            )
        try:
            message = model.model_validate_json(raw.data)
        except ValidationError as exc:
            raise VerificationError(
                [f"{path}: invalid {raw.schema_name} message at {raw.log_time} ns: {exc}"]
            ) from exc
        yield raw.topic, message
