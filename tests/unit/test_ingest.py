"""Ingest: probing and streaming videos, images and image folders, and every bad input."""

from __future__ import annotations

import datetime as dt
import hashlib
import inspect
import re
import shutil
from pathlib import Path

import av
import numpy as np
import pytest
from PIL import Image

from anonymizer.core.errors import InputError
from anonymizer.core.records import SourceKind
from anonymizer.ingest.config import IngestConfig
from anonymizer.ingest.source import SourceProbe, iter_frames, probe_source

WIDTH, HEIGHT, N_FRAMES, FPS = 64, 48, 10, 10
RED = (220, 30, 30)
TITLE = "Emma at the park"
CREATION_TIME = "2023-05-06T07:08:09.000000Z"
EXIF_DATE = "2021:03:04 05:06:07"


def write_video(
    path: Path,
    *,
    n_frames: int = N_FRAMES,
    audio: bool = False,
    metadata: dict[str, str] | None = None,
    options: dict[str, str] | None = None,
    rotation: int | None = None,
) -> Path:
    """H.264 yuv420p video: a red top half over a noisy bottom half, so truncation cuts frame data."""
    rng = np.random.default_rng(0)
    with av.open(str(path), "w", options=options or {}) as container:
        container.metadata.update(metadata or {})
        video = container.add_stream("libx264", rate=FPS)
        video.width, video.height, video.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        if rotation is not None:
            video.set_display_rotation(rotation)
        sound = container.add_stream("aac", rate=8000) if audio else None
        for _ in range(n_frames):
            rgb = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
            rgb[: HEIGHT // 2] = RED
            for packet in video.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in video.encode():
            container.mux(packet)
        if sound is not None:
            _mux_silence(container, sound)
    return path


def _mux_silence(container, sound) -> None:
    frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
    frame.sample_rate, frame.pts = 8000, 0
    for packet in [*sound.encode(frame), *sound.encode()]:
        container.mux(packet)


def write_image(path: Path, colour=(10, 20, 30), size=(WIDTH, HEIGHT), exif: dict | None = None) -> Path:
    image = Image.new("RGB", size, colour)
    kwargs = {}
    if exif:
        data = image.getexif()
        for tag, value in exif.items():
            if isinstance(value, dict):
                data.get_ifd(tag).update(value)
            else:
                data[tag] = value
        kwargs["exif"] = data
    image.save(path, **kwargs)
    return path


def truncate(path: Path) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


@pytest.fixture
def config() -> IngestConfig:
    return IngestConfig()


# --- videos ---------------------------------------------------------------------------------


def test_probe_video(tmp_path, config):
    path = write_video(tmp_path / "clip.mp4")
    probe = probe_source(path, config)
    assert isinstance(probe, SourceProbe)
    assert probe.kind is SourceKind.VIDEO
    assert (probe.width, probe.height, probe.n_frames) == (WIDTH, HEIGHT, N_FRAMES)
    assert probe.fps == pytest.approx(FPS)
    assert probe.duration_s == pytest.approx(N_FRAMES / FPS, abs=0.05)
    assert probe.has_audio is False
    assert probe.content_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_iter_frames_streams_every_frame(tmp_path, config):
    path = write_video(tmp_path / "clip.mp4")
    probe = probe_source(path, config)
    frames = iter_frames(path, probe, config)
    assert inspect.isgenerator(frames)
    seen = []
    for index, rgb in frames:
        assert rgb.shape == (HEIGHT, WIDTH, 3) and rgb.dtype == np.uint8
        np.testing.assert_allclose(rgb[4:16, 8:56].reshape(-1, 3).mean(0), RED, atol=12)
        seen.append(index)
    assert seen == list(range(N_FRAMES))


def test_metadata_audio_and_names_are_sensitive(tmp_path, config):
    path = write_video(
        tmp_path / "emma_birthday.mp4",
        audio=True,
        metadata={"title": TITLE, "creation_time": CREATION_TIME, "comment": "ok"},
    )
    probe = probe_source(path, config)
    assert probe.has_audio is True
    strings = probe.sensitive_strings
    for expected in ("emma_birthday.mp4", "emma_birthday", str(path.absolute()), TITLE, CREATION_TIME, "2023-05-06"):
        assert expected in strings
    mtime = dt.datetime.fromtimestamp(path.stat().st_mtime, tz=dt.timezone.utc)
    assert {mtime.strftime("%Y-%m-%d"), mtime.strftime("%Y-%m-%dT%H:%M:%S")} <= strings
    # Generic format tags and short values would flag every output: they are left out.
    assert not strings & {"und", "ok", "isom", "VideoHandler", "SoundHandler"}
    assert not any(s.startswith("Lavf") for s in strings)


def test_mkv_without_frame_count_is_counted_by_packets(tmp_path, config):
    path = write_video(tmp_path / "clip.mkv")
    with av.open(str(path)) as container:
        assert container.streams.video[0].frames == 0
    probe = probe_source(path, config)
    assert probe.n_frames == N_FRAMES
    assert sum(1 for _ in iter_frames(path, probe, config)) == N_FRAMES


@pytest.mark.parametrize("name", ["clip.mp4", "clip.mkv"])
def test_max_frames(tmp_path, name):
    config = IngestConfig(max_frames=4)
    path = write_video(tmp_path / name)
    probe = probe_source(path, config)
    assert probe.n_frames == 4
    assert probe.duration_s == pytest.approx(4 / FPS)
    assert [i for i, _ in iter_frames(path, probe, config)] == [0, 1, 2, 3]


def test_portrait_video_is_turned_upright(tmp_path, config):
    path = write_video(tmp_path / "portrait.mp4", n_frames=2, rotation=90)
    probe = probe_source(path, config)
    assert (probe.width, probe.height) == (HEIGHT, WIDTH)
    _, rgb = next(iter_frames(path, probe, config))
    assert rgb.shape == (WIDTH, HEIGHT, 3)
    # A 90-degree counterclockwise turn brings the red top half to the left.
    assert rgb[:, : HEIGHT // 4].mean(axis=(0, 1))[0] > 180


def test_content_digest_ignores_the_name(tmp_path, config):
    path = write_video(tmp_path / "first.mp4")
    renamed = tmp_path / "elsewhere" / "second.mp4"
    renamed.parent.mkdir()
    shutil.copy2(path, renamed)
    first, second = probe_source(path, config), probe_source(renamed, config)
    assert first.content_sha256 == second.content_sha256
    assert "first.mp4" not in second.sensitive_strings


# --- images and folders ---------------------------------------------------------------------


def test_single_image_is_one_frame(tmp_path, config):
    path = write_image(tmp_path / "photo.png", colour=(1, 2, 3))
    probe = probe_source(path, config)
    assert probe.kind is SourceKind.IMAGE
    assert (probe.n_frames, probe.fps, probe.width, probe.height) == (1, 1.0, WIDTH, HEIGHT)
    frames = list(iter_frames(path, probe, config))
    assert len(frames) == 1 and frames[0][0] == 0
    np.testing.assert_array_equal(frames[0][1], np.full((HEIGHT, WIDTH, 3), (1, 2, 3), np.uint8))
    assert list(tmp_path.iterdir()) == [path]


def test_exif_values_are_sensitive(tmp_path, config):
    gps = {1: "N", 2: (52.0, 31.0, 12.0), 3: "W", 4: (13.0, 24.0, 36.0)}
    path = write_image(
        tmp_path / "IMG_1234.jpg", exif={306: EXIF_DATE, 271: "AcmeCam", 272: "X", 0x8825: gps}
    )
    strings = probe_source(path, config).sensitive_strings
    assert {"IMG_1234.jpg", "IMG_1234", EXIF_DATE, "2021-03-04", "2021-03-04T05:06:07", "AcmeCam"} <= strings
    assert {"52.5200", "-13.4100"} <= strings
    assert "X" not in strings


def test_image_text_chunks_are_sensitive(tmp_path, config):
    from PIL.PngImagePlugin import PngInfo

    info = PngInfo()
    info.add_text("Author", "Jane Doe")
    path = tmp_path / "drawing.png"
    Image.new("RGB", (WIDTH, HEIGHT)).save(path, pnginfo=info)
    jpeg = tmp_path / "note.jpg"
    Image.new("RGB", (WIDTH, HEIGHT)).save(jpeg, comment=b"Grandma's garden")
    assert "Jane Doe" in probe_source(path, config).sensitive_strings
    assert "Grandma's garden" in probe_source(jpeg, config).sensitive_strings


def test_exif_orientation_turns_the_image(tmp_path, config):
    path = write_image(tmp_path / "sideways.jpg", exif={274: 6})
    probe = probe_source(path, config)
    assert (probe.width, probe.height) == (HEIGHT, WIDTH)
    assert next(iter_frames(path, probe, config))[1].shape == (WIDTH, HEIGHT, 3)


def test_folder_in_natural_order(tmp_path):
    folder = tmp_path / "session"
    folder.mkdir()
    for number in (10, 2, 1):
        write_image(folder / f"frame{number}.png", colour=(number, 0, 0))
    write_image(folder / ".hidden.png", size=(8, 8))
    (folder / "notes.txt").write_text("not an image")
    config = IngestConfig(image_folder_fps=5.0)
    probe = probe_source(folder, config)
    assert probe.kind is SourceKind.IMAGE_FOLDER
    assert (probe.n_frames, probe.fps, probe.width, probe.height) == (3, 5.0, WIDTH, HEIGHT)
    assert probe.duration_s == pytest.approx(3 / 5.0)
    assert {"session", "frame10.png", "frame10"} <= probe.sensitive_strings
    frames = list(iter_frames(folder, probe, config))
    assert [(i, int(rgb[0, 0, 0])) for i, rgb in frames] == [(0, 1), (1, 2), (2, 10)]

    capped = IngestConfig(max_frames=2)
    capped_probe = probe_source(folder, capped)
    assert capped_probe.n_frames == 2
    assert len(list(iter_frames(folder, capped_probe, capped))) == 2


def test_folder_digest_ignores_the_folder_name(tmp_path, config):
    folder = tmp_path / "a"
    folder.mkdir()
    write_image(folder / "1.png")
    write_image(folder / "2.png", colour=(5, 5, 5))
    before = probe_source(folder, config).content_sha256
    after = probe_source(folder.rename(tmp_path / "b"), config).content_sha256
    assert before == after


def test_folder_with_mismatched_sizes(tmp_path, config):
    folder = tmp_path / "mixed"
    folder.mkdir()
    write_image(folder / "1.png")
    write_image(folder / "2.png", size=(32, 32))
    with pytest.raises(InputError) as caught:
        probe_source(folder, config)
    assert Path(caught.value.file).name == "2.png"
    assert "2.png" in str(caught.value) and "same size" in str(caught.value)


# --- bad inputs -----------------------------------------------------------------------------


def _audio_only(path: Path) -> Path:
    with av.open(str(path), "w") as container:
        _mux_silence(container, container.add_stream("aac", rate=8000))
    return path


def _truncated_png(path: Path) -> Path:
    Image.fromarray(np.random.default_rng(1).integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)).save(path)
    return truncate(path)


def _bytes(data: bytes):
    def make(path: Path) -> Path:
        path.write_bytes(data)
        return path

    return make


BAD_INPUTS = {
    "empty.mp4": (_bytes(b""), r"file is empty \(0 bytes\)"),
    "empty.png": (_bytes(b""), r"file is empty \(0 bytes\)"),
    "notes.txt": (_bytes(b"hello"), r"not a video or image this tool reads \(suffix \.txt\)"),
    "notes.mp4": (_bytes(b"hello, not a video"), r"^not a readable video: [^(]+$"),
    "cut.mp4": (lambda p: truncate(write_video(p)), r"not a readable video: .*moov"),
    "sound.mp4": (_audio_only, r"no video stream \(audio only\)"),
    "garbage.png": (_bytes(b"\x00 not an image" * 10), r"not a readable image"),
    "cut.png": (_truncated_png, r"corrupt or truncated image"),
}


@pytest.mark.parametrize("name", sorted(BAD_INPUTS))
def test_bad_input_is_one_clear_error(tmp_path, config, name):
    make, problem = BAD_INPUTS[name]
    path = make(tmp_path / name)
    with pytest.raises(InputError) as caught:
        probe_source(path, config)
    assert name in str(caught.value)
    assert re.search(problem, caught.value.problem), caught.value.problem


def test_truncated_faststart_video_fails_while_decoding(tmp_path, config):
    path = truncate(write_video(tmp_path / "cut_faststart.mp4", options={"movflags": "faststart"}))
    probe = probe_source(path, config)  # the index comes first and is whole
    assert probe.n_frames == N_FRAMES
    with pytest.raises(InputError) as caught:
        for _ in iter_frames(path, probe, config):
            pass
    assert "cut_faststart.mp4" in str(caught.value)
    assert re.match(rf"truncated or corrupt video: decoded \d of {N_FRAMES} frames", caught.value.problem)


def test_missing_path_and_empty_folder(tmp_path, config):
    with pytest.raises(InputError, match="nowhere.mp4: no such file or folder"):
        probe_source(tmp_path / "nowhere.mp4", config)
    (tmp_path / "blank").mkdir()
    with pytest.raises(InputError, match="blank: folder holds no images"):
        probe_source(tmp_path / "blank", config)


def test_config_is_frozen_and_strict():
    with pytest.raises(ValueError):
        IngestConfig(max_frame=3)
    with pytest.raises(ValueError):
        IngestConfig(image_folder_fps=0)
    with pytest.raises(ValueError):
        IngestConfig().max_frames = 3
