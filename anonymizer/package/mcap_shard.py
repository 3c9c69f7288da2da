"""A subject's MCAP shard of one session: body parameters, 3D joints, 2D keypoints, camera, scene.

Layout of one file (one subject, one session), every message protobuf-encoded with its
``FileDescriptorSet`` embedded as the schema (schema encoding ``protobuf``):

========================  ================================  ===============================
topic                     schema                            messages
========================  ================================  ===============================
``/subject``              ``anonymizer.Subject``            one, at time 0
``/body/params``          ``anonymizer.BodyParams``         one per frame
``/body/joints3d``        ``anonymizer.Joints3D``           one per frame
``/keypoints/2d``         ``anonymizer.Keypoints2D``        one per frame with a detection
``/camera/calibration``   ``foxglove.CameraCalibration``    one per frame
``/scene/skeleton``       ``foxglove.SceneUpdate``          one per frame (joints as lines)
``/scene/mesh``           ``foxglove.SceneUpdate``          one per frame where the rig has a mesh:
                                                            the posed body mesh, a GLB model
``/keypoints/annotations``  ``foxglove.ImageAnnotations``   one per frame with a detection (2D
                                                            keypoints and their skeleton, pixels)
``/tf``                   ``foxglove.FrameTransforms``      one, at time 0: the camera in the
                                                            ``world`` frame, or in ``camera_upright``
========================  ================================  ===============================

Frames: every entity is in ``camera`` (OpenCV axes). With a calibrated camera and floor,
``/tf`` places it in ``world`` (:mod:`anonymizer.package.world`: z up against gravity, the floor
z = 0); without, in ``camera_upright``, the camera frame turned so the image's up is +z for
viewing, which is not gravity-aligned and claims nothing about the floor.

The mesh (:mod:`anonymizer.package.scene_mesh`): Foxglove does not play a GLB's skinning
animation, so each frame embeds the mesh posed for that frame (``ModelPrimitive.data``,
``media_type`` ``model/gltf-binary``): the vertices and triangles of the rig the release's GLB
carries. For anny that is 275 kB a frame before zstd and about 108 kB in the file (a 4 s demo
session at 25 fps: 10.9 MB against 0.17 MB without the mesh); ``[package] mcap_mesh = false``
leaves it out. No mesh without one in the rig (SMPL-A unless ``embed_licensed_mesh``). Chunks
are 4 MiB so that a chunk holds a dozen frames' meshes and zstd stores their shared triangle
indices once (1 MiB chunks: 134 kB a frame).

The ``foxglove.*`` messages are Foxglove's built-in schemas (written with ``foxglove-sdk``), so
the motion plays in Foxglove's 3D panel as it is; the ``anonymizer.*`` ones are described in
:mod:`anonymizer.package.messages`. An MCAP metadata record ``anonymizer`` names the shard
schema version and the pseudonyms.

``log_time`` = ``publish_time`` = nanoseconds from the clip start (``frame / fps``), so the
first clip frame is at 0. No wall-clock time is written anywhere: a capture date could identify
a child. Messages are written in time order in zstd chunks with CRCs, a data-section CRC and a
summary CRC.

The writer streams: memory holds one chunk (4 MiB), one batch of frames and the mesh of
``MESH_FRAMES`` frames however long the session. The reader checks every CRC the file carries,
which the ``mcap`` library's readers leave off by default (a corrupted chunk would otherwise read
through silently); it splits the records itself, for speed (:func:`iter_mcap_messages`), and raises
:class:`~anonymizer.core.errors.VerificationError` naming the file.
"""

from __future__ import annotations

import functools
import io
import itertools
import logging
import math
import struct
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Schema
from mcap.stream_reader import CRCValidationError

from anonymizer.core.errors import StageError, VerificationError
from anonymizer.core.hashing import sha256_file
from anonymizer.package.ledger import FileLedger, SealedOutput
from anonymizer.package.messages import (
    BODY_PARAMS,
    JOINTS_3D,
    KEYPOINTS_2D,
    SHARD_SCHEMA_VERSION,
    SUBJECT,
    message_classes,
    shard_classes,
    shard_descriptor_set,
)
from anonymizer.package.rig import SkeletonRig, matrix_to_quat_xyzw
from anonymizer.package.scene_mesh import MEDIA_TYPE, MeshGlbEncoder, posed_vertices
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo
from anonymizer.package.world import CAMERA, WORLD

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    import foxglove
    import foxglove.channels
    import foxglove.messages as fox
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

logger = logging.getLogger(__name__)

