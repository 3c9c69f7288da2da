"""Package stage: MCAP and USD shards, the release manifest and its verification.

Golden files live in ``tests/golden/``. After an intended change to a message model (which must
come with a new SCHEMA_VERSION), regenerate them with

    ANONYMIZER_UPDATE_GOLDEN=1 .venv/bin/python -m pytest tests/unit/test_package.py -k golden

and review the diff before committing it.
"""

from __future__ import annotations

import io
import json
import os
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from pxr import Usd, UsdGeom

from anonymizer.core.errors import StageError, VerificationError
from anonymizer.core.hashing import canonical_json
from anonymizer.core.records import KEYPOINT_NAMES, ClipInfo, FitFrame, FitTrack, Person2D
from anonymizer.package.mcap_shard import (
    TOPIC_BODY_PARAMS,
    TOPIC_KEYPOINTS_2D,
    read_subject_mcap,
    write_subject_mcap,
)
from anonymizer.package.messages import (
    MESSAGE_MODELS,
    BodyParamsMessage,
    Keypoints2DMessage,
    message_json_schema,
)
from anonymizer.package.release import ReleaseManifest, verify_release, write_release_manifest
from anonymizer.package.usd_shard import validate_usd, write_subject_usd

GOLDEN = Path(__file__).resolve().parents[1] / "golden"
UPDATE_GOLDEN = os.environ.get("ANONYMIZER_UPDATE_GOLDEN") == "1"
N_FRAMES = 5
FPS = 30.0


# --- synthetic data -------------------------------------------------------------------------


@pytest.fixture
def clip() -> ClipInfo:
    return ClipInfo(
        clip_id="c0123456789abcd", kind="video", fps=FPS, width=640, height=480,
        n_frames=N_FRAMES, duration_s=N_FRAMES / FPS,
    )


@pytest.fixture
def track() -> FitTrack:
    return FitTrack(
        track_id=1, subject_id="s0123456789abcd", body_model="anny-0.6.2",
        pose_bones=["spine", "neck"], phenotype={"age": 0.25, "weight": 0.5}, age_years=6.0,
        height_m=1.15, first_frame=0, last_frame=N_FRAMES - 1, n_frames=N_FRAMES,
        mean_reprojection_error_px=2.0,
    )


def _fit_frames() -> list[FitFrame]:
    rng = np.random.default_rng(0)
    return [
        FitFrame(
            track_id=1, frame=f, global_orient=tuple(rng.normal(size=3).tolist()),
            transl=(0.1, -0.2, 3.0 + f / 10), body_pose=rng.normal(size=6).tolist(),
            joints3d=[tuple(p) for p in rng.normal(size=(4, 3)).tolist()],
            reprojection_error_px=1.5 + f, observed=f != 2,
        )
        for f in range(N_FRAMES)
    ]


def _keypoints() -> list[tuple[int, Person2D]]:
    rng = np.random.default_rng(1)
    return [
        (f, Person2D(
            box=(10.0, 20.0, 110.0, 220.0), score=0.9,
            keypoints=[tuple(p) for p in (rng.uniform(size=(len(KEYPOINT_NAMES), 3)) * [640, 480, 1]).tolist()],
        ))
        for f in range(N_FRAMES)
    ]


def _write_shard(path: Path, clip: ClipInfo, track: FitTrack) -> dict:
    # Generators, so the writer sees streams, not lists.
    return write_subject_mcap(path, clip, track, (f for f in _fit_frames()), (k for k in _keypoints()))


