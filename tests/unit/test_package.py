"""Package: MCAP shards (protobuf, Foxglove scene, CRC-checked reads) and their golden files.

Golden files live in ``tests/golden/``. After an intended change to a shard message (which must
come with a new ``SHARD_SCHEMA_VERSION``) or to the frame table (``PARQUET_SCHEMA_VERSION``),
regenerate them with

    ANONYMIZER_UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/unit/test_package.py -k golden

and review the diff before committing it.
"""

from __future__ import annotations

import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, text_format
from mcap.reader import make_reader

from anonymizer.core.errors import StageError, VerificationError
from anonymizer.package.mcap_shard import (
    TOPIC_BODY_PARAMS,
    TOPIC_CAMERA,
    TOPIC_JOINTS_3D,
    TOPIC_KEYPOINTS_2D,
    TOPIC_MESH,
    TOPIC_SCENE,
    TOPIC_SCHEMAS,
    TOPIC_SUBJECT,
    TOPIC_TF,
    SessionMcapWriter,
    frame_time_ns,
    iter_decoded,
    read_session_mcap,
    verify_session_mcap,
)
from anonymizer.package.messages import (
    BODY_PARAMS,
    SHARD_SCHEMA_VERSION,
    message_classes,
    shard_descriptor_set,
    shard_file_descriptor,
)
from anonymizer.package.parquet_shard import PARQUET_SCHEMA_VERSION, TableLayout, frame_schema
from anonymizer.package.session import FrameBatch
from anonymizer.demo.sessions import synthetic_batches, synthetic_session

GOLDEN = Path(__file__).resolve().parents[1] / "golden"
UPDATE_GOLDEN = os.environ.get("ANONYMIZER_UPDATE_GOLDEN") == "1"
N_FRAMES = 12
FIRST_FRAME = 3
FPS = 30.0


@pytest.fixture
def info():
    return synthetic_session(N_FRAMES, first_frame=FIRST_FRAME, fps=FPS)


def _write(path: Path, info, batch_size: int = 5) -> SessionMcapWriter:
    with SessionMcapWriter(path, info) as writer:
        for batch in synthetic_batches(info, batch_size=batch_size):
            writer.write(batch)
    return writer


def _expected(info) -> dict[str, np.ndarray]:
    batches = list(synthetic_batches(info, batch_size=1000))
    return {name: np.concatenate([getattr(b, name) for b in batches]) for name in FrameBatch.__dataclass_fields__}


def _plain_read(path: Path) -> list[tuple[str, int, bytes]]:
    """What a plain mcap reader (CRC checks off, its default) hands back."""
    with open(path, "rb") as handle:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(handle).iter_messages()]


def _chunk_data_span(data: bytes) -> tuple[int, int, int]:
    """(offset of the chunk's uncompressed_crc field, start, end) of the first chunk's data."""
    at = 8  # after the magic
    while data[at] != 0x06:  # walk the records up to the first Chunk
        (length,) = struct.unpack_from("<Q", data, at + 1)
        at += 1 + 8 + length
    crc_at = at + 1 + 8 + 8 + 8 + 8
    (name_len,) = struct.unpack_from("<I", data, crc_at + 4)
    assert data[crc_at + 8: crc_at + 8 + name_len] == b"zstd"
    (data_len,) = struct.unpack_from("<Q", data, crc_at + 8 + name_len)
    start = crc_at + 8 + name_len + 8
    return crc_at, start, start + data_len


