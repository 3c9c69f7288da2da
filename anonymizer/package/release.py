"""The release manifest, and the verification of a whole release folder.

``manifest.json`` at the top of a release lists every other file with its size and SHA-256, the
version of every schema the release uses, its subjects and clips. It holds no timestamp: two
builds of the same data give the same manifest, and no capture or build date leaks.

:func:`verify_release` rechecks everything it can and returns every problem found, each
prefixed with the path (relative to the release) it concerns.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path, PurePosixPath
from typing import Any

import jsonschema
from jsonschema.validators import validator_for
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.core.artifacts import (
    MANIFEST_NAME,
    FileEntry,
    list_files,
    verify_folder,
    write_json_atomic,
)
from anonymizer.core.errors import VerificationError
from anonymizer.package.mcap_shard import iter_mcap_messages, read_mcap_schemas
from anonymizer.package.messages import schema_version_from_id
from anonymizer.package.usd_shard import USD_SUFFIXES, validate_usd

logger = logging.getLogger(__name__)

RELEASE_MANIFEST_VERSION = "1.0.0"
RELEASE_MANIFEST_SCHEMA = "anonymizer.ReleaseManifest"
DEFAULT_SCHEMA_DIR = Path(__file__).resolve().parents[2] / "schemas"
# Past this many invalid messages in one file, count them instead of listing each.
_MAX_MESSAGE_PROBLEMS = 10


class ReleaseManifest(BaseModel):
    """What a release holds. Paths are POSIX, relative to the release folder."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    manifest_version: str = RELEASE_MANIFEST_VERSION
    dataset: str = Field(description="dataset name")
    body_model: str = Field(description="body model every shard's parameters belong to")
    schema_versions: dict[str, str] = Field(
        description="every schema name the release uses -> its version"
    )
    subjects: list[str] = Field(description="pseudonymous subject ids, sorted")
    clips: list[str] = Field(description="pseudonymous clip ids, sorted")
    files: list[FileEntry] = Field(description="every file except manifest.json, sorted by path")


def _release_schema_versions(release_dir: Path, files: list[FileEntry]) -> dict[str, str]:
    """Schema versions used by the release: the manifest's and those of every MCAP shard."""
    versions = {RELEASE_MANIFEST_SCHEMA: RELEASE_MANIFEST_VERSION}
    for entry in files:
        if entry.path.endswith(".mcap"):
            for name, schema in read_mcap_schemas(release_dir / entry.path).items():
                version = schema_version_from_id(str(schema.get("$id", ""))) or "unversioned"
                if versions.setdefault(name, version) != version:
                    raise VerificationError(
                        [f"{entry.path}: {name} version {version}, other files use "
                         f"{versions[name]}"]
                    )
    return dict(sorted(versions.items()))


def write_release_manifest(
    release_dir: str | Path,
    dataset: str,
    body_model: str,
    subjects: list[str],
    clips: list[str],
) -> ReleaseManifest:
    """Hash every file of ``release_dir`` and write ``manifest.json`` atomically, last.

    Raises :class:`VerificationError` if an MCAP shard is damaged or shards disagree on a
    schema version.
    """
    release_dir = Path(release_dir)
    files = list_files(release_dir)
    manifest = ReleaseManifest(
        dataset=dataset,
        body_model=body_model,
        schema_versions=_release_schema_versions(release_dir, files),
        subjects=sorted(set(subjects)),
        clips=sorted(set(clips)),
        files=files,
    )
    write_json_atomic(release_dir / MANIFEST_NAME, manifest)
    logger.info("release manifest: %d files, %d subjects", len(files), len(manifest.subjects))
    return manifest


def _verify_mcap(release_dir: Path, rel: str, schema_versions: dict[str, str] | None) -> list[str]:
    """CRCs, every message against its embedded schema, and schema versions against the manifest."""
    problems: list[str] = []
    validators: dict[str, Any] = {}
    invalid = 0
    try:
        for raw in iter_mcap_messages(release_dir / rel):
            validator = validators.get(raw.schema_name)
            if validator is None:
                cls = validator_for(raw.schema, default=jsonschema.Draft202012Validator)
                try:
                    cls.check_schema(raw.schema)
                except jsonschema.SchemaError as exc:
                    problems.append(f"{rel}: embedded schema {raw.schema_name} invalid: {exc.message}")
                    return problems
                validator = validators[raw.schema_name] = cls(raw.schema)
                version = schema_version_from_id(str(raw.schema.get("$id", "")))
                if schema_versions is not None and schema_versions.get(raw.schema_name) != version:
                    problems.append(
                        f"{rel}: {raw.schema_name} version {version}, manifest says "
                        f"{schema_versions.get(raw.schema_name)}"
                    )
            try:
                instance = json.loads(raw.data)
            except ValueError as exc:
                errors = [f"not JSON ({exc})"]
            else:
                errors = [
                    f"{'/'.join(map(str, error.absolute_path)) or '<root>'}: {error.message}"
                    for error in validator.iter_errors(instance)
                ]
            if errors:
                invalid += 1
                if invalid <= _MAX_MESSAGE_PROBLEMS:
                    problems.append(
                        f"{rel}: {raw.topic} message at {raw.log_time} ns: " + "; ".join(errors)
                    )
    except VerificationError as exc:
        problems.extend(_relative(problem, release_dir / rel, rel) for problem in exc.problems)
    if invalid > _MAX_MESSAGE_PROBLEMS:
        problems.append(f"{rel}: {invalid} invalid messages in all")
    return problems