def _expected_messages(clip: ClipInfo, track: FitTrack) -> list[tuple[str, object]]:
    expected = []
    for fit, (frame, person) in zip(_fit_frames(), _keypoints()):
        expected.append((TOPIC_BODY_PARAMS, BodyParamsMessage(
            clip_id=clip.clip_id, subject_id=track.subject_id, frame=fit.frame,
            time_s=fit.frame / clip.fps, body_model=track.body_model,
            pose_bones=track.pose_bones, phenotype=track.phenotype,
            global_orient=fit.global_orient, transl=fit.transl, body_pose=fit.body_pose,
            joints3d=fit.joints3d, reprojection_error_px=fit.reprojection_error_px,
            observed=fit.observed,
        )))
        expected.append((TOPIC_KEYPOINTS_2D, Keypoints2DMessage(
            clip_id=clip.clip_id, subject_id=track.subject_id, frame=frame,
            time_s=frame / clip.fps, keypoint_names=list(KEYPOINT_NAMES),
            keypoints=person.keypoints, image_width=clip.width, image_height=clip.height,
        )))
    return expected


def _mesh() -> tuple[np.ndarray, list[np.ndarray]]:
    """A tetrahedron 3 m in front of the camera, moving 1 cm right per frame (OpenCV frame)."""
    faces = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    rest = np.array([[0.0, 0.0, 3.0], [0.2, 0.0, 3.0], [0.0, 0.3, 3.0], [0.0, 0.0, 3.4]])
    return faces, [rest + [0.01 * f, 0.0, 0.0] for f in range(N_FRAMES)]


def _read_without_crcs(path: Path) -> list[tuple[str, object]]:
    """What a plain mcap reader (CRC checks off, its default) would hand back, parsed."""
    models = {TOPIC_BODY_PARAMS: BodyParamsMessage, TOPIC_KEYPOINTS_2D: Keypoints2DMessage}
    with open(path, "rb") as handle:
        return [
            (channel.topic, models[channel.topic].model_validate_json(message.data))
            for _, channel, message in make_reader(handle).iter_messages()
        ]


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


# --- MCAP -----------------------------------------------------------------------------------


def test_mcap_round_trip(tmp_path, clip, track):
    path = tmp_path / "subject.mcap"
    summary = _write_shard(path, clip, track)

    assert summary["messages"] == {TOPIC_BODY_PARAMS: N_FRAMES, TOPIC_KEYPOINTS_2D: N_FRAMES}
    assert summary["bytes"] == path.stat().st_size
    assert list(read_subject_mcap(path)) == _expected_messages(clip, track)
    assert not list(tmp_path.glob("*.incomplete"))


def test_mcap_times_are_relative_to_the_clip_start(tmp_path, clip, track):
    path = tmp_path / "subject.mcap"
    _write_shard(path, clip, track)
    with open(path, "rb") as handle:
        reader = make_reader(handle)
        rows = [(c.topic, m.log_time, m.publish_time, json.loads(m.data)) for _, c, m in reader.iter_messages()]
        statistics = reader.get_summary().statistics

    assert rows[0][1] == 0 and statistics.message_start_time == 0
    assert statistics.message_end_time == round((N_FRAMES - 1) / FPS * 1e9)
    for _, log_time, publish_time, message in rows:
        assert log_time == publish_time == round(message["frame"] / FPS * 1e9)
        assert message["time_s"] == message["frame"] / FPS
    assert [r[1] for r in rows] == sorted(r[1] for r in rows)


def test_mcap_uses_zstd_chunks_and_embeds_json_schemas(tmp_path, clip, track):
    path = tmp_path / "subject.mcap"
    _write_shard(path, clip, track)
    with open(path, "rb") as handle:
        summary = make_reader(handle).get_summary()

    assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
    schemas = {s.name: s for s in summary.schemas.values()}
    for model in MESSAGE_MODELS:
        assert schemas[model.SCHEMA_NAME].encoding == "jsonschema"
        assert json.loads(schemas[model.SCHEMA_NAME].data) == message_json_schema(model)
    assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
        TOPIC_BODY_PARAMS: "json", TOPIC_KEYPOINTS_2D: "json",
    }


