"""The privacy scan matches names as whole tokens: a source whose stem is a common word
(text.mp4, loop.mp4, zero.mp4) raises no alarm over the words of a README, a Croissant file or
an MCAP shard's schemas, and is still found wherever its name is used as a name."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from anonymizer.audit.privacy import SensitiveToken, scan_bytes, scan_outputs, sensitive_tokens
from anonymizer.ingest.config import IngestConfig
from anonymizer.package.mcap_shard import SessionMcapWriter
from anonymizer.demo.sessions import synthetic_batches, synthetic_session
from anonymizer.render.video import H264Writer

REPO = Path(__file__).resolve().parents[2]
SECRET = b"steward-secret-0123456789"
COMMON_WORDS = ("text", "loop", "zero")


@pytest.fixture(scope="module")
def word_sources(tmp_path_factory):
    """Sources named text.mp4, loop.mp4, zero.mp4 and their tokens (names, paths, mtimes)."""
    folder = tmp_path_factory.mktemp("private") / "sources"
    folder.mkdir()
    tokens = []
    for stem in COMMON_WORDS:
        with H264Writer(folder / f"{stem}.mp4", 32, 32, 10) as writer:
            writer.write(np.zeros((32, 32, 3), dtype=np.uint8))
        tokens += sensitive_tokens(folder / f"{stem}.mp4", IngestConfig())
    assert {t.text for t in tokens} >= {"text", "loop.mp4", "zero"}
    return folder, tokens


def _release_like(root: Path) -> None:
    """What a release holds that names these words for its own reasons."""
    root.mkdir(parents=True)
    shutil.copy(REPO / "release" / "README.md.tmpl", root / "README.md")  # "exits non-zero on any problem"
    shutil.copy(REPO / "release" / "croissant.json", root / "croissant.json")
    info = synthetic_session(4)
    with SessionMcapWriter(root / "c0000000000000000.mcap", info) as writer:  # foxglove schemas: "text", LINE_LOOP
        for batch in synthetic_batches(info, batch_size=4):
            writer.write(batch)
    (root / "notes.json").write_text(
        '{"format": "text/plain", "see": "https://example.org/zero/loop", "loops": 3, "text": "a zero-crossing; the loop. Text"}'
    )


def test_common_word_stems_raise_no_false_alarm(word_sources, tmp_path):
    _, tokens = word_sources
    _release_like(tmp_path / "release")
    # The words are there, as a plain substring search finds them (what raised the false alarms).
    assert b"LINE_LOOP" in (tmp_path / "release" / "c0000000000000000.mcap").read_bytes()
    assert b"\x04text" in (tmp_path / "release" / "c0000000000000000.mcap").read_bytes()
    assert "non-zero" in (tmp_path / "release" / "README.md").read_text()
    result = scan_outputs(tmp_path / "release", tokens, SECRET)
    assert result.findings == [] and result.passed, result.findings
    assert result.scanned_files == 4


@pytest.mark.parametrize(
    "content",
    [
        b"made from text.mp4 on a Monday",  # the file name, anywhere
        b'{"source": "LOOP.MP4"}',
        b"clips/loop/frames.json",  # the stem as a folder
        b"loop/frames.json",
        b"C:\\videos\\zero",
        b'{"shard": "zero.mcap"}',  # the stem with another extension
        "the clip text.mov".encode("utf-16-le"),
    ],
)
def test_a_common_word_stem_used_as_a_name_is_still_found(word_sources, content):
    _, tokens = word_sources
    findings = scan_bytes("out.json", content, tokens, SECRET)
    assert "source file name" in {f.what for f in findings}


def test_a_common_word_stem_as_an_output_file_or_folder_name_is_found(word_sources, tmp_path):
    _, tokens = word_sources
    (tmp_path / "loop").mkdir()
    (tmp_path / "loop" / "frames.json").write_text("{}")
    (tmp_path / "zero.mcap").write_bytes(b"\0")
    (tmp_path / "loops.json").write_text("{}")
    files = {f.file for f in scan_outputs(tmp_path, tokens, SECRET).findings}
    assert files == {"loop/frames.json", "zero.mcap"}


def test_the_source_folder_path_is_found_in_an_output(word_sources):
    folder, tokens = word_sources
    findings = scan_bytes("log.txt", f"read {folder}/ok".encode(), tokens, SECRET)
    assert "source folder path" in {f.what for f in findings}


def test_a_name_that_is_not_a_lone_word_is_found_wherever_it_stands_as_a_token():
    tokens = [SensitiveToken("IMG_0042", "source file name"), SensitiveToken("maya-garden", "source file name")]
    for leak in (b"clip IMG_0042 shows", b"IMG_0042_frames.json", b"\x04img_0042\x18", b"by Maya-Garden.", b"MAYA-GARDEN"):
        assert scan_bytes("out.json", leak, tokens, None), leak
    for other in (b"IMG_00421", b"XIMG_0042", b"shamaya-gardens"):  # a longer token is another name
        assert scan_bytes("out.json", other, tokens, None) == [], other


def test_the_secret_is_found_even_inside_longer_hex():
    assert scan_bytes("h.txt", b"ab" + SECRET.hex().encode() + b"cd", [], SECRET)