def _relative(problem: str, path: Path, rel: str) -> str:
    """A problem that names ``path`` in full, named by its release-relative ``rel`` instead."""
    return rel + problem.removeprefix(str(path)) if problem.startswith(str(path)) else problem


def _load_schemas(schema_dir: Path) -> dict[str, dict[str, Any]]:
    """Every schema under ``schema_dir``, by its ``$id`` and by its path relative to the folder."""
    schemas: dict[str, dict[str, Any]] = {}
    for path in sorted(schema_dir.rglob("*.json")):
        try:
            schema = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            logger.warning("skipping unreadable schema %s (%s)", path, exc)
            continue
        if not isinstance(schema, dict):
            continue
        schemas[path.relative_to(schema_dir).as_posix()] = schema
        schemas.setdefault(path.name, schema)
        if isinstance(schema.get("$id"), str):
            schemas[schema["$id"]] = schema
    return schemas


def _verify_json(
    release_dir: Path, rel: str, schemas: dict[str, dict[str, Any]] | None
) -> list[str]:
    """Parse one JSON file and validate it against the schema its ``"$schema"`` names."""
    try:
        instance = json.loads((release_dir / rel).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return [f"{rel}: not valid JSON ({exc})"]
    if schemas is None or not isinstance(instance, dict) or "$schema" not in instance:
        return []
    name = instance["$schema"]
    if not isinstance(name, str):
        return [f"{rel}: $schema is not a string"]
    metaschema = validator_for({"$schema": name}, default=None)
    if metaschema is not None:
        # The file is itself a JSON schema: check it against its dialect's metaschema.
        try:
            metaschema.check_schema(instance)
        except jsonschema.SchemaError as exc:
            return [f"{rel}: invalid JSON schema: {exc.message}"]
        return []
    schema = schemas.get(name) or schemas.get(name.rsplit("/", 1)[-1])
    if schema is None:
        return [f"{rel}: schema {name!r} not found in the schema folder"]
    cls = validator_for(schema, default=jsonschema.Draft202012Validator)
    return [
        f"{rel}: {'/'.join(map(str, error.absolute_path)) or '<root>'}: {error.message}"
        for error in cls(schema).iter_errors(instance)
    ]


def verify_release(release_dir: str | Path, schema_dir: Path | None = None) -> list[str]:
    """Every problem found in a release folder; an empty list means it verified.

    Checks: the manifest parses; every listed file exists with its size and SHA-256 and no
    file is unlisted; every ``.mcap`` reads with CRCs on and each message matches its embedded
    JSON schema, at the version the manifest records; every USD file passes
    :func:`validate_usd`; every other ``.json`` file parses and matches the schema its
    ``"$schema"`` names, looked up in ``schema_dir`` (default: the repository's ``schemas/``;
    skipped when that folder is absent). Contents are checked even where the manifest is
    missing, so one run reports everything.
    """
    release_dir = Path(release_dir)
    schema_dir = DEFAULT_SCHEMA_DIR if schema_dir is None else Path(schema_dir)
    problems: list[str] = []
    if not release_dir.is_dir():
        return [f"{release_dir}: not a folder"]

    manifest: ReleaseManifest | None = None
    manifest_path = release_dir / MANIFEST_NAME
    if not manifest_path.is_file():
        problems.append(f"{MANIFEST_NAME}: missing")
    else:
        try:
            manifest = ReleaseManifest.model_validate_json(manifest_path.read_text(encoding="utf-8"))
        except (ValidationError, ValueError, OSError) as exc:
            problems.append(f"{MANIFEST_NAME}: invalid ({exc})")
    if manifest is not None:
        problems.extend(verify_folder(release_dir, manifest.files))
        # The order list_files gives: by path components, as pathlib sorts.
        if manifest.files != sorted(manifest.files, key=lambda e: PurePosixPath(e.path).parts):
            problems.append(f"{MANIFEST_NAME}: files are not sorted by path")

    schemas = _load_schemas(schema_dir) if schema_dir.is_dir() else None
    if schemas is None:
        logger.info("no schema folder at %s: JSON files are only parsed", schema_dir)
    schema_versions = manifest.schema_versions if manifest is not None else None
    for path in sorted(p for p in release_dir.rglob("*") if p.is_file()):
        rel = path.relative_to(release_dir).as_posix()
        if rel == MANIFEST_NAME:
            continue
        if path.suffix == ".mcap":
            problems.extend(_verify_mcap(release_dir, rel, schema_versions))
        elif path.suffix in USD_SUFFIXES:
            problems.extend(_relative(problem, path, rel) for problem in validate_usd(path))
        elif path.suffix == ".json":
            problems.extend(_verify_json(release_dir, rel, schemas))
    return problems