def test_mcap_is_deterministic(tmp_path, clip, track):
    _write_shard(tmp_path / "a.mcap", clip, track)
    _write_shard(tmp_path / "b.mcap", clip, track)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_mcap_silent_corruption_is_caught_because_crcs_are_on(tmp_path, clip, track):
    """Find a flipped bit in the compressed chunk that a CRC-off reader parses without a word,
    into different messages, and show that our reader refuses the file."""
    path = tmp_path / "subject.mcap"
    _write_shard(path, clip, track)
    original = path.read_bytes()
    expected = _expected_messages(clip, track)
    _, start, end = _chunk_data_span(original)

    corrupt = tmp_path / "corrupt.mcap"
    for position in range(start, end):
        damaged = bytearray(original)
        damaged[position] ^= 0x01
        corrupt.write_bytes(damaged)
        try:
            if _read_without_crcs(corrupt) != expected:
                break
        except Exception:  # noqa: BLE001 - damage the plain reader does notice; keep looking
            continue
    else:
        pytest.fail("no silently corrupting bit flip found in the chunk")

    with pytest.raises(VerificationError, match=re.escape(str(corrupt))) as caught:
        list(read_subject_mcap(corrupt))
    assert "CRC" in str(caught.value)


def test_mcap_reader_checks_the_chunk_crc(tmp_path, clip, track):
    """A wrong chunk CRC over intact data: invisible with CRCs off, refused by our reader."""
    path = tmp_path / "subject.mcap"
    _write_shard(path, clip, track)
    damaged = bytearray(path.read_bytes())
    crc_at, _, _ = _chunk_data_span(bytes(damaged))
    damaged[crc_at] ^= 0xFF
    path.write_bytes(damaged)

    assert _read_without_crcs(path) == _expected_messages(clip, track)
    with pytest.raises(VerificationError, match="CRC"):
        list(read_subject_mcap(path))


def test_mcap_every_flipped_byte_is_detected(tmp_path, clip, track):
    path = tmp_path / "subject.mcap"
    _write_shard(path, clip, track)
    original = path.read_bytes()
    corrupt = tmp_path / "corrupt.mcap"
    # Every 7th byte keeps the test fast while touching every record type.
    for position in range(0, len(original), 7):
        damaged = bytearray(original)
        damaged[position] ^= 0x80
        corrupt.write_bytes(damaged)
        with pytest.raises(VerificationError):
            list(read_subject_mcap(corrupt))


def test_mcap_writer_refuses_bad_streams(tmp_path, clip, track):
    frames = _fit_frames()
    with pytest.raises(StageError, match="after frame"):
        write_subject_mcap(tmp_path / "a.mcap", clip, track, [frames[1], frames[0]], [])
    other = frames[0].model_copy(update={"track_id": 7})
    with pytest.raises(StageError, match="track 7"):
        write_subject_mcap(tmp_path / "b.mcap", clip, track, [other], [])
    assert not list(tmp_path.iterdir()), "a failed write leaves nothing behind"


# --- USD ------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".usdc", ".usda"])
def test_usd_shard(tmp_path, suffix):
    faces, frames = _mesh()
    path = tmp_path / f"subject{suffix}"
    summary = write_subject_usd(path, faces, iter(frames), FPS, "s0123456789abcd")
    assert summary == {"frames": N_FRAMES, "bytes": path.stat().st_size}

    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, N_FRAMES - 1)
    assert stage.GetDefaultPrim().GetPath() == "/Subject"
    assert not stage.GetRootLayer().customLayerData

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Subject/Body"))
    assert list(mesh.GetFaceVertexIndicesAttr().Get()) == faces.reshape(-1).tolist()
    assert mesh.GetPointsAttr().GetTimeSamples() == list(range(N_FRAMES))
    assert mesh.GetExtentAttr().GetTimeSamples() == list(range(N_FRAMES))

    points = np.array(mesh.GetPointsAttr().Get(2))
    expected = frames[2] * [1.0, -1.0, -1.0]  # OpenCV camera frame -> Y up (OpenGL camera frame)
    np.testing.assert_allclose(points, expected, atol=1e-6)
    np.testing.assert_allclose(
        np.array(mesh.GetExtentAttr().Get(2)), [expected.min(0), expected.max(0)], atol=1e-6
    )
    assert validate_usd(path) == []