def test_mcap_round_trip(tmp_path, info):
    path = tmp_path / "session.mcap"
    writer = _write(path, info)

    assert writer.counts[TOPIC_BODY_PARAMS] == writer.counts[TOPIC_JOINTS_3D] == N_FRAMES
    assert writer.counts[TOPIC_CAMERA] == writer.counts[TOPIC_SCENE] == N_FRAMES
    assert writer.counts[TOPIC_SUBJECT] == writer.counts[TOPIC_TF] == 1
    expected = _expected(info)
    assert writer.counts[TOPIC_KEYPOINTS_2D] == int(expected["has_keypoints"].sum()) < N_FRAMES
    assert writer.entry.size == path.stat().st_size
    arrays = read_session_mcap(path)
    assert arrays.subject.subject_id == info.subject_id and list(arrays.subject.pose_bones) == list(info.pose_bones)
    assert arrays.subject.fps == FPS and arrays.subject.first_frame == FIRST_FRAME
    np.testing.assert_array_equal(arrays.frame, expected["frame"])
    for name in ("global_orient", "transl", "body_pose", "joints3d", "reprojection_error_px"):
        np.testing.assert_array_equal(getattr(arrays, name), expected[name].astype(np.float32), err_msg=name)
    np.testing.assert_array_equal(arrays.observed, expected["observed"])
    np.testing.assert_array_equal(arrays.joints_observed, expected["joints_observed"])
    assert not expected["joints_observed"][:, 13:].all()  # the legs left the view in some frames
    np.testing.assert_array_equal(arrays.has_keypoints, expected["has_keypoints"])
    np.testing.assert_array_equal(arrays.keypoints2d, expected["keypoints2d"].astype(np.float32))  # NaN where absent
    assert arrays.camera_k[0].tolist() == [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0]
    assert verify_session_mcap(path) == []
    assert not list(tmp_path.glob("*.incomplete"))


def test_mcap_times_are_relative_to_the_clip_start(tmp_path, info):
    path = tmp_path / "session.mcap"
    _write(path, info)
    rows = [(raw, message) for raw, message in iter_decoded(path)]
    assert rows[0][0].topic == TOPIC_SUBJECT and rows[0][0].log_time == 0
    for raw, message in rows:
        assert raw.log_time == raw.publish_time
        if raw.topic in (TOPIC_BODY_PARAMS, TOPIC_JOINTS_3D, TOPIC_KEYPOINTS_2D):
            assert raw.log_time == frame_time_ns(message.frame, FPS)
        if raw.topic == TOPIC_SCENE:
            stamp = message.entities[0].timestamp
            assert stamp.seconds * 10**9 + stamp.nanos == raw.log_time
    assert [r.log_time for r, _ in rows] == sorted(r.log_time for r, _ in rows)
    assert frame_time_ns(7, 10.0) == 700_000_000


def test_mcap_is_protobuf_with_embedded_schemas_and_zstd_chunks(tmp_path, info):
    path = tmp_path / "session.mcap"
    _write(path, info)
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}

    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(TOPIC_SCHEMAS) - {TOPIC_MESH}  # written without a rig: no mesh
    for topic, channel in channels.items():
        schema = summary.schemas[channel.schema_id]
        assert (channel.message_encoding, schema.encoding, schema.name) == ("protobuf", "protobuf", TOPIC_SCHEMAS[topic])
        # The embedded descriptor set alone decodes the messages: no code of ours needed.
        assert schema.name in message_classes(schema.data)
    assert metadata["anonymizer"]["shard_schema_version"] == SHARD_SCHEMA_VERSION
    ours = summary.schemas[channels[TOPIC_BODY_PARAMS].schema_id]
    assert descriptor_pb2.FileDescriptorSet.FromString(ours.data) == descriptor_pb2.FileDescriptorSet.FromString(shard_descriptor_set())


def test_mcap_scene_draws_the_skeleton_in_the_camera_frame(tmp_path, info):
    path = tmp_path / "session.mcap"
    _write(path, info)
    expected = _expected(info)
    scenes = [m for raw, m in iter_decoded(path) if raw.topic == TOPIC_SCENE]
    line = scenes[4].entities[0].lines[0]
    assert scenes[4].entities[0].frame_id == "camera"
    points = np.array([[p.x, p.y, p.z] for p in line.points])
    np.testing.assert_allclose(points, expected["joints3d"][4].astype(np.float32), atol=1e-6)
    assert len(line.indices) % 2 == 0 and max(line.indices) < len(info.keypoint_names)