TOPIC_SUBJECT = "/subject"
TOPIC_BODY_PARAMS = "/body/params"
TOPIC_JOINTS_3D = "/body/joints3d"
TOPIC_KEYPOINTS_2D = "/keypoints/2d"
TOPIC_CAMERA = "/camera/calibration"
TOPIC_SCENE = "/scene/skeleton"
TOPIC_MESH = "/scene/mesh"
TOPIC_ANNOTATIONS = "/keypoints/annotations"
TOPIC_TF = "/tf"
ENCODING = "protobuf"
METADATA_NAME = "anonymizer"
CAMERA_FRAME = CAMERA
WORLD_FRAME = WORLD  # gravity-aligned, only with a calibrated camera and floor
VIEW_FRAME = "camera_upright"  # without them: the camera turned image-up to +z, for viewing only
CHUNK_SIZE = 1 << 22  # bytes of uncompressed messages per chunk
MESH_FRAMES = 64  # frames of the mesh posed at once (64 of anny's: 13 MB)

# The schema of each topic; foxglove schemas come from foxglove-sdk.
TOPIC_SCHEMAS: dict[str, str] = {
    TOPIC_SUBJECT: SUBJECT,
    TOPIC_BODY_PARAMS: BODY_PARAMS,
    TOPIC_JOINTS_3D: JOINTS_3D,
    TOPIC_KEYPOINTS_2D: KEYPOINTS_2D,
    TOPIC_CAMERA: "foxglove.CameraCalibration",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_MESH: "foxglove.SceneUpdate",
    TOPIC_ANNOTATIONS: "foxglove.ImageAnnotations",
    TOPIC_TF: "foxglove.FrameTransforms",
}
# Topics a shard may lack: the writer's channels appear with their first message, and a rig
# without a mesh (SMPL-A unless embed_licensed_mesh) gives no /scene/mesh message.
OPTIONAL_TOPICS = frozenset({TOPIC_MESH})
_FOXGLOVE_CHANNELS = {
    "foxglove.CameraCalibration": foxglove.channels.CameraCalibrationChannel,
    "foxglove.SceneUpdate": foxglove.channels.SceneUpdateChannel,
    "foxglove.ImageAnnotations": foxglove.channels.ImageAnnotationsChannel,
    "foxglove.FrameTransforms": foxglove.channels.FrameTransformsChannel,
}

