"""The one sealing primitive: a finished output is the previous one or the new one, never half."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from anonymizer.core import sealing
from anonymizer.core.sealing import INCOMPLETE, seal, sealed, staging_path, write_bytes_sealed


class Crash(RuntimeError):
    pass


def _names(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*"))


def test_a_failed_file_write_leaves_the_previous_file_and_no_staging(tmp_path):
    final = tmp_path / "out.json"
    write_bytes_sealed(final, b"first, whole\n")
    with pytest.raises(Crash):
        with sealed(final) as staging:
            staging.write_bytes(b"second, ha")
            assert final.read_bytes() == b"first, whole\n"  # nothing visible at the final path yet
            raise Crash
    assert final.read_bytes() == b"first, whole\n"
    assert _names(tmp_path) == ["out.json"]


def test_a_killed_file_writer_leaves_the_previous_file_and_the_next_write_clears_its_staging(tmp_path):
    final = tmp_path / "out.bin"
    write_bytes_sealed(final, b"A" * 4096)
    child = textwrap.dedent(f"""
        import os
        from anonymizer.core.sealing import sealed
        with sealed({str(final)!r}) as staging:
            with open(staging, "wb") as handle:
                handle.write(b"B" * 1000)
                handle.flush()
                os._exit(9)  # killed mid-write: no exception handler, no cleanup runs
    """)
    assert subprocess.run([sys.executable, "-c", child], check=False).returncode == 9
    assert final.read_bytes() == b"A" * 4096
    assert staging_path(final).read_bytes() == b"B" * 1000  # the half file is only under its staging name
    write_bytes_sealed(final, b"C" * 10)
    assert final.read_bytes() == b"C" * 10
    assert _names(tmp_path) == ["out.bin"]


def _fill(folder: Path, tag: str, n: int = 3) -> None:
    (folder / "sub").mkdir()
    for i in range(n):
        (folder / "sub" / f"{i}.txt").write_text(f"{tag} {i}\n")
    (folder / "manifest.json").write_text(tag)


@pytest.mark.parametrize("exchange", [True, False], ids=["exchange", "set-aside"])
def test_a_folder_is_replaced_whole_and_a_failed_rewrite_keeps_the_previous_one(tmp_path, monkeypatch, exchange):
    if not exchange:
        monkeypatch.setattr(sealing, "_exchange", lambda a, b: False)
    final = tmp_path / "release" / "1.0.0"
    with sealed(final, folder=True) as staging:
        _fill(staging, "old", n=4)
    with pytest.raises(Crash):
        with sealed(final, folder=True) as staging:
            _fill(staging, "new", n=2)
            raise Crash
    assert (final / "manifest.json").read_text() == "old"
    assert _names(final) == ["manifest.json", "sub", "sub/0.txt", "sub/1.txt", "sub/2.txt", "sub/3.txt"]
    with sealed(final, folder=True) as staging:
        _fill(staging, "new", n=2)
    assert (final / "manifest.json").read_text() == "new"
    assert _names(final) == ["manifest.json", "sub", "sub/0.txt", "sub/1.txt"]  # nothing of the old one left
    assert _names(final.parent) == ["1.0.0"] + [f"1.0.0/{n}" for n in _names(final)]


def test_the_exchange_is_one_step_where_the_kernel_has_it(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("a")
    (b / "x").write_text("b")
    if not sealing._exchange(a, b):
        pytest.skip("no renameat2(RENAME_EXCHANGE) on this system")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"


def test_a_kept_staging_folder_is_cleared_by_the_next_writer(tmp_path):
    final = tmp_path / "k1"
    with pytest.raises(Crash):
        with sealed(final, folder=True, keep_on_error=True) as staging:
            (staging / "half").write_text("h")
            raise Crash
    assert not final.exists() and (staging_path(final) / "half").is_file()  # kept for inspection
    with sealed(final, folder=True) as staging:
        (staging / "whole").write_text("w")
    assert _names(tmp_path) == ["k1", "k1/whole"]


def test_a_reader_only_ever_sees_a_whole_version(tmp_path):
    final = tmp_path / "shared.bin"
    versions = [bytes([i]) * 65536 for i in range(1, 60)]
    write_bytes_sealed(final, versions[0])
    seen: list[bytes] = []
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            seen.append(final.read_bytes())

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for data in versions[1:]:
            write_bytes_sealed(final, data)
    finally:
        done.set()
        reader.join()
    assert seen and all(data in versions for data in seen)


def test_unique_staging_names_differ_per_thread_and_keep_suffix_keeps_the_extension(tmp_path):
    final = tmp_path / "cache" / "entry.usdc"
    names: set[Path] = set()
    alive = threading.Barrier(4)  # all four alive at once, so no thread id is reused

    def name() -> None:
        names.add(staging_path(final, unique=True))
        alive.wait()

    threads = [threading.Thread(target=name) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(names) == 4
    assert staging_path(final, keep_suffix=True).name == f"entry{INCOMPLETE}.usdc"


def test_seal_puts_a_file_over_a_file(tmp_path):
    staging, final = tmp_path / "s", tmp_path / "f"
    staging.write_text("new")
    final.write_text("old")
    seal(staging, final)
    assert final.read_text() == "new" and not staging.exists()
