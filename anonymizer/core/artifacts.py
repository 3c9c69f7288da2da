"""Stage outputs that are either whole or absent.

A unit of a stage writes into ``<root>/<stage>/<key>.incomplete/``. When it finishes, the manifest
(every file with size and SHA-256) is written last and the folder is renamed to ``<key>/``. Done
means "a valid manifest exists and every file it lists has its recorded size and digest", never
"a file exists": a killed run leaves only an ``.incomplete`` folder, which the next run removes
and redoes, and a sealed output whose files were edited since counts as absent and is rebuilt.

Rehashing every output on every run would cost as much as reading the whole work area, so
``<root>/<stage>/<key>.checked`` records a stamp of each file's status (device, inode, size,
mtime and ctime, hashed) as last verified. A file whose stamp still matches, and whose ctime is
older than that record, has not been written since and is not read again; any write, rename onto
it or new hard link changes its ctime, and its content is then hashed against the manifest.

Files leave the work area as copies (:func:`copy_file`), never as hard links: a link would let an
edit of the copy reach the sealed output.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import stat
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.core.hashing import sha256_bytes, sha256_file
from anonymizer.core.sealing import sealed, write_text_sealed

logger = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
STAGE_MANIFEST_VERSION = "1.0.0"
CHECKED_SUFFIX = ".checked"
# How long sealing waits, at most, for the clock to pass the files' last change (see _record_checked).
_CHECKED_WAIT_S = 0.2


class FileEntry(BaseModel):
    """One file of an output folder, relative to that folder."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: str = Field(description="POSIX path relative to the folder that holds the manifest")
    size: int = Field(ge=0, description="bytes")
    sha256: str = Field(pattern="^[0-9a-f]{64}$")


class StageManifest(BaseModel):
    """The manifest of one unit of one stage."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    manifest_version: str = STAGE_MANIFEST_VERSION
    stage: str
    key: str
    code_version: str
    unit: str = Field(description="pseudonymous id of the unit of work, e.g. a clip id")
    inputs: list[str] = Field(description="keys of the stage outputs this one was made from")
    config: dict[str, Any]
    files: list[FileEntry]
    summary: dict[str, Any] = Field(default_factory=dict)


def list_files(folder: Path, exclude: tuple[str, ...] = (MANIFEST_NAME,)) -> list[FileEntry]:
    """Every regular file under ``folder`` with size and digest, sorted by path."""
    entries = []
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if rel in exclude:
            continue
        entries.append(FileEntry(path=rel, size=path.stat().st_size, sha256=sha256_file(path)))
    return entries


def write_json_atomic(path: Path, payload: Any) -> None:
    """Write JSON to ``path`` sealed (:mod:`anonymizer.core.sealing`), so readers never see half a file."""
    data = payload.model_dump_json(indent=2) if isinstance(payload, BaseModel) else json.dumps(
        payload, indent=2, sort_keys=True
    )
    write_text_sealed(path, data + "\n")


class StageStore:
    """The folder that holds every stage's outputs, ``<root>/<stage>/<key>/``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def checked_path(self, stage: str, key: str) -> Path:
        return self.root / stage / (key + CHECKED_SUFFIX)

    def load(self, stage: str, key: str) -> StageManifest | None:
        """The manifest of a complete output, or None when the output is absent, not whole or damaged.

        Every listed file must have its recorded size and SHA-256 (hashed only when its status
        changed since it was last verified, see the module docstring). A damaged file is logged
        as a warning naming it; the caller then rebuilds the output as if it were absent.
        """
        folder = self.path(stage, key)
        manifest_path = folder / MANIFEST_NAME
        if not manifest_path.is_file():
            return None
        try:
            manifest = StageManifest.model_validate_json(manifest_path.read_text(encoding="utf-8"))
        except (ValidationError, ValueError, OSError):
            logger.warning("%s/%s/%s is unreadable: the output counts as absent and is rebuilt", stage, key, MANIFEST_NAME)
            return None
        if manifest.stage != stage or manifest.key != key:
            logger.warning("%s/%s/%s names another output: the output counts as absent and is rebuilt", stage, key, MANIFEST_NAME)
            return None
        problems = self._damage(stage, key, manifest)
        if problems:
            logger.warning(
                "%s/%s is damaged (%s): the output counts as absent and is rebuilt",
                stage, key, "; ".join(problems),
            )
            return None
        return manifest

    def _damage(self, stage: str, key: str, manifest: StageManifest) -> list[str]:
        """Every listed file that is missing or differs from the manifest; refreshes the record
        of verified stamps when files had to be hashed and all of them held."""
        folder = self.path(stage, key)
        checked, checked_ns = self._read_checked(stage, key)
        problems: list[str] = []
        hashed = False
        for entry in manifest.files:
            target = folder / entry.path
            try:
                status = target.stat()
            except OSError:
                problems.append(f"{entry.path}: missing")
                continue
            if not stat.S_ISREG(status.st_mode):
                problems.append(f"{entry.path}: not a regular file")
                continue
            if status.st_size != entry.size:
                problems.append(f"{entry.path}: size {status.st_size} != recorded {entry.size}")
                continue
            if checked.get(entry.path) == _stamp(status) and checked_ns is not None and status.st_ctime_ns < checked_ns:
                continue
            hashed = True
            if sha256_file(target) != entry.sha256:
                problems.append(f"{entry.path}: sha256 differs from the manifest")
        if hashed and not problems:
            self._record_checked(stage, key, folder, manifest)
        return problems

    def _read_checked(self, stage: str, key: str) -> tuple[dict[str, str], int | None]:
        """(path -> stamp as last verified, mtime of that record in ns); empty when absent."""
        path = self.checked_path(stage, key)
        try:
            written_ns = path.stat().st_mtime_ns
            stamps = json.loads(path.read_text(encoding="utf-8"))["stamps"]
        except (OSError, ValueError, KeyError, TypeError):
            return {}, None
        if not isinstance(stamps, dict):
            return {}, None
        return {str(k): str(v) for k, v in stamps.items()}, written_ns

    def _record_checked(self, stage: str, key: str, folder: Path, manifest: StageManifest) -> None:
        """Record the stamps of an output's files, just verified against ``manifest``.

        File times tick coarsely (a few ms): a write in the same tick as the record would keep
        its stamp. So the record must be newer than every file's last change; when it is not,
        it is written again a moment later, and after ``_CHECKED_WAIT_S`` left as it is (those
        files are then hashed on each load, which is slower, never wrong).
        """
        path = self.checked_path(stage, key)
        deadline = time.monotonic() + _CHECKED_WAIT_S
        while True:
            statuses = {e.path: (folder / e.path).stat() for e in manifest.files}
            write_json_atomic(path, {"stamps": {p: _stamp(s) for p, s in statuses.items()}})
            newest = max((s.st_ctime_ns for s in statuses.values()), default=0)
            if path.stat().st_mtime_ns > newest or time.monotonic() > deadline:
                return
            time.sleep(0.005)

    @contextmanager
    def writing(
        self,
        stage: str,
        key: str,
        *,
        code_version: str,
        unit: str,
        inputs: list[str],
        config: dict[str, Any],
    ) -> Iterator["StageWriter"]:
        """Yield a writer over ``<key>.incomplete/``; on success seal it and rename to ``<key>/``.

        On an exception the incomplete folder stays for inspection and is cleared by the next
        attempt; a complete output of the same key is never touched.
        """
        final = self.path(stage, key)
        self.checked_path(stage, key).unlink(missing_ok=True)
        # An output already at ``final`` is a stale one of this key without a valid manifest:
        # sealing replaces it.
        with sealed(final, folder=True, keep_on_error=True) as incomplete:
            writer = StageWriter(incomplete)
            yield writer
            manifest = StageManifest(
                stage=stage,
                key=key,
                code_version=code_version,
                unit=unit,
                inputs=inputs,
                config=config,
                files=list_files(incomplete),
                summary=writer.summary,
            )
            write_json_atomic(incomplete / MANIFEST_NAME, manifest)
        self._record_checked(stage, key, final, manifest)
        writer.manifest = manifest