def test_validate_usd_reports_errors(tmp_path):
    bare = tmp_path / "bare.usda"
    stage = Usd.Stage.CreateNew(str(bare))
    stage.DefinePrim("/A", "Xform")
    stage.GetRootLayer().Save()
    problems = validate_usd(bare)
    assert any("metersPerUnit" in p for p in problems)
    assert any("upAxis" in p for p in problems)

    garbage = tmp_path / "garbage.usdc"
    garbage.write_bytes(b"not a crate file" * 8)
    assert validate_usd(garbage) and str(garbage) in validate_usd(garbage)[0]


# --- release --------------------------------------------------------------------------------

CARD_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://anonymizer.invalid/schemas/anonymizer.Card/1.0.0",
    "type": "object",
    "required": ["$schema", "name"],
    "properties": {"$schema": {"type": "string"}, "name": {"type": "string"}},
    "additionalProperties": False,
}


@pytest.fixture
def schema_dir(tmp_path) -> Path:
    folder = tmp_path / "schemas"
    folder.mkdir()
    (folder / "card.schema.json").write_text(json.dumps(CARD_SCHEMA))
    return folder


@pytest.fixture
def release(tmp_path, clip, track) -> Path:
    root = tmp_path / "release"
    shard = root / "subjects" / track.subject_id
    shard.mkdir(parents=True)
    _write_shard(shard / f"{clip.clip_id}.mcap", clip, track)
    faces, frames = _mesh()
    write_subject_usd(shard / f"{clip.clip_id}.usdc", faces, frames, FPS, track.subject_id)
    (root / "card.json").write_text(json.dumps({"$schema": CARD_SCHEMA["$id"], "name": "toy"}))
    (root / "README.md").write_text("A toy release.\n")
    write_release_manifest(root, "toy", track.body_model, [track.subject_id], [clip.clip_id])
    return root


def _manifest(root: Path) -> ReleaseManifest:
    return ReleaseManifest.model_validate_json((root / "manifest.json").read_text())


def test_release_manifest_lists_every_file(release, schema_dir, clip, track):
    manifest = _manifest(release)
    paths = [f.path for f in manifest.files]
    assert paths == sorted(paths, key=lambda p: Path(p).parts) and "manifest.json" not in paths
    assert set(paths) == {
        p.relative_to(release).as_posix() for p in release.rglob("*") if p.is_file()
    } - {"manifest.json"}
    assert manifest.schema_versions == {
        "anonymizer.ReleaseManifest": "1.0.0", **{m.SCHEMA_NAME: m.SCHEMA_VERSION for m in MESSAGE_MODELS}
    }
    assert (manifest.subjects, manifest.clips) == ([track.subject_id], [clip.clip_id])
    assert verify_release(release, schema_dir=schema_dir) == []


def test_release_manifest_has_no_wall_clock_time(release):
    text = (release / "manifest.json").read_text()
    assert not re.search(r"\d{4}-\d{2}-\d{2}", text), "no dates"

    def keys(node):
        if isinstance(node, dict):
            for key, value in node.items():
                yield key
                yield from keys(value)
        elif isinstance(node, list):
            for value in node:
                yield from keys(value)

    banned = re.compile(r"time|date|created|modified|generated|built", re.IGNORECASE)
    assert not [k for k in keys(json.loads(text)) if banned.search(k)]
    assert not [n for n in ReleaseManifest.model_fields if banned.search(n)]


