"""Stage outputs that are either whole or absent.

A unit of a stage writes into ``<root>/<stage>/<key>.incomplete/``. When it finishes, the manifest
(every file with size and SHA-256) is written last and the folder is renamed to ``<key>/``. Done
means "a valid manifest exists and every file it lists has its recorded size", never "a file
exists": a killed run leaves only an ``.incomplete`` folder, which the next run removes and redoes.
"""

from __future__ import annotations

import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.core.errors import VerificationError
from anonymizer.core.hashing import sha256_file

MANIFEST_NAME = "manifest.json"
STAGE_MANIFEST_VERSION = "1.0.0"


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
    """Write JSON next to ``path`` and rename it into place, so readers never see half a file."""
    tmp = path.with_name(path.name + ".tmp")
    data = payload.model_dump_json(indent=2) if isinstance(payload, BaseModel) else json.dumps(
        payload, indent=2, sort_keys=True
    )
    tmp.write_text(data + "\n", encoding="utf-8")
    os.replace(tmp, path)


class StageStore:
    """The folder that holds every stage's outputs, ``<root>/<stage>/<key>/``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    def load(self, stage: str, key: str) -> StageManifest | None:
        """The manifest of a complete output, or None when the output is absent or not whole."""
        folder = self.path(stage, key)
        manifest_path = folder / MANIFEST_NAME
        if not manifest_path.is_file():
            return None
        try:
            manifest = StageManifest.model_validate_json(manifest_path.read_text(encoding="utf-8"))
        except (ValidationError, ValueError, OSError):
            return None
        if manifest.stage != stage or manifest.key != key:
            return None
        for entry in manifest.files:
            target = folder / entry.path
            if not target.is_file() or target.stat().st_size != entry.size:
                return None
        return manifest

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
        incomplete = final.with_name(key + ".incomplete")
        if incomplete.exists():
            shutil.rmtree(incomplete)
        incomplete.mkdir(parents=True)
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
        if final.exists():
            # A stale output of this key without a valid manifest: replace it.
            shutil.rmtree(final)
        os.replace(incomplete, final)
        writer.manifest = manifest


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


def require_valid(folder: Path, files: list[FileEntry]) -> None:
    problems = verify_folder(folder, files)
    if problems:
        raise VerificationError(problems)
