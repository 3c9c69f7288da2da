"""Sealed work outputs stay what their manifest says: releases copy them, damage is found and rebuilt.

A release used to hard-link its files to the work area, so editing a released file edited the
sealed output too, and loading an output checked sizes only, so a same-size edit went unnoticed.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import anonymizer.core.artifacts as artifacts
from anonymizer.core.artifacts import StageStore, copy_file
from anonymizer.core.hashing import sha256_file
from anonymizer.package.assemble import packaged_sessions
from anonymizer.package.config import PackageConfig
from anonymizer.package.release import build_release, verify_release
from anonymizer.package.signing import release_signing_key
from anonymizer.package.stage import CLIPS_DIR, write_session
from anonymizer.demo.sessions import synthetic_batches, synthetic_session, with_ids
from anonymizer.render.video import H264Writer

CONFIG = PackageConfig(dataset_name="kids-motion", version="1.0.0", usd=False, bvh=False, gltf=False)


def _seal(store: StageStore, key: str = "k1") -> Path:
    with store.writing("s", key, code_version="1", unit="c1", inputs=[], config={}) as writer:
        (writer.folder / "a.bin").write_bytes(bytes(range(256)) * 64)
        (writer.folder / "sub").mkdir()
        (writer.folder / "sub" / "b.txt").write_text("hello")
    return store.path("s", key)


def _flip_byte(path: Path, at: int = 10) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))


class _CountingHash:
    def __init__(self):
        self.paths: list[str] = []

    def __call__(self, path):
        self.paths.append(Path(path).name)
        return sha256_file(path)


# --- copies, never links --------------------------------------------------------------------


def test_copy_file_is_a_new_file_and_never_writes_through_a_link(tmp_path):
    source = tmp_path / "work" / "a.bin"
    source.parent.mkdir()
    source.write_bytes(os.urandom(3 << 20))  # several copy_file_range chunks' worth
    digest = sha256_file(source)
    target = copy_file(source, tmp_path / "release" / "deep" / "a.bin")
    assert sha256_file(target) == digest
    assert os.stat(target).st_ino != os.stat(source).st_ino and os.stat(source).st_nlink == 1
    _flip_byte(target)
    assert sha256_file(source) == digest
    # A stale hard link where the copy goes (an older release) is replaced, not written through.
    stale = tmp_path / "release" / "stale.bin"
    os.link(source, stale)
    other = tmp_path / "other.bin"
    other.write_bytes(b"other content")
    copy_file(other, stale)
    assert stale.read_bytes() == b"other content" and sha256_file(source) == digest


def test_copy_file_falls_back_to_a_byte_copy(tmp_path, monkeypatch):
    def refuse(*args):
        raise OSError(18, "Invalid cross-device link")

    monkeypatch.setattr(os, "copy_file_range", refuse)
    source = tmp_path / "a.bin"
    source.write_bytes(os.urandom(100_000))
    assert copy_file(source, tmp_path / "b.bin").read_bytes() == source.read_bytes()


def test_an_edited_release_file_leaves_the_work_output_untouched(tmp_path):
    work = tmp_path / "work"
    info = with_ids(synthetic_session(12), "s0000000000000aaa", "c00000000000000a1")
    write_session(info, synthetic_batches(info, batch_size=6), work, CONFIG, None)
    video = work / CLIPS_DIR / info.session_id / "mesh.mp4"
    video.parent.mkdir(parents=True)
    with H264Writer(video, 32, 32, 25.0, preset="ultrafast") as writer:
        for k in range(3):
            writer.write(np.full((32, 32, 3), 40 * k, dtype=np.uint8))
    work_files = {p: sha256_file(p) for p in work.rglob("*") if p.is_file()}
    work_inodes = {os.stat(p).st_ino for p in work_files}
    key = release_signing_key(b"steward-secret-of-the-tests-0123456789")
    release = build_release(CONFIG, packaged_sessions(work, {}), tmp_path / "release", build="b1", signing_key=key)
    assert release is not None and verify_release(release) == []
    released = [p for p in release.rglob("*") if p.is_file()]
    assert {p.suffix for p in released} >= {".mcap", ".mp4", ".parquet"}
    assert not {os.stat(p).st_ino for p in released} & work_inodes
    assert all(os.stat(p).st_nlink == 1 for p in list(work_files) + released)
    for path in released:
        if path.suffix in (".mcap", ".mp4"):
            _flip_byte(path, at=path.stat().st_size // 2)
    assert {p: sha256_file(p) for p in work_files} == work_files
    assert verify_release(release) != []  # the damage is the release's alone


# --- damage of a sealed output ----------------------------------------------------------------


def test_a_same_size_edit_of_a_sealed_output_counts_as_absent_and_names_the_file(tmp_path, caplog):
    store = StageStore(tmp_path)
    folder = _seal(store)
    assert store.load("s", "k1") is not None
    _flip_byte(folder / "sub" / "b.txt", at=1)  # same size: the old size check let it through
    with caplog.at_level(logging.WARNING, logger="anonymizer.core.artifacts"):
        assert store.load("s", "k1") is None
    assert "s/k1 is damaged (sub/b.txt: sha256 differs from the manifest)" in caplog.text
    _seal(store)  # what the runner does with an absent output: the unit runs again
    assert store.load("s", "k1") is not None


def test_damage_right_after_sealing_is_found(tmp_path):
    # File times tick coarsely: an edit in the tick the output was sealed in keeps mtime and ctime.
    store = StageStore(tmp_path)
    for key in ("k1", "k2", "k3"):
        folder = _seal(store, key)
        _flip_byte(folder / "a.bin")
        assert store.load("s", key) is None


def test_missing_and_replaced_files_count_as_damage(tmp_path):
    store = StageStore(tmp_path)
    folder = _seal(store)
    (folder / "sub" / "b.txt").unlink()
    assert store.load("s", "k1") is None
    folder = _seal(store)
    (folder / "sub" / "b.txt").unlink()
    (folder / "sub" / "b.txt").mkdir()
    assert store.load("s", "k1") is None


def test_an_unchanged_output_is_not_hashed_again(tmp_path, monkeypatch):
    store = StageStore(tmp_path)
    folder = _seal(store)
    counter = _CountingHash()
    monkeypatch.setattr(artifacts, "sha256_file", counter)
    for _ in range(3):
        assert store.load("s", "k1") is not None
    assert counter.paths == []
    # A new hard link changes the file's ctime: the content is read once, then trusted again.
    os.link(folder / "a.bin", tmp_path / "linked.bin")
    assert store.load("s", "k1") is not None and counter.paths == ["a.bin"]
    assert store.load("s", "k1") is not None and counter.paths == ["a.bin"]
    # A copied work area (new inodes) is verified once in full.
    shutil.copytree(tmp_path / "s", tmp_path / "copy" / "s")
    copied = StageStore(tmp_path / "copy")
    assert copied.load("s", "k1") is not None and sorted(counter.paths) == ["a.bin", "a.bin", "b.txt"]
    assert copied.load("s", "k1") is not None and len(counter.paths) == 3


def test_outputs_sealed_before_the_record_existed_are_verified_in_full(tmp_path):
    store = StageStore(tmp_path)
    folder = _seal(store)
    store.checked_path("s", "k1").unlink()
    _flip_byte(folder / "a.bin")
    assert store.load("s", "k1") is None
    store.checked_path("s", "k1").write_text("{not json")
    _seal(store)
    assert store.load("s", "k1") is not None


@pytest.mark.parametrize("content", ['{"stamps": []}', '{"other": 1}', "[]"])
def test_a_malformed_record_only_costs_a_full_check(tmp_path, content):
    store = StageStore(tmp_path)
    folder = _seal(store)
    store.checked_path("s", "k1").write_text(content)
    assert store.load("s", "k1") is not None
    _flip_byte(folder / "a.bin")
    assert store.load("s", "k1") is None