def test_release_flipped_byte_in_any_file_is_reported(release, schema_dir):
    for entry in _manifest(release).files:
        target = release / entry.path
        original = target.read_bytes()
        damaged = bytearray(original)
        damaged[len(damaged) // 2] ^= 0x01
        target.write_bytes(damaged)
        problems = verify_release(release, schema_dir=schema_dir)
        target.write_bytes(original)
        assert any(p.startswith(f"{entry.path}: sha256") for p in problems), (entry.path, problems)
    assert verify_release(release, schema_dir=schema_dir) == []


def test_release_missing_and_unlisted_files_are_reported(release, schema_dir):
    (release / "README.md").unlink()
    (release / "notes.txt").write_text("not in the manifest\n")
    problems = verify_release(release, schema_dir=schema_dir)
    assert "README.md: missing" in problems
    assert "notes.txt: not listed in the manifest" in problems


def test_release_missing_or_invalid_manifest_is_reported(release, schema_dir):
    (release / "manifest.json").write_text('{"dataset": "toy"}')
    assert any(p.startswith("manifest.json: invalid") for p in verify_release(release, schema_dir))
    (release / "manifest.json").unlink()
    assert "manifest.json: missing" in verify_release(release, schema_dir)


def test_release_damaged_mcap_is_reported_as_such(release, schema_dir, clip, track):
    rel = f"subjects/{track.subject_id}/{clip.clip_id}.mcap"
    target = release / rel
    damaged = bytearray(target.read_bytes())
    _, start, end = _chunk_data_span(bytes(damaged))
    damaged[(start + end) // 2] ^= 0x01
    target.write_bytes(damaged)
    problems = verify_release(release, schema_dir=schema_dir)
    assert f"{rel}: sha256 mismatch" in problems
    assert any(p.startswith(f"{rel}: damaged MCAP") for p in problems), problems


def test_release_mcap_message_against_embedded_schema(tmp_path):
    root = tmp_path / "release"
    root.mkdir()
    with open(root / "bad.mcap", "wb") as handle:
        writer = Writer(handle, compression=CompressionType.ZSTD)
        writer.start()
        schema_id = writer.register_schema(
            BodyParamsMessage.SCHEMA_NAME, "jsonschema",
            canonical_json(message_json_schema(BodyParamsMessage)),
        )
        channel = writer.register_channel(TOPIC_BODY_PARAMS, "json", schema_id)
        writer.add_message(channel, log_time=0, publish_time=0, data=b'{"frame": -1}')
        writer.finish()
    write_release_manifest(root, "toy", "anny", [], [])
    problems = verify_release(root, schema_dir=tmp_path / "absent")
    assert any(p.startswith("bad.mcap: /body/params message at 0 ns") and "frame" in p for p in problems)


def test_release_json_files_are_checked_against_their_schema(release, schema_dir):
    (release / "card.json").write_text(json.dumps({"$schema": CARD_SCHEMA["$id"], "name": 3}))
    (release / "other.json").write_text(json.dumps({"$schema": "https://example.invalid/x"}))
    (release / "broken.json").write_text("{")
    write_release_manifest(release, "toy", "anny", [], [])
    problems = verify_release(release, schema_dir=schema_dir)
    assert any(p.startswith("card.json: name:") for p in problems), problems
    assert any(p.startswith("other.json: schema") and "not found" in p for p in problems)
    assert any(p.startswith("broken.json: not valid JSON") for p in problems)
    # Without a schema folder, JSON files are only parsed.
    problems = verify_release(release, schema_dir=release / "no-such-folder")
    assert [p for p in problems if not p.startswith("broken.json")] == []


# --- golden files ---------------------------------------------------------------------------


@pytest.mark.parametrize("model", MESSAGE_MODELS, ids=lambda m: m.SCHEMA_NAME)
def test_golden_message_schema(model):
    golden = GOLDEN / f"{model.SCHEMA_NAME}-{model.SCHEMA_VERSION}.schema.json"
    schema = message_json_schema(model)
    if UPDATE_GOLDEN:
        golden.parent.mkdir(exist_ok=True)
        golden.write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    assert schema == json.loads(golden.read_text()), (
        f"{model.__name__} changed: bump SCHEMA_VERSION and regenerate (see module docstring)"
    )


def test_golden_mcap_shard_still_reads(tmp_path, clip, track):
    """A shard written by an earlier build must keep reading into the same messages."""
    golden = GOLDEN / "subject-shard-1.0.0.mcap"
    if UPDATE_GOLDEN:
        _write_shard(golden, clip, track)
    assert list(read_subject_mcap(golden)) == _expected_messages(clip, track)