def test_mcap_annotates_the_2d_keypoints_for_foxglove_image_panels(tmp_path, info):
    from anonymizer.package.mcap_shard import TOPIC_ANNOTATIONS, skeleton_edges

    path = tmp_path / "session.mcap"
    _write(path, info)
    expected = _expected(info)
    decoded = [(raw, m) for raw, m in iter_decoded(path) if raw.topic == TOPIC_ANNOTATIONS]
    assert {raw.schema_name for raw, _ in decoded} == {"foxglove.ImageAnnotations"}
    assert len(decoded) == int(expected["has_keypoints"].sum())  # one per frame with a detection
    raw, message = decoded[3]
    frame = int(np.flatnonzero(expected["has_keypoints"])[3])
    dots, lines = message.points
    keypoints = expected["keypoints2d"][frame]
    np.testing.assert_allclose([[p.x, p.y] for p in dots.points], keypoints[:, :2], atol=1e-3)
    edges = skeleton_edges(info.keypoint_names)
    assert len(lines.points) == len(edges)
    names = list(info.keypoint_names)
    pairs = {(names[a], names[b]) for a, b in zip(edges[0::2], edges[1::2])}
    assert {("left_ear", "left_shoulder"), ("right_ear", "right_shoulder")} <= pairs  # the face is joined to the body


def test_mcap_is_deterministic(tmp_path, info):
    _write(tmp_path / "a.mcap", info, batch_size=5)
    _write(tmp_path / "b.mcap", info, batch_size=7)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_mcap_silent_corruption_is_caught_because_crcs_are_on(tmp_path, info):
    """Find a flipped bit in the compressed chunk that a CRC-off reader parses without a word,
    into different messages, and show that our reader refuses the file."""
    path = tmp_path / "session.mcap"
    _write(path, info)
    original = path.read_bytes()
    expected = _plain_read(path)
    _, start, end = _chunk_data_span(original)

    corrupt = tmp_path / "corrupt.mcap"
    for position in range(start, end):
        damaged = bytearray(original)
        damaged[position] ^= 0x01
        corrupt.write_bytes(damaged)
        try:
            if _plain_read(corrupt) != expected:
                break
        except Exception:  # noqa: BLE001 - damage the plain reader does notice; keep looking
            continue
    else:
        pytest.fail("no silently corrupting bit flip found in the chunk")

    with pytest.raises(VerificationError, match=re.escape(str(corrupt))) as caught:
        read_session_mcap(corrupt)
    assert "CRC" in str(caught.value)


def test_mcap_reader_checks_the_chunk_crc(tmp_path, info):
    """A wrong chunk CRC over intact data: invisible with CRCs off, refused by our reader."""
    path = tmp_path / "session.mcap"
    _write(path, info)
    expected = _plain_read(path)
    damaged = bytearray(path.read_bytes())
    crc_at, _, _ = _chunk_data_span(bytes(damaged))
    damaged[crc_at] ^= 0xFF
    path.write_bytes(damaged)

    assert _plain_read(path) == expected
    with pytest.raises(VerificationError, match="CRC"):
        read_session_mcap(path)


