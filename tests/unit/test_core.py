"""Core: canonical hashing, stage outputs that are whole or absent, pseudonyms."""

from __future__ import annotations

import json
import os

import pytest

from anonymizer.core.artifacts import MANIFEST_NAME, StageStore, verify_folder
from anonymizer.core.errors import ConfigError, PrivacyError
from anonymizer.core.hashing import canonical_json, stage_key
from anonymizer.core.pseudonym import PrivateMap, clip_pseudonym, ensure_outside, load_secret, subject_pseudonym
from anonymizer.fit.config import FitConfig


def test_canonical_json_is_order_independent():
    assert canonical_json({"b": 1, "a": [1.5, "x"]}) == canonical_json({"a": [1.5, "x"], "b": 1})
    with pytest.raises(ValueError):
        canonical_json({"a": float("nan")})


def test_stage_key_changes_with_each_part():
    base = stage_key("fit", "1", FitConfig(), ["abc"])
    assert base == stage_key("fit", "1", FitConfig(), ["abc"])
    assert base != stage_key("fit", "2", FitConfig(), ["abc"])
    assert base != stage_key("fit", "1", FitConfig(stage2_iterations=10), ["abc"])
    assert base != stage_key("fit", "1", FitConfig(), ["abd"])
    assert base != stage_key("render", "1", FitConfig(), ["abc"])


def _write(store, key="k1", fail=False):
    with store.writing("s", key, code_version="1", unit="c1", inputs=[], config={}) as w:
        (w.folder / "a.txt").write_text("hello")
        (w.folder / "sub").mkdir()
        (w.folder / "sub" / "b.bin").write_bytes(b"\x00\x01")
        if fail:
            raise RuntimeError("killed")
        w.summary = {"n": 2}


def test_stage_output_is_sealed_with_manifest(tmp_path):
    store = StageStore(tmp_path)
    assert store.load("s", "k1") is None
    _write(store)
    manifest = store.load("s", "k1")
    assert manifest is not None and manifest.summary == {"n": 2}
    assert [f.path for f in manifest.files] == ["a.txt", "sub/b.bin"]
    assert not (tmp_path / "s" / "k1.incomplete").exists()
    assert verify_folder(tmp_path / "s" / "k1", manifest.files) == []


def test_killed_unit_leaves_no_complete_output(tmp_path):
    store = StageStore(tmp_path)
    with pytest.raises(RuntimeError):
        _write(store, fail=True)
    assert store.load("s", "k1") is None
    assert (tmp_path / "s" / "k1.incomplete").is_dir()
    _write(store)  # the retry clears the incomplete folder and completes
    assert store.load("s", "k1") is not None
    assert not (tmp_path / "s" / "k1.incomplete").exists()


def test_done_means_valid_manifest_not_file_exists(tmp_path):
    store = StageStore(tmp_path)
    _write(store)
    folder = tmp_path / "s" / "k1"
    (folder / "a.txt").write_text("hello, truncated?")
    assert store.load("s", "k1") is None  # size no longer matches
    _write(store)
    (folder / MANIFEST_NAME).write_text("{not json")
    assert store.load("s", "k1") is None


def test_verify_folder_finds_flipped_byte_and_extra_file(tmp_path):
    store = StageStore(tmp_path)
    _write(store)
    folder = tmp_path / "s" / "k1"
    manifest = store.load("s", "k1")
    data = bytearray((folder / "a.txt").read_bytes())
    data[0] ^= 1
    (folder / "a.txt").write_bytes(bytes(data))
    (folder / "extra").write_text("x")
    problems = verify_folder(folder, manifest.files)
    assert any("a.txt" in p and "sha256" in p for p in problems)
    assert any("extra" in p for p in problems)


def test_pseudonyms_depend_on_secret_and_content():
    s1, s2 = b"a" * 32, b"b" * 32
    assert clip_pseudonym(s1, "d1") == clip_pseudonym(s1, "d1")
    assert clip_pseudonym(s1, "d1") != clip_pseudonym(s2, "d1")
    assert clip_pseudonym(s1, "d1") != clip_pseudonym(s1, "d2")
    assert subject_pseudonym(s1, "c", 0) != subject_pseudonym(s1, "c", 1)
    assert len(clip_pseudonym(s1, "d1")) == 16


def test_secret_from_file_or_env(tmp_path, monkeypatch):
    key = tmp_path / "k"
    key.write_text("x" * 40 + "\n")
    assert load_secret(key) == b"x" * 40
    with pytest.raises(ConfigError, match="no steward secret"):
        load_secret(None)
    monkeypatch.setenv("ANONYMIZER_SECRET", "y" * 20)
    assert load_secret(None) == b"y" * 20
    key.write_text("short")
    with pytest.raises(ConfigError, match="at least"):
        load_secret(key)
    with pytest.raises(ConfigError, match="cannot read"):
        load_secret(tmp_path / "missing")


def test_private_map_must_lie_outside_output(tmp_path):
    with pytest.raises(PrivacyError):
        ensure_outside(tmp_path / "out" / "private", tmp_path / "out")
    with pytest.raises(PrivacyError):
        ensure_outside(tmp_path, tmp_path / "out")
    ensure_outside(tmp_path / "private", tmp_path / "out")
    pm = PrivateMap(tmp_path / "private")
    pm.update({"c1": "/data/kid.mp4"}, {"s1": [{"clip_id": "c1", "track_id": 0}]})
    pm.update({"c2": "/data/kid2.mp4"}, {"s1": [{"clip_id": "c2", "track_id": 3}, {"clip_id": "c1", "track_id": 0}]})
    data = json.loads(pm.path.read_text())
    assert data["clips"] == {"c1": "/data/kid.mp4", "c2": "/data/kid2.mp4"}
    assert data["subjects"]["s1"] == [{"clip_id": "c1", "track_id": 0}, {"clip_id": "c2", "track_id": 3}]
    assert oct(os.stat(pm.path).st_mode & 0o777) == "0o600"


def test_every_error_survives_a_process_boundary():
    """A unit's error is pickled from the worker to the driver: every subclass must round-trip."""
    import pickle

    import anonymizer.audit.adapters.base  # noqa: F401 - registers its subclasses
    import anonymizer.package.errors  # noqa: F401
    import anonymizer.render.offscreen  # noqa: F401
    import anonymizer.render.video  # noqa: F401
    from anonymizer.core.errors import AnonymizerError, InputError, StageError

    error = InputError("/data/kid.mp4", "file is empty (0 bytes)")
    back = pickle.loads(pickle.dumps(error))
    assert type(back) is InputError and back.file == "/data/kid.mp4" and back.problem == "file is empty (0 bytes)"
    assert str(back) == str(error)
    staged = pickle.loads(pickle.dumps(StageError("fit", "c1", "track 2: no keypoints")))
    assert (staged.stage, staged.unit, staged.problem) == ("fit", "c1", "track 2: no keypoints")

    def subclasses(cls):
        for sub in cls.__subclasses__():
            yield sub
            yield from subclasses(sub)

    assert len(list(subclasses(AnonymizerError))) >= 8
