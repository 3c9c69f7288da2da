"""Two clean runs over the same session give the same bytes, in every shard and release file.

``Sdf.ZipFileWriter`` dated each ``.usdz`` entry with its layer's modification time, so two runs
a few seconds apart differed (and the card says no wall-clock time is stored). Zip and DOS
times have a 2 s resolution: the runs here are more than 2 s apart.
"""

from __future__ import annotations

import time
import zipfile
from pathlib import Path

from anonymizer.package.release import build_release, verify_release
from anonymizer.package.signing import release_signing_key
from anonymizer.package.usd_shard import USDZ_ALIGNMENT
from release_sessions import CONFIG, SECRET, write_packages


def _files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_two_runs_write_the_same_bytes(tmp_path):
    runs = []
    for name in ("first", "second"):
        if runs:
            time.sleep(2.5)
        root = tmp_path / name
        sessions = write_packages(root / "work")
        release = build_release(CONFIG, sessions, root / "release", build="b1", signing_key=release_signing_key(SECRET))
        assert release is not None and verify_release(release) == []
        runs.append(_files(root))
    first, second = runs
    assert first.keys() == second.keys()
    kinds = {Path(name).suffix for name in first}
    assert {".mcap", ".usdz", ".bvh", ".glb", ".parquet", ".mp4", ".json", ".md", ".sig", ".pub"} <= kinds
    assert [name for name in first if first[name] != second[name]] == []


def test_usdz_entries_carry_no_time_and_stay_aligned(tmp_path):
    write_packages(tmp_path)
    packages = sorted(tmp_path.rglob("*.usdz"))
    assert packages
    for package in packages:
        with zipfile.ZipFile(package) as archive:
            entries = archive.infolist()
            assert entries[0].filename == f"{package.stem}.usdc"  # the root layer first
            for entry in entries:
                assert entry.date_time == (1980, 1, 1, 0, 0, 0), entry
                assert entry.compress_type == zipfile.ZIP_STORED and entry.create_system == 0
                data_offset = entry.header_offset + 30 + len(entry.filename.encode()) + len(entry.extra)
                assert data_offset % USDZ_ALIGNMENT == 0, entry