def test_mcap_every_flipped_byte_is_detected(tmp_path, info):
    path = tmp_path / "session.mcap"
    _write(path, info)
    original = path.read_bytes()
    missed = []
    for position in range(0, len(original), max(1, len(original) // 400)):
        damaged = bytearray(original)
        damaged[position] ^= 0xFF
        path.write_bytes(damaged)
        if not verify_session_mcap(path):
            missed.append(position)
    assert missed == []


def test_our_record_split_reads_what_the_mcap_library_reads(tmp_path, info):
    """iter_mcap_messages splits records itself (the library's readers parse every field in
    Python): the same messages, in the same order, as the library's reader with its CRC checks on."""
    from mcap.reader import NonSeekingReader

    from anonymizer.package.mcap_shard import iter_mcap_messages

    path = tmp_path / "session.mcap"
    _write(path, info)
    with open(path, "rb") as handle:
        library = [
            (c.topic, s.name, s.data, m.log_time, m.publish_time, m.data)
            for s, c, m in NonSeekingReader(handle, validate_crcs=True).iter_messages(log_time_order=False)
        ]
    ours = [(r.topic, r.schema_name, r.schema_data, r.log_time, r.publish_time, r.data) for r in iter_mcap_messages(path)]
    assert ours == library and len(ours) > 5 * N_FRAMES


def test_a_record_length_past_the_file_is_damage_not_a_huge_read(tmp_path, info):
    path = tmp_path / "session.mcap"
    _write(path, info)
    damaged = bytearray(path.read_bytes())
    # The first record after the magic is the Header: claim 2**62 bytes for it.
    struct.pack_into("<Q", damaged, 8 + 1, 1 << 62)
    path.write_bytes(damaged)
    with pytest.raises(VerificationError, match="runs past the end of the file"):
        read_session_mcap(path)


def test_mcap_writer_refuses_bad_streams(tmp_path, info):
    batches = list(synthetic_batches(info, batch_size=5))
    with pytest.raises(StageError, match="starts at frame"):
        with SessionMcapWriter(tmp_path / "gap.mcap", info) as writer:
            writer.write(batches[0])
            writer.write(batches[2])
    with pytest.raises(StageError, match="frames written"):
        with SessionMcapWriter(tmp_path / "short.mcap", info) as writer:
            writer.write(batches[0])
    bad = batches[0]
    broken = FrameBatch(**{**{k: getattr(bad, k) for k in FrameBatch.__dataclass_fields__}, "transl": bad.transl * np.nan})
    with pytest.raises(StageError, match="non-finite"):
        with SessionMcapWriter(tmp_path / "nan.mcap", info) as writer:
            writer.write(broken)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --- golden files ---------------------------------------------------------------------------


def _golden_text(name: str, text: str) -> str:
    golden = GOLDEN / name
    if UPDATE_GOLDEN:
        golden.parent.mkdir(exist_ok=True)
        golden.write_text(text)
    return golden.read_text()


def test_golden_shard_descriptor():
    text = text_format.MessageToString(shard_file_descriptor())
    assert text == _golden_text(f"anonymizer.shard-{SHARD_SCHEMA_VERSION}.descriptor.txt", text), (
        "the shard messages changed: bump SHARD_SCHEMA_VERSION and regenerate the golden files"
    )


def test_golden_frame_table_schema():
    from anonymizer.body.anny_model import POSE_BONES
    from anonymizer.core.records import KEYPOINT_NAMES
    from anonymizer.demo.sessions import DEFAULT_PHENOTYPE

    text = frame_schema(TableLayout(POSE_BONES, KEYPOINT_NAMES, tuple(DEFAULT_PHENOTYPE))).to_string(show_field_metadata=True) + "\n"
    assert text == _golden_text(f"frame-table-{PARQUET_SCHEMA_VERSION}.schema.txt", text), (
        "the frame table changed: bump PARQUET_SCHEMA_VERSION and regenerate the golden files"
    )


def test_golden_mcap_shard_still_reads(tmp_path, info):
    """A shard written by an earlier build of this version still reads to the same values."""
    golden = GOLDEN / f"session-shard-{SHARD_SCHEMA_VERSION}.mcap"
    if UPDATE_GOLDEN:
        _write(golden, info)
    arrays = read_session_mcap(golden)
    expected = _expected(info)
    np.testing.assert_array_equal(arrays.frame, expected["frame"])
    np.testing.assert_array_equal(arrays.body_pose, expected["body_pose"].astype(np.float32))
    np.testing.assert_array_equal(arrays.joints3d, expected["joints3d"].astype(np.float32))
    decoded = [m for raw, m in iter_decoded(golden) if raw.schema_name == BODY_PARAMS]
    assert len(decoded) == N_FRAMES
