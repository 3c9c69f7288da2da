"""Metadata leak scan: source tokens, the secret, EXIF/GPS, container tags, timestamps, audio."""

from __future__ import annotations

from fractions import Fraction

import av
import pytest
import numpy as np
from PIL import Image

from anonymizer.audit.privacy import SensitiveToken, scan_bytes, scan_outputs, sensitive_tokens
from anonymizer.ingest.config import IngestConfig
from anonymizer.render.video import H264Writer

SECRET = b"steward-secret-0123456789"


def _mp4(path, metadata=None, audio=False):
    with av.open(str(path), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(10, 1))
        stream.width, stream.height, stream.pix_fmt = 32, 32, "yuv420p"
        if audio:
            sound = container.add_stream("aac", rate=8000)
        for key, value in (metadata or {}).items():
            container.metadata[key] = value
        for _ in range(3):
            frame = av.VideoFrame.from_ndarray(np.zeros((32, 32, 3), dtype=np.uint8), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
        if audio:
            samples = av.AudioFrame.from_ndarray(np.zeros((1, 1024), dtype=np.float32), format="fltp", layout="mono")
            samples.sample_rate = 8000
            for packet in sound.encode(samples):
                container.mux(packet)
            for packet in sound.encode():
                container.mux(packet)


def test_clean_outputs_pass(tmp_path):
    (tmp_path / "data.json").write_text('{"clip_id": "c123"}')
    Image.new("RGB", (8, 8)).save(tmp_path / "thumb.png")
    with H264Writer(tmp_path / "mesh.mp4", 32, 32, 10) as writer:  # the project's writer strips every tag
        writer.write(np.zeros((32, 32, 3), dtype=np.uint8))
    result = scan_outputs(tmp_path, [SensitiveToken("alice-birthday", "source file name")], SECRET)
    assert result.passed and result.scanned_files == 3 and result.findings == []


def test_names_secret_and_timestamps_are_found_without_repeating_them(tmp_path):
    (tmp_path / "a.json").write_text('{"note": "from ALICE-BIRTHDAY.mp4"}')
    (tmp_path / "b.txt").write_bytes(SECRET.hex().encode())
    (tmp_path / "c.json").write_text('{"recorded": "2024-05-01T10:22:03"}')
    result = scan_outputs(tmp_path, [SensitiveToken("alice-birthday", "source file name")], SECRET)
    found = {(f.file, f.what) for f in result.findings}
    assert found == {("a.json", "source file name"), ("b.txt", "steward secret"), ("c.json", "date and time stamp")}
    assert "alice" not in result.model_dump_json().lower()
    assert not result.passed


def test_exif_and_gps_in_an_output_image_are_found(tmp_path):
    image = Image.new("RGB", (8, 8))
    exif = Image.Exif()
    exif[0x010F] = "PhoneMaker"  # Make
    exif.get_ifd(0x8825)[2] = (52.0, 31.0, 12.0)  # GPSLatitude
    image.save(tmp_path / "frame.jpg", exif=exif)
    whats = {f.what for f in scan_outputs(tmp_path, [], None).findings}
    assert {"EXIF metadata in an image", "GPS metadata in an image"} <= whats


def test_container_tags_and_audio_in_an_output_video_are_found(tmp_path):
    _mp4(tmp_path / "tagged.mp4", {"title": "kindergarten", "location": "+52.5+013.4/"}, audio=True)
    result = scan_outputs(tmp_path, [], None)
    assert "container tag in a video" in {f.what for f in result.findings}
    assert result.audio_streams_in_outputs == 1 and not result.passed


def test_a_report_is_scanned_before_it_is_written(tmp_path):
    source = tmp_path / "private" / "bob-at-home.mp4"
    source.parent.mkdir()
    _mp4(source, {"title": "Bob's first steps"})
    tokens = sensitive_tokens(source, IngestConfig())
    assert {t.what for t in tokens} >= {"source file name", "source path", "source metadata or timestamp"}
    assert scan_bytes("audit.html", b"<p>clip c1</p>", tokens, SECRET) == []
    leaks = scan_bytes("audit.html", b"<p>Bob's first steps</p>", tokens, SECRET)
    assert [f.what for f in leaks] == ["source metadata or timestamp"]


def _filler(rng: np.random.Generator, n: int) -> bytes:
    """``n`` bytes of lowercase words and spaces (text with word boundaries everywhere)."""
    return bytes(rng.choice(list(b"abcdefghij  "), size=n).tolist())


@pytest.mark.parametrize("seed", range(3))
def test_a_file_scanned_in_windows_finds_what_the_whole_file_shows(tmp_path, monkeypatch, seed):
    """Files are read in windows (memory flat in a file's size): a name or timestamp straddling
    a window's edge is found, and a name inside a longer word across the edge is still not."""
    import anonymizer.audit.privacy as privacy

    monkeypatch.setattr(privacy, "_WINDOW", 4096)
    rng = np.random.default_rng(seed)
    tokens = [SensitiveToken("birthday-clip", "source file name")]
    for offset in range(-14, 3, 4):  # the name or stamp starts 14 bytes before the edge ... 2 after
        cut = 4096 * 3 + offset + int(rng.integers(0, 2))
        for planted, want in (
            (b" birthday-clip ", ["source file name"]),
            (b" xbirthday-clipx ", []),  # inside a longer word: not the name
            (b" 2024-05-01T10:22:03 ", ["date and time stamp"]),
        ):
            data = _filler(rng, cut - 1) + planted + _filler(rng, 9000)
            (tmp_path / "out").mkdir(exist_ok=True)
            (tmp_path / "out" / "frames.json").write_bytes(data)
            found = [f.what for f in scan_outputs(tmp_path / "out", tokens, None).findings]
            assert found == want == [f.what for f in scan_bytes("frames.json", data, tokens, None)], (offset, planted)


def test_the_scans_memory_does_not_grow_with_a_files_size(tmp_path):
    import tracemalloc

    rng = np.random.default_rng(5)
    tokens = [SensitiveToken("birthday-clip", "source file name")]
    block = _filler(rng, 1 << 20)
    peaks = {}
    for megabytes in (4, 48):
        out = tmp_path / f"out{megabytes}"
        out.mkdir()
        with open(out / "session.bin", "wb") as handle:
            for _ in range(megabytes):
                handle.write(block)
            handle.write(b" birthday-clip ")
        tracemalloc.start()
        audit = scan_outputs(out, tokens, None)
        peaks[megabytes] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        assert [f.what for f in audit.findings] == ["source file name"]
    # A window and its lowered copy (~8 MB), whatever the file's size: 12x the file, same memory.
    assert peaks[48] < peaks[4] + 2.0 and peaks[48] < 16.0, peaks