def _stamp(status: os.stat_result) -> str:
    """A digest of what changes whenever a file is written, replaced or linked to."""
    fields = (status.st_dev, status.st_ino, status.st_size, status.st_mtime_ns, status.st_ctime_ns)
    return sha256_bytes(":".join(map(str, fields)).encode("ascii"))[:24]


def copy_file(source: Path, target: Path) -> Path:
    """Copy ``source`` to ``target`` (a new file, never a link to ``source``); return ``target``.

    ``os.copy_file_range`` lets a filesystem that shares extents (btrfs, XFS) make a reflink,
    whose blocks are copied on write, so an edit of either file never reaches the other; other
    filesystems copy in the kernel, and a plain byte copy is the fallback. An existing
    ``target`` is unlinked first, so a stale hard link is never written through.
    """
    source, target = Path(source), Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.unlink(missing_ok=True)
    with open(source, "rb") as src, open(target, "xb") as dst:
        size = os.fstat(src.fileno()).st_size
        copied = 0
        try:
            while copied < size:
                n = os.copy_file_range(src.fileno(), dst.fileno(), size - copied)
                if n == 0:
                    break
                copied += n
        except (AttributeError, OSError):
            copied = -1  # no copy_file_range here (another OS, an old kernel, across filesystems)
        if copied != size:
            src.seek(0)
            dst.seek(0)
            dst.truncate()
            shutil.copyfileobj(src, dst, 1 << 20)
    return target


class StageWriter:
    """Handle on the incomplete folder a unit writes into."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.summary: dict[str, Any] = {}
        self.manifest: StageManifest | None = None


def verify_folder(folder: Path, files: list[FileEntry]) -> list[str]:
    """Recheck size and SHA-256 of every listed file; list every problem, and unlisted files."""
    problems = []
    listed = set()
    for entry in files:
        listed.add(entry.path)
        target = folder / entry.path
        if not target.is_file():
            problems.append(f"{entry.path}: missing")
            continue
        size = target.stat().st_size
        if size != entry.size:
            problems.append(f"{entry.path}: size {size} != recorded {entry.size}")
            continue
        digest = sha256_file(target)
        if digest != entry.sha256:
            problems.append(f"{entry.path}: sha256 mismatch")
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        rel = path.relative_to(folder).as_posix()
        if rel != MANIFEST_NAME and rel not in listed:
            problems.append(f"{rel}: not listed in the manifest")
    return problems