# Lines of the skeleton drawn in the scene, by keypoint name (pairs with a missing name are skipped).
SKELETON_EDGES: tuple[tuple[str, str], ...] = (
    ("nose", "left_eye"), ("nose", "right_eye"), ("left_eye", "left_ear"), ("right_eye", "right_ear"),
    ("left_ear", "left_shoulder"), ("right_ear", "right_shoulder"),  # the face joined to the body (COCO's skeleton)
    ("left_shoulder", "right_shoulder"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip"), ("left_hip", "right_hip"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"), ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
    ("left_ankle", "left_heel"), ("left_ankle", "left_big_toe"), ("left_big_toe", "left_small_toe"),
    ("right_ankle", "right_heel"), ("right_ankle", "right_big_toe"), ("right_big_toe", "right_small_toe"),
)  # fmt: skip
# Camera frame -> camera_upright: -90 degrees about x (camera forward = +y, image up = +z).
_CAMERA_IN_VIEW = (-math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # quaternion x, y, z, w

# Footer record: opcode (1) + length (8) + summary_start (8) + summary_offset_start (8) + crc (4),
# followed by the 8-byte closing magic.
_MAGIC = b"\x89MCAP0\r\n"  # at both ends of the file
_MAGIC_LEN = len(_MAGIC)
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4
_DATA_END_LEN = 1 + 8 + 4  # opcode, length, data_section_crc
_OPCODE_FOOTER = 0x02
_OPCODE_DATA_END = 0x0F

# What a damaged file can make the mcap reader or protobuf raise; anything else is a bug.
_DECODE_ERRORS = (
    McapError,
    CRCValidationError,
    zstandard.ZstdError,
    DecodeError,
    struct.error,
    EOFError,
    OverflowError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
    TypeError,
)


def frame_time_ns(frame: int, fps: float) -> int:
    """Nanoseconds from the clip start to ``frame`` at ``fps`` frames per second.

    Rounded rather than truncated, so that e.g. frame 7 at 10 fps is exactly 700 ms and not one
    nanosecond short from floating-point error.
    """
    return round(frame * 1e9 / fps)


def _stamp(time_ns: int) -> fox.Timestamp:
    return fox.Timestamp(sec=time_ns // 1_000_000_000, nsec=time_ns % 1_000_000_000)


def skeleton_edges(keypoint_names: tuple[str, ...]) -> list[int]:
    """Flattened index pairs of :data:`SKELETON_EDGES` into ``keypoint_names``."""
    index = {name: i for i, name in enumerate(keypoint_names)}
    return [index[n] for a, b in SKELETON_EDGES if a in index and b in index for n in (a, b)]


class SessionMcapWriter(SealedOutput):
    """Context manager writing one session's MCAP shard batch by batch.

    ``write`` takes :class:`FrameBatch` es that continue one another; on a clean exit the file
    must hold every frame of the session. :attr:`counts` holds messages per topic. The file is
    written by ``foxglove-sdk``'s MCAP writer (Rust; the pure-Python ``mcap`` writer costs about
    90 us a message, five times more) in its own logging context, so no other channel of the
    process reaches it; it is hashed once closed.

    ``rig``: the subject's rig; where it holds a mesh, ``/scene/mesh`` carries it posed per frame.
    """

    def __init__(
        self, path: str | Path, info: SessionInfo, rig: SkeletonRig | None = None, ledger: FileLedger | None = None
    ):
        super().__init__(path, ledger)
        if rig is not None and len(rig.animated) != len(info.pose_bones) + 1:
            raise StageError("package", info.session_id, "the rig does not pose the session's bones")
        self._rig = rig if rig is not None and rig.has_mesh else None
        self._mesh = MeshGlbEncoder(rig.faces, len(rig.rest_vertices)) if self._rig is not None else None
        self.info = info
        self.counts: dict[str, int] = {topic: 0 for topic in TOPIC_SCHEMAS}
        self._writer: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self._sequence = FrameSequence(info)
        self._classes = shard_classes()
        self._edges = skeleton_edges(info.keypoint_names)

    def _open(self) -> None:
        # Channels close when their context is collected: keep it for the writer's lifetime.
        context = self._context = foxglove.Context()
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd,
            chunk_size=CHUNK_SIZE,
            profile="",
            calculate_chunk_crcs=True,
            calculate_data_section_crc=True,
            calculate_summary_section_crc=True,
            compression_threads=0,  # one thread: shared machines, and the same bytes every time
        )
        self._writer = foxglove.open_mcap(self.tmp, allow_overwrite=True, context=context, writer_options=options)
        for topic, name in TOPIC_SCHEMAS.items():
            if name in _FOXGLOVE_CHANNELS:
                self._channels[topic] = _FOXGLOVE_CHANNELS[name](topic, context=context)
            else:
                schema = foxglove.Schema(name=name, encoding=ENCODING, data=shard_descriptor_set())
                self._channels[topic] = foxglove.Channel(
                    topic, schema=schema, message_encoding=ENCODING, context=context
                )
        info = self.info
        self._writer.write_metadata(
            METADATA_NAME,
            {
                "shard_schema_version": SHARD_SCHEMA_VERSION,
                "subject_id": info.subject_id,
                "session_id": info.session_id,
            },
        )
        subject = self._classes[SUBJECT](
            subject_id=info.subject_id,
            session_id=info.session_id,
            body_model=info.body_model,
            phenotype_labels=list(info.phenotype),
            phenotype=list(info.phenotype.values()),
            pose_bones=list(info.pose_bones),
            keypoint_names=list(info.keypoint_names),
            fps=info.fps,
            first_frame=info.first_frame,
            n_frames=info.n_frames,
            height_m=info.height_m,
            image_width=info.camera.width,
            image_height=info.camera.height,
        )
        if info.age_years is not None:
            subject.age_years = info.age_years
        self._log(TOPIC_SUBJECT, 0, subject.SerializeToString())
        self._log(TOPIC_TF, 0, fox.FrameTransforms(transforms=[camera_transform(info)]))

    def _log(self, topic: str, time_ns: int, message: Any) -> None:
        assert self._writer is not None, "use SessionMcapWriter as a context manager"
        self._channels[topic].log(message, log_time=time_ns)
        self.counts[topic] += 1

    def write(self, batch: FrameBatch) -> None:
        """Write the messages of a batch of consecutive frames."""
        self._sequence.admit(batch)
        cam = self.info.camera
        intrinsics = [cam.fx, 0.0, cam.cx, 0.0, cam.fy, cam.cy, 0.0, 0.0, 1.0]
        projection = [cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        body, joints, points = (self._classes[n] for n in (BODY_PARAMS, JOINTS_3D, KEYPOINTS_2D))
        n = len(batch)
        orient = batch.global_orient.astype(np.float32).tolist()
        transl = batch.transl.astype(np.float32).tolist()
        pose = batch.body_pose.astype(np.float32).reshape(n, -1).tolist()
        positions = batch.joints3d.astype(np.float32)
        flat_positions = positions.reshape(n, -1).tolist()
        keypoints = batch.keypoints2d.astype(np.float32).reshape(n, -1).tolist()
        errors = batch.reprojection_error_px.astype(np.float32).tolist()
        observed = batch.observed.tolist()
        # Fit records without per-keypoint flags: every keypoint of a fitted frame.
        joints_seen = (batch.joints_observed if batch.joints_observed is not None else np.repeat(batch.observed[:, None], batch.joints3d.shape[1], 1)).tolist()
        detected = batch.has_keypoints.tolist()
        origin = fox.Pose(
            position=fox.Vector3(x=0.0, y=0.0, z=0.0),
            orientation=fox.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        )
        colour = fox.Color(r=0.95, g=0.55, b=0.15, a=1.0)
        for i, frame in enumerate(batch.frame.tolist()):
            time_ns = frame_time_ns(frame, self.info.fps)
            self._log(TOPIC_BODY_PARAMS, time_ns, body(
                frame=frame, global_orient=orient[i], transl=transl[i], body_pose=pose[i],
                reprojection_error_px=errors[i], observed=observed[i],
            ).SerializeToString())
            self._log(TOPIC_JOINTS_3D, time_ns, joints(frame=frame, positions=flat_positions[i], observed=joints_seen[i]).SerializeToString())
            if detected[i]:
                self._log(TOPIC_KEYPOINTS_2D, time_ns, points(frame=frame, keypoints=keypoints[i]).SerializeToString())
                self._log(TOPIC_ANNOTATIONS, time_ns, self._annotations(_stamp(time_ns), batch.keypoints2d[i]))
            stamp = _stamp(time_ns)
            self._log(TOPIC_CAMERA, time_ns, fox.CameraCalibration(
                timestamp=stamp, frame_id=CAMERA_FRAME, width=cam.width, height=cam.height,
                distortion_model="plumb_bob", D=[0.0] * 5, K=intrinsics, R=identity, P=projection,
            ))
            line = fox.LinePrimitive(
                type=fox.LinePrimitiveLineType.LineList, pose=origin, thickness=0.02,
                scale_invariant=False, color=colour, indices=self._edges,
                points=[fox.Point3(x=p[0], y=p[1], z=p[2]) for p in positions[i].tolist()],
            )
            entity = fox.SceneEntity(timestamp=stamp, frame_id=CAMERA_FRAME, id=self.info.subject_id, lines=[line])
            self._log(TOPIC_SCENE, time_ns, fox.SceneUpdate(entities=[entity]))
        if self._mesh is not None:
            self._write_meshes(batch)

    def _write_meshes(self, batch: FrameBatch) -> None:
        """One ``/scene/mesh`` update per frame: the frame's posed mesh as an embedded GLB.

        Posed MESH_FRAMES frames at a time: a whole batch's vertices (1,024 frames of anny's
        mesh are 200 MB) would make the stage's memory grow with the clip up to the batch size.
        """
        assert self._rig is not None and self._mesh is not None
        origin = fox.Pose(position=fox.Vector3(x=0.0, y=0.0, z=0.0), orientation=fox.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        unit = fox.Vector3(x=1.0, y=1.0, z=1.0)
        colour = fox.Color(r=0.80, g=0.82, b=0.86, a=1.0)
        frames = batch.frame.tolist()
        for start in range(0, len(frames), MESH_FRAMES):
            part = slice(start, start + MESH_FRAMES)
            vertices = posed_vertices(self._rig, batch.global_orient[part], batch.transl[part], batch.body_pose[part])  # (t, V, 3)
            for i, frame in enumerate(frames[part]):
                time_ns = frame_time_ns(frame, self.info.fps)
                model = fox.ModelPrimitive(
                    pose=origin, scale=unit, color=colour, override_color=False, media_type=MEDIA_TYPE,
                    data=self._mesh.encode(vertices[i]),
                )
                entity = fox.SceneEntity(timestamp=_stamp(time_ns), frame_id=CAMERA_FRAME, id=f"{self.info.subject_id}/mesh", models=[model])
                self._log(TOPIC_MESH, time_ns, fox.SceneUpdate(entities=[entity]))

    def _annotations(self, stamp: Any, keypoints: np.ndarray) -> Any:
        """The frame's 2D keypoints (K, 3: x px, y px, confidence) as Foxglove image annotations:
        the detected points, and the skeleton's edges between two detected points."""
        seen = np.isfinite(keypoints).all(axis=1) & (keypoints[:, 2] > 0)
        colour = fox.Color(r=0.95, g=0.55, b=0.15, a=1.0)
        dots = [fox.Point2(x=float(x), y=float(y)) for x, y in keypoints[seen, :2].tolist()]
        pairs = [(a, b) for a, b in zip(self._edges[0::2], self._edges[1::2]) if seen[a] and seen[b]]
        segments = [fox.Point2(x=float(keypoints[j, 0]), y=float(keypoints[j, 1])) for pair in pairs for j in pair]
        return fox.ImageAnnotations(points=[
            fox.PointsAnnotation(timestamp=stamp, type=fox.PointsAnnotationType.Points, points=dots,
                                 outline_color=colour, fill_color=colour, thickness=4.0),
            fox.PointsAnnotation(timestamp=stamp, type=fox.PointsAnnotationType.LineList, points=segments,
                                 outline_color=colour, thickness=2.0),
        ])

    def _finish(self) -> tuple[int, str]:
        assert self._writer is not None
        self._sequence.require_complete()
        self._writer.close()
        self._writer = None
        logger.debug("wrote %s: %s", self.path.name, self.counts)
        return self.tmp.stat().st_size, sha256_file(self.tmp)

    def _abort(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def camera_transform(info: SessionInfo) -> Any:
    """The ``/tf`` transform placing the camera: in ``world`` where the session has one, else in
    ``camera_upright`` (a viewing frame, not gravity-aligned)."""
    if info.world is not None:
        x, y, z, w = matrix_to_quat_xyzw(info.world.rotation).tolist()
        tx, ty, tz = info.world.translation.tolist()
        parent = WORLD_FRAME
    else:
        (x, y, z, w), (tx, ty, tz) = _CAMERA_IN_VIEW, (0.0, 0.0, 0.0)
        parent = VIEW_FRAME
    return fox.FrameTransform(
        timestamp=_stamp(0), parent_frame_id=parent, child_frame_id=CAMERA_FRAME,
        translation=fox.Vector3(x=tx, y=ty, z=tz), rotation=fox.Quaternion(x=x, y=y, z=z, w=w),
    )


@dataclass(frozen=True)
class RawMessage:
    """One message as stored: topic, schema name and descriptor set, times and payload."""

    topic: str
    schema_name: str
    schema_data: bytes  # serialized FileDescriptorSet
    log_time: int  # ns from the clip start
    publish_time: int  # ns from the clip start
    data: bytes


def _check_end_records(path: Path) -> None:
    """Check the records the mcap reader trusts blindly: the closing magic, the footer, its
    summary CRC, DataEnd.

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
        if handle.read(_MAGIC_LEN) != _MAGIC:
            raise VerificationError([f"{path}: no MCAP magic at the end of the file"])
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


_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length of the body
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OPCODE_SCHEMA = 0x03
_OPCODE_CHANNEL = 0x04
_OPCODE_MESSAGE = 0x05
_OPCODE_CHUNK = 0x06


def _records(buffer: memoryview, where: str) -> Iterator[tuple[int, memoryview]]:
    """``(opcode, body)`` of every record of a chunk's decompressed records, in order."""
    at, end = 0, len(buffer)
    while at < end:
        if end - at < _RECORD_HEAD.size:
            raise VerificationError([f"{where}: truncated record in a chunk"])
        opcode, length = _RECORD_HEAD.unpack_from(buffer, at)
        at += _RECORD_HEAD.size
        if length > end - at:
            raise VerificationError([f"{where}: a record runs past its chunk"])
        yield opcode, buffer[at:at + length]
        at += length


def _chunk_records(body: bytes, where: str) -> memoryview:
    """A Chunk record's records, decompressed and checked against its CRC."""
    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise VerificationError([f"{where}: chunk compression {chunk.compression!r} (the shards use zstd)"])
    if len(data) != chunk.uncompressed_size:
        raise VerificationError([f"{where}: chunk of {len(data)} bytes, its record says {chunk.uncompressed_size}"])
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise VerificationError([f"{where}: chunk CRC mismatch"])
    return memoryview(data)


def iter_mcap_messages(path: str | Path, topics: frozenset[str] | None = None) -> Iterator[RawMessage]:
    """Every message (of ``topics``, default all) of an MCAP file in file order, with every CRC
    the file carries checked: the other topics' messages are checked as bytes, not copied out.

    The footer, DataEnd and summary CRC are checked first; then the data section is read record
    by record, its CRC computed as it goes and compared with DataEnd's, and each chunk's CRC
    checked when it is decompressed. Raises :class:`VerificationError` naming the file if any
    check fails, a record is damaged, or a channel is not protobuf.

    The records are split here rather than by the ``mcap`` library's readers, which parse every
    field of every record in Python (message indexes included): they took 0.5 s of a
    13,500-frame shard's 0.9 s (and ``read_session_mcap`` 47 s at 135,000 frames). Schema,
    Channel and Chunk records are still read with the library's record classes; a shard's
    messages are the same either way (tests compare the two).
    """
    path = Path(path)
    _check_end_records(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}

    def parse(opcode: int, body: memoryview) -> RawMessage | None:
        if opcode == _OPCODE_MESSAGE:
            if len(body) < _MESSAGE_HEAD.size:
                raise VerificationError([f"{path}: truncated message record"])
            channel_id, _sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
            channel = channels.get(channel_id)
            if channel is None:
                raise VerificationError([f"{path}: message on channel {channel_id}, which no Channel record declares"])
            if topics is not None and channel.topic not in topics:
                return None
            schema = schemas.get(channel.schema_id)
            if schema is None or schema.encoding != ENCODING or channel.message_encoding != ENCODING:
                raise VerificationError([f"{path}: channel {channel.topic} is not {ENCODING}"])
            return RawMessage(
                topic=channel.topic, schema_name=schema.name, schema_data=schema.data,
                log_time=log_time, publish_time=publish_time, data=bytes(body[_MESSAGE_HEAD.size:]),
            )
        if opcode == _OPCODE_SCHEMA:
            schema = Schema.read(ReadDataStream(io.BytesIO(body)))
            schemas[schema.id] = schema
        elif opcode == _OPCODE_CHANNEL:
            channel = Channel.read(ReadDataStream(io.BytesIO(body)))
            channels[channel.id] = channel
        return None

    try:
        size = path.stat().st_size
        with open(path, "rb") as handle:
            magic = handle.read(_MAGIC_LEN)
            if magic != _MAGIC:
                raise VerificationError([f"{path}: not an MCAP file (no magic)"])
            crc = zlib.crc32(magic)
            while True:
                head = handle.read(_RECORD_HEAD.size)
                if len(head) < _RECORD_HEAD.size:
                    raise VerificationError([f"{path}: the data section ends without a DataEnd record"])
                opcode, length = _RECORD_HEAD.unpack(head)
                # A damaged length can claim exabytes: never ask for more than the file holds.
                if length > size - handle.tell():
                    raise VerificationError([f"{path}: a record of {length} bytes runs past the end of the file"])
                body = handle.read(length)
                if opcode == _OPCODE_DATA_END:
                    (data_section_crc,) = struct.unpack_from("<I", body)
                    if data_section_crc != 0 and data_section_crc != crc:
                        raise VerificationError([f"{path}: data section CRC mismatch"])
                    return
                crc = zlib.crc32(body, zlib.crc32(head, crc))
                if opcode == _OPCODE_CHUNK:
                    for inner, record in _records(_chunk_records(body, str(path)), str(path)):
                        message = parse(inner, record)
                        if message is not None:
                            yield message
                else:
                    message = parse(opcode, memoryview(body))
                    if message is not None:
                        yield message
    except _DECODE_ERRORS as exc:
        raise VerificationError([f"{path}: damaged MCAP ({type(exc).__name__}: {exc})"]) from exc


@functools.lru_cache(maxsize=16)
def _classes_of(schema_data: bytes) -> dict[str, type]:
    return message_classes(schema_data)


def iter_decoded(path: str | Path, topics: frozenset[str] | None = None) -> Iterator[tuple[RawMessage, Any]]:
    """``(raw, message)`` for every message (of ``topics``, default all), decoded with the schema
    embedded in the file. Every chunk is read and CRC-checked either way."""
    path = Path(path)
    for raw in iter_mcap_messages(path, topics):
        try:
            cls = _classes_of(raw.schema_data).get(raw.schema_name)
            if cls is None:
                raise VerificationError([f"{path}: schema {raw.schema_name} not in its descriptor set"])
            yield raw, cls.FromString(raw.data)
        except (DecodeError, TypeError, KeyError) as exc:
            raise VerificationError(
                [f"{path}: {raw.topic} message at {raw.log_time} ns does not decode ({exc})"]
            ) from exc


def read_subject_message(path: str | Path) -> Any:
    """The ``/subject`` message of a shard, which comes first (its chunk's CRC checked)."""
    path = Path(path)
    for raw, message in iter_decoded(path):
        if raw.topic != TOPIC_SUBJECT or raw.schema_name != SUBJECT:
            break
        return message
    raise VerificationError([f"{path}: the first message is not a {TOPIC_SUBJECT} message"])



@dataclass
class SessionArrays:
    """A session read back from its MCAP shard (T frames): the stored values as numpy arrays.

    ``keypoints2d`` is NaN where the subject was not detected (``has_keypoints`` False).
    """

    subject: Any  # the anonymizer.Subject message
    frame: np.ndarray  # (T,) int64
    global_orient: np.ndarray  # (T, 3) float32
    transl: np.ndarray  # (T, 3) float32
    body_pose: np.ndarray  # (T, NB, 3) float32
    reprojection_error_px: np.ndarray  # (T,) float32
    observed: np.ndarray  # (T,) bool
    joints3d: np.ndarray  # (T, K, 3) float32
    joints_observed: np.ndarray  # (T, K) bool, the fit used a detection of the keypoint
    keypoints2d: np.ndarray  # (T, K, 3) float32
    has_keypoints: np.ndarray  # (T,) bool
    camera_k: np.ndarray  # (T, 9) float64, row-major intrinsics per frame
    world_from_camera: np.ndarray | None = None  # (4, 4) from /tf; None: no world frame


# What read_session_mcap decodes: the Foxglove scene and annotations repeat the arrays for viewing.
_ARRAY_TOPICS = frozenset({TOPIC_SUBJECT, TOPIC_BODY_PARAMS, TOPIC_JOINTS_3D, TOPIC_KEYPOINTS_2D, TOPIC_CAMERA, TOPIC_TF})


def read_session_mcap(path: str | Path, *, decode_viewing_topics: bool = False) -> SessionArrays:
    """Read a shard written by :class:`SessionMcapWriter` into arrays, every CRC checked.

    Only the topics the arrays come from are decoded; ``decode_viewing_topics`` decodes the
    skeleton scene and the image annotations too (verification does), though nothing is read
    from them. The mesh is never decoded: it is most of the file's bytes and none of the arrays.
    Raises :class:`VerificationError` naming the file on damage, on an ``anonymizer`` schema this
    code does not read, or on messages that do not fit the session (wrong sizes, frames or
    times).
    """
    path = Path(path)
    problems = check_shard_schemas(path)
    if problems:
        raise VerificationError(problems)
    subject = None
    bodies: list[Any] = []
    joints: dict[int, list[float]] = {}
    joints_seen: dict[int, list[bool]] = {}
    points: dict[int, list[float]] = {}
    cameras: dict[int, list[float]] = {}
    world_from_camera = None
    decoded = frozenset(TOPIC_SCHEMAS) - {TOPIC_MESH} if decode_viewing_topics else _ARRAY_TOPICS
    for raw, message in iter_decoded(path, decoded):
        if raw.topic == TOPIC_SUBJECT:
            subject = message
        elif raw.topic == TOPIC_BODY_PARAMS:
            if subject is None or raw.log_time != frame_time_ns(message.frame, subject.fps):
                raise VerificationError([f"{path}: body frame {message.frame} logged at {raw.log_time} ns"])
            bodies.append(message)
        elif raw.topic == TOPIC_JOINTS_3D:
            joints[message.frame] = message.positions
            joints_seen[message.frame] = message.observed
        elif raw.topic == TOPIC_KEYPOINTS_2D:
            points[message.frame] = message.keypoints
        elif raw.topic == TOPIC_CAMERA:
            cameras[_frame_of(raw, subject, path)] = message.K
        elif raw.topic == TOPIC_TF:
            for transform in message.transforms:
                if transform.parent_frame_id == WORLD_FRAME and transform.child_frame_id == CAMERA_FRAME:
                    world_from_camera = _transform_matrix(transform)
    if subject is None:
        raise VerificationError([f"{path}: no {TOPIC_SUBJECT} message"])
    n, nb, k = len(bodies), len(subject.pose_bones), len(subject.keypoint_names)
    frames = np.array([b.frame for b in bodies], dtype=np.int64)
    expected = np.arange(subject.first_frame, subject.first_frame + subject.n_frames)
    if not np.array_equal(frames, expected):
        raise VerificationError([f"{path}: body frames are not {subject.first_frame}..+{subject.n_frames}"])
    try:
        arrays = SessionArrays(
            subject=subject,
            frame=frames,
            global_orient=_stacked([b.global_orient for b in bodies], 3, np.float32),
            transl=_stacked([b.transl for b in bodies], 3, np.float32),
            body_pose=_stacked([b.body_pose for b in bodies], nb * 3, np.float32).reshape(n, nb, 3),
            reprojection_error_px=np.fromiter((b.reprojection_error_px for b in bodies), np.float32, count=n),
            observed=np.fromiter((b.observed for b in bodies), bool, count=n),
            joints3d=_stacked([joints[f] for f in frames.tolist()], k * 3, np.float32).reshape(n, k, 3),
            joints_observed=_stacked([joints_seen[f] for f in frames.tolist()], k, bool),
            keypoints2d=np.full((n, k, 3), np.nan, dtype=np.float32),
            has_keypoints=np.isin(frames, list(points)),
            camera_k=_stacked([cameras[f] for f in frames.tolist()], 9, np.float64),
            world_from_camera=world_from_camera,
        )
    except (KeyError, ValueError) as exc:
        raise VerificationError([f"{path}: messages do not fit the session ({type(exc).__name__}: {exc})"]) from exc
    if points:
        rows = np.searchsorted(frames, sorted(points))
        try:
            arrays.keypoints2d[rows] = _stacked([points[f] for f in sorted(points)], k * 3, np.float32).reshape(-1, k, 3)
        except ValueError as exc:
            raise VerificationError([f"{path}: messages do not fit the session ({type(exc).__name__}: {exc})"]) from exc
    return arrays


def _stacked(rows: list[Any], width: int, dtype: type) -> np.ndarray:
    """(len(rows), width) array of repeated protobuf fields of ``width`` values each.

    ``np.fromiter`` over the values is about 3 times faster than ``np.array`` walking each field
    as a sequence; a row of another length raises ``ValueError``, as a ragged ``np.array`` does.
    """
    if any(len(row) != width for row in rows):
        raise ValueError(f"a row does not have {width} values")
    return np.fromiter(itertools.chain.from_iterable(rows), dtype, count=len(rows) * width).reshape(len(rows), width)


def _transform_matrix(transform: Any) -> np.ndarray:
    """(4, 4) parent-from-child matrix of a decoded ``foxglove.FrameTransform``."""
    from scipy.spatial.transform import Rotation

    q, t = transform.rotation, transform.translation
    out = np.eye(4)
    out[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    out[:3, 3] = (t.x, t.y, t.z)
    return out


def _frame_of(raw: RawMessage, subject: Any, path: Path) -> int:
    """The clip frame a foxglove message's log time is at."""
    if subject is None:
        raise VerificationError([f"{path}: {raw.topic} message before the {TOPIC_SUBJECT} message"])
    return round(raw.log_time * subject.fps / 1e9)


def check_shard_schemas(path: str | Path) -> list[str]:
    """Problems with the schemas and topics an MCAP shard declares (summary read, CRC checked).

    Every ``anonymizer.*`` schema must be this code's descriptor set at the version the file's
    metadata names; every topic must carry its schema.
    """
    path = Path(path)
    _check_end_records(path)
    problems = []
    try:
        with open(path, "rb") as handle:
            reader = SeekingReader(handle, validate_crcs=True)
            summary = reader.get_summary()
            metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    except _DECODE_ERRORS as exc:
        return [f"{path}: damaged MCAP ({type(exc).__name__}: {exc})"]
    if summary is None:
        return [f"{path}: no summary section"]
    version = metadata.get(METADATA_NAME, {}).get("shard_schema_version")
    if version != SHARD_SCHEMA_VERSION:
        problems.append(f"{path}: shard schema version {version!r}, this code reads {SHARD_SCHEMA_VERSION}")
    ours = shard_descriptor_set()
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        expected = TOPIC_SCHEMAS.get(channel.topic)
        if schema is None or expected is None or schema.name != expected:
            problems.append(f"{path}: unexpected topic {channel.topic} ({schema.name if schema else None})")
            continue
        if schema.name.startswith("anonymizer.") and _descriptor_differs(schema.data, ours):
            problems.append(f"{path}: {schema.name} schema differs from version {SHARD_SCHEMA_VERSION}")
    missing = set(TOPIC_SCHEMAS) - OPTIONAL_TOPICS - {c.topic for c in summary.channels.values()}
    problems.extend(f"{path}: no {topic} channel" for topic in sorted(missing))
    return problems


def _descriptor_differs(embedded: bytes, ours: bytes) -> bool:
    from google.protobuf import descriptor_pb2

    try:
        return descriptor_pb2.FileDescriptorSet.FromString(embedded) != descriptor_pb2.FileDescriptorSet.FromString(ours)
    except DecodeError:
        return True


def verify_session_mcap(path: str | Path) -> list[str]:
    """Every problem with a shard: CRCs, schemas, and each message against the session."""
    path = Path(path)
    try:
        arrays = read_session_mcap(path, decode_viewing_topics=True)
    except VerificationError as exc:
        return list(exc.problems)
    problems = []
    finite = {
        "global_orient": arrays.global_orient, "transl": arrays.transl, "body_pose": arrays.body_pose,
        "joints3d": arrays.joints3d, "reprojection_error_px": arrays.reprojection_error_px,
        "keypoints2d": arrays.keypoints2d[arrays.has_keypoints],
    }
    problems.extend(f"{path}: non-finite {name}" for name, value in finite.items() if not np.isfinite(value).all())
    return problems
