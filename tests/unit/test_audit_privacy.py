"""Metadata leak scan: source tokens, the secret, EXIF/GPS, container tags, timestamps, audio."""

from __future__ import annotations

from fractions import Fraction

import av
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
