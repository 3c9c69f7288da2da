"""A release folder: building it from packaged sessions, its manifest, and verifying it.

Layout (``<root>/<dataset name>/<version>/``)::

    README.md                      dataset card, Hugging Face front matter
    LICENSE.md                     data licence and the body model's terms
    croissant.json                 Croissant 1.0 JSON-LD with the responsible-AI fields
    foxglove-layout.json           a Foxglove layout for the MCAP shards (import it in Foxglove)
    manifest.json                  this module's ReleaseManifest, written last but one
    manifest.sig                   the steward's Ed25519 signature of manifest.json, written last
    manifest.pub                   the steward's public key (PEM), also stated in the card
    schemas/                       JSON Schemas of the release's JSON documents
    data/<split>-<k>-of-<n>.parquet   the frame table (see parquet_shard)
    subjects/<subject>/subject.json   SubjectDocument
    subjects/<subject>/<session>.{mcap,npz,usdz,bvh,glb}
    clips/<session>/mesh.mp4       the mesh-only video, when shipped

``manifest.json`` lists every other file with its size and SHA-256, the version of every schema
and format the release uses, its subjects, sessions and frame count, and the release-gate
record: the checks waived, why, and for which subjects. It holds no timestamp: two builds of
the same data give the same manifest, and no capture or build date leaks. The steward signs it
(:mod:`~anonymizer.package.signing`) with a key derived from the steward secret, so the signature
is as reproducible as the manifest, and whoever rewrites a file and its digest cannot re-sign.

A release is built in ``<version>.incomplete/`` and swapped in whole. Its ``build`` key hashes
its inputs, so a rebuild with the same inputs leaves the folder untouched.

:func:`verify_release` rechecks everything it can and returns every problem found, each
prefixed with the path (relative to the release) it concerns.
"""

from __future__ import annotations

import datetime
import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Iterable

import jsonschema
import yaml
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from jsonschema.validators import validator_for
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.audit.config import ReidConfig
from anonymizer.core.artifacts import MANIFEST_NAME, FileEntry, copy_file, verify_folder, write_json_atomic
from anonymizer.core.sealing import discard, seal, staging_path
from anonymizer.core.hashing import sha256_file
from anonymizer.package.bvh import verify_bvh
from anonymizer.package.card import (
    ReleaseStats,
    RunFacts,
    card_public_key,
    croissant_problems,
    render_card,
    render_croissant,
    render_licence,
    TEMPLATE_DIR,
)
from anonymizer.package.config import GateCheck, PackageConfig
from anonymizer.package.errors import ReleaseError
from anonymizer.package.gltf import verify_glb
from anonymizer.package.ledger import FileLedger
from anonymizer.package.mcap_shard import verify_session_mcap
from anonymizer.package.npz import verify_npz
from anonymizer.package.messages import (
    JSON_SCHEMA_DIALECT,
    MESSAGE_MODELS,
    SHARD_SCHEMA_VERSION,
    SessionDocument,
    SubjectDocument,
    document_json,
    message_json_schema,
    parse_document,
    schema_id,
)
from anonymizer.package.parquet_shard import PARQUET_SCHEMA_VERSION, reshard, verify_parquet
from anonymizer.package.resources import resource_dir
from anonymizer.package.signing import (
    PUBLIC_KEY_FILE,
    SIGNATURE_FILE,
    public_key_pem,
    raw_public_key,
    sign_manifest,
    signature_problems,
    signed_by,
)
from anonymizer.package.usd_shard import USD_SUFFIXES, validate_usd
from anonymizer.release.layout import (  # shared with the reader, which installs without this package
    CARD_FILE,
    CROISSANT_FILE,
    DATA_DIR,
    LICENSE_FILE,
    SCHEMAS_DIR,
    SESSION_SUFFIXES,
    SUBJECT_FILE,
    VIDEO_FILE,
)
from anonymizer.release.reader import find_releases

FOXGLOVE_LAYOUT_FILE = "foxglove-layout.json"

logger = logging.getLogger(__name__)

RELEASE_MANIFEST_VERSION = "2.1.0"  # 2.1.0: shape_mitigation
RELEASE_MANIFEST_SCHEMA = "anonymizer.ReleaseManifest"
SHARD_SCHEMA = "anonymizer.shard"
FRAME_TABLE_SCHEMA = "anonymizer.FrameTable"
DEFAULT_SCHEMA_DIR = resource_dir("schemas")


class ReleaseGateRecord(BaseModel):
    """What the release gate let through by override."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    overrides: list[GateCheck] = Field(description="checks the steward allowed to waive")
    reason: str | None = Field(description="the steward's reason for the overrides")
    waived: dict[str, list[GateCheck]] = Field(
        description="released subject -> the checks it failed and that were waived"
    )


class ReleaseManifest(BaseModel):
    """What a release holds. Paths are POSIX, relative to the release folder."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    manifest_version: str = RELEASE_MANIFEST_VERSION
    dataset: str = Field(description="dataset name")
    version: str = Field(description="release version")
    license: str = Field(description="Hugging Face licence id of the data")
    body_model: str = Field(description="body model every session's parameters belong to")
    build: str = Field(description="hash of everything the release was built from")
    schema_versions: dict[str, str] = Field(description="every schema and format the release uses -> its version")
    subjects: list[str] = Field(description="pseudonymous subject ids, sorted")
    sessions: list[str] = Field(description="pseudonymous session (clip) ids, sorted")
    frames: int = Field(ge=0, description="frames of every session, the frame table's rows")
    gate: ReleaseGateRecord
    shape_mitigation: ReidConfig | None = Field(
        None, description="the generalisation every released shape underwent ([audit.reid]); None: not recorded (before 2.1.0)"
    )
    files: list[FileEntry] = Field(description="every file except manifest.json, sorted by path")


def release_manifest_schema() -> dict[str, Any]:
    schema = ReleaseManifest.model_json_schema()
    schema["$schema"] = JSON_SCHEMA_DIALECT
    schema["$id"] = schema_id(RELEASE_MANIFEST_SCHEMA, RELEASE_MANIFEST_VERSION)
    schema["title"] = RELEASE_MANIFEST_SCHEMA
    return schema


def schema_versions() -> dict[str, str]:
    """Every schema and format version a release built by this code uses."""
    versions = {
        RELEASE_MANIFEST_SCHEMA: RELEASE_MANIFEST_VERSION,
        SHARD_SCHEMA: SHARD_SCHEMA_VERSION,
        FRAME_TABLE_SCHEMA: PARQUET_SCHEMA_VERSION,
    }
    versions.update({m.SCHEMA_NAME: m.SCHEMA_VERSION for m in MESSAGE_MODELS})
    return dict(sorted(versions.items()))


@dataclass(frozen=True)
class PackagedSession:
    """One session the package stage wrote, ready to enter a release."""

    subject_id: str
    document: SessionDocument
    body_model: str
    pose_bones: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    files: dict[str, Path]  # format -> file in the stage output
    table_part: Path
    video: Path | None = None
    waived: tuple[GateCheck, ...] = field(default=())


def today_utc() -> datetime.date:
    return datetime.datetime.now(datetime.timezone.utc).date()


def publication_date(config: PackageConfig, withheld: Iterable[str] = ()) -> datetime.date | None:
    """The date a release built now states as published: ``[package] date_published``, else
    today's UTC date, unless ``withheld`` (every source's names, metadata and timestamps) holds
    it: a release published the day a session was recorded or its file written would tell that
    day, so it then states none (and says so).

    A release whose build key (:func:`~anonymizer.package.assemble.release_build_key`: content,
    config, admitted subjects, not this date) is unchanged is left as it is, so it keeps the date
    it was first built on; a rebuild of other content states the day it is built."""
    if config.date_published is not None:
        return config.date_published
    today = today_utc()
    forms = (today.isoformat(), today.strftime("%Y:%m:%d"), today.strftime("%Y%m%d"))
    if any(form in text for text in withheld for form in forms):
        logger.warning(
            "the release states no publication date: today (%s) is a date of a source (its recording, file or metadata date), "
            "which a stated date would reveal; set [package] date_published to another day before publishing", today,
        )
        return None
    return today


def release_dir(root: Path, config: PackageConfig) -> Path:
    return Path(root) / config.dataset_name / config.version


def build_release(
    config: PackageConfig,
    sessions: list[PackagedSession],
    root: Path,
    *,
    build: str,
    signing_key: Ed25519PrivateKey,
    shape_mitigation: ReidConfig | None = None,
    date_published: datetime.date | None = None,
    facts: RunFacts = RunFacts(),
) -> Path | None:
    """Build ``<root>/<name>/<version>/`` from packaged sessions; return it (None if no session).

    ``signing_key`` is the steward's (:func:`~anonymizer.package.signing.release_signing_key`):
    it signs the manifest, and the card and ``manifest.pub`` state its public half.
    The card and the Croissant metadata state ``date_published`` (the pipeline's
    :func:`publication_date`), else the configured ``date_published``, as its publication date.
    ``shape_mitigation`` is the generalisation the sessions' shapes underwent; the manifest and
    the card state it. ``facts``: what the run knows that the sessions do not (the detector, the
    audit report's flags, the gates switched off); the card and the Croissant file state them.

    With no session (every subject refused by the gate) any release at that path is removed,
    so a withdrawn subject never stays published. Raises :class:`ReleaseError` when sessions
    disagree on the body model or array layout, or a body model has no licence text.
    """
    final = release_dir(root, config)
    if not sessions:
        logger.info("no subject passed the release gate: no release written at %s", final)
        if final.exists():
            shutil.rmtree(final)
        return None
    public_key = raw_public_key(signing_key)
    if _unchanged(final, build, public_key):
        logger.info("release %s is up to date", final)
        return final
    sessions = sorted(sessions, key=lambda s: (s.subject_id, s.document.session_id))
    first = _one_layout(sessions)
    # Built beside the published release and sealed over it whole (:mod:`anonymizer.core.sealing`);
    # a build that fails leaves its staging for inspection, cleared by the next build.
    staging = staging_path(final)
    discard(staging)
    staging.mkdir(parents=True)
    ledger = FileLedger(staging)

    by_subject, videos = _copy_subjects(sessions, staging, ledger)
    shards = reshard(
        [s.table_part for s in sessions],
        staging / DATA_DIR,
        split=config.split,
        rows_per_shard=config.parquet_rows_per_shard,
        ledger=ledger,
    )
    for model in MESSAGE_MODELS:
        _write_json(staging / SCHEMAS_DIR / f"{model.SCHEMA_NAME}-{model.SCHEMA_VERSION}.schema.json", message_json_schema(model), ledger)
    _write_json(
        staging / SCHEMAS_DIR / f"{RELEASE_MANIFEST_SCHEMA}-{RELEASE_MANIFEST_VERSION}.schema.json",
        release_manifest_schema(),
        ledger,
    )

    waived = {s.subject_id: sorted(set(s.waived), key=list(GateCheck).index) for s in sessions if s.waived}
    stats = _stats(config, sessions, by_subject, videos, waived, shape_mitigation, public_key, date_published or config.date_published, facts)
    _write_text(staging / CARD_FILE, render_card(config, stats), ledger)
    _write_text(staging / PUBLIC_KEY_FILE, public_key_pem(public_key), ledger)
    _write_text(staging / LICENSE_FILE, render_licence(config, stats), ledger)
    # Foxglove opens every session's MCAP with this layout: skeleton, 2D keypoints, fit error.
    _write_text(staging / FOXGLOVE_LAYOUT_FILE, (TEMPLATE_DIR / FOXGLOVE_LAYOUT_FILE).read_text(encoding="utf-8"), ledger)
    for shard in shards:
        ledger.add_file(shard)
    _write_json(staging / CROISSANT_FILE, render_croissant(config, stats, ledger.entries()), ledger)

    ledger.check_against_disk()
    manifest = ReleaseManifest(
        dataset=config.dataset_name,
        version=config.version,
        license=config.license,
        body_model=first.body_model,
        build=build,
        schema_versions=schema_versions(),
        subjects=sorted(by_subject),
        sessions=sorted({s.document.session_id for s in sessions}),
        frames=stats.n_frames,
        gate=ReleaseGateRecord(
            overrides=list(config.gate_overrides),
            reason=config.override_reason,
            waived=waived,
        ),
        shape_mitigation=shape_mitigation,
        files=ledger.entries(),
    )
    write_json_atomic(staging / MANIFEST_NAME, manifest)
    sign_manifest(staging, signing_key)
    seal(staging, final)
    logger.info("release %s: %d subjects, %d frames, %d files", final, len(by_subject), stats.n_frames, len(manifest.files))
    if stats.date_published is None:
        # A published dataset's Croissant should state one: mlcroissant warns without it.
        logger.warning("release %s states no publication date (Croissant datePublished): set [package] date_published before publishing it", final)
    elif config.date_published is None:
        logger.info("release %s states %s, the day it was built, as published ([package] date_published sets another)", final, stats.date_published)
    return final


def _one_layout(sessions: list[PackagedSession]) -> PackagedSession:
    """The first session, after checking every other has its body model and array layout."""
    first = sessions[0]
    for s in sessions[1:]:
        if (s.body_model, s.pose_bones, s.keypoint_names, tuple(s.document.phenotype)) != (
            first.body_model, first.pose_bones, first.keypoint_names, tuple(first.document.phenotype)
        ):
            raise ReleaseError(
                f"session {s.document.session_id} of {s.subject_id} has another body model or layout "
                f"than {first.document.session_id}: one release holds one"
            )
    return first


def _copy_subjects(
    sessions: list[PackagedSession], staging: Path, ledger: FileLedger
) -> tuple[dict[str, list[PackagedSession]], dict[str, Path]]:
    """Copy each subject's session files and ``subject.json`` under ``subjects/<id>/`` and each
    clip's mesh video under ``clips/<session>/``; returns the sessions by subject and the videos
    by session."""
    first = sessions[0]
    by_subject: dict[str, list[PackagedSession]] = {}
    for s in sessions:
        by_subject.setdefault(s.subject_id, []).append(s)
    videos: dict[str, Path] = {}
    for subject_id, subject_sessions in by_subject.items():
        folder = staging / "subjects" / subject_id
        for s in subject_sessions:
            for fmt, source in sorted(s.files.items()):
                ledger.add_file(copy_file(source, folder / s.document.files[fmt]))
            if s.video is not None:
                videos.setdefault(s.document.session_id, s.video)
        document = SubjectDocument(
            subject_id=subject_id,
            body_model=first.body_model,
            pose_bones=list(first.pose_bones),
            keypoint_names=list(first.keypoint_names),
            sessions=[s.document for s in subject_sessions],
        )
        _write_json(folder / SUBJECT_FILE, document_json(document), ledger)
    for session_id, video in sorted(videos.items()):
        ledger.add_file(copy_file(video, staging / "clips" / session_id / VIDEO_FILE))
    return by_subject, videos


def _stats(
    config: PackageConfig, sessions: list[PackagedSession], by_subject: dict[str, list[PackagedSession]], videos: dict[str, Path],
    waived: dict[str, list[GateCheck]], shape_mitigation: ReidConfig | None, public_key: bytes, date_published: datetime.date | None,
    facts: RunFacts,
) -> ReleaseStats:
    """What the card, the licence and the Croissant metadata say of the release."""
    first = sessions[0]
    return ReleaseStats(
        body_model=first.body_model,
        n_subjects=len(by_subject),
        n_sessions=len(sessions),
        n_frames=sum(s.document.n_frames for s in sessions),
        seconds=sum(s.document.n_frames / s.document.fps for s in sessions),
        fps=tuple(sorted({s.document.fps for s in sessions})),
        ages=tuple(s.document.age_years for s in sessions if s.document.age_years is not None),
        pose_bones=first.pose_bones,
        keypoint_names=first.keypoint_names,
        phenotype_labels=tuple(first.document.phenotype),
        formats=tuple(f for f in ("npz", "usd", "bvh", "gltf") if f in first.files) + (("video",) if videos else ()),
        waived={k: [c.value for c in v] for k, v in waived.items()},
        override_reason=config.override_reason,
        shape_mitigation=shape_mitigation,
        public_key=public_key.hex(),
        world_sessions=sum(1 for s in sessions if s.document.world is not None),
        date_published=date_published,
        facts=facts,
    )


def built_date(root: Path, config: PackageConfig, build: str, compared: int | None = None) -> tuple[bool, datetime.date | None]:
    """(whether the release of ``config`` under ``root`` is of this ``build`` already, the date
    it states): a rebuild of the same build (a damaged file restored) states the same date.
    ``compared``: how many leading characters of the build keys must agree (all by default)."""
    folder = release_dir(root, config)
    try:
        if ReleaseManifest.model_validate_json((folder / MANIFEST_NAME).read_text(encoding="utf-8")).build[:compared] != build[:compared]:
            return False, None
        stated = json.loads((folder / CROISSANT_FILE).read_text(encoding="utf-8")).get("datePublished")
    except (ValidationError, ValueError, OSError):
        return False, None
    try:
        return True, datetime.date.fromisoformat(str(stated)[:10]) if stated else None
    except ValueError:
        return True, None


def _unchanged(final: Path, build: str, public_key: bytes) -> bool:
    """Whether ``final`` holds a whole release of this build signed with this key (names and
    sizes checked, and the signature)."""
    path = final / MANIFEST_NAME
    if not path.is_file() or not signed_by(final, public_key):
        return False
    try:
        manifest = ReleaseManifest.model_validate_json(path.read_text(encoding="utf-8"))
    except (ValidationError, ValueError, OSError):
        return False
    if manifest.build != build:
        return False
    listed = {e.path: e.size for e in manifest.files}
    on_disk = {p.relative_to(final).as_posix(): p.stat().st_size for p in final.rglob("*") if p.is_file()}
    on_disk.pop(MANIFEST_NAME, None)
    on_disk.pop(SIGNATURE_FILE, None)
    return listed == on_disk


def _write_json(path: Path, payload: Any, ledger: FileLedger) -> None:
    _write_text(path, json.dumps(payload, indent=2, sort_keys=False, ensure_ascii=False) + "\n", ledger)


def _write_text(path: Path, text: str, ledger: FileLedger) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    ledger.add_file(path)


# --- verification -----------------------------------------------------------------------------


def verify_release(path: str | Path, schema_dir: Path | None = None, public_key: str | None = None) -> list[str]:
    """Every problem found in a release, or in every release under ``path``; empty means verified.

    Checks: ``manifest.sig`` is a valid signature of ``manifest.json`` under the steward's key
    the card states, ``manifest.pub`` holds that key and, given ``public_key`` (the raw key in hex
    or its ``SHA256:`` fingerprint), it is that key; the manifest parses; every listed file exists with its size and SHA-256 and no file
    is unlisted; MCAP shards read with every CRC on, their schemas are this code's and every
    message fits the session; Parquet shards have the frame table's schema and their page CRCs
    hold; USD files pass ``UsdValidation`` and resolve as a skinned skeleton; BVH and GLB files
    parse with the session's frame count; JSON documents match the schema their ``"$schema"``
    names; the Croissant file passes ``mlcroissant`` and lists the shards' digests; the card's
    front matter parses; videos have no audio. Contents are checked even where the manifest is
    missing or a digest differs, so one run reports everything. With several releases under
    ``path``, problems are prefixed with each release's relative folder.
    """
    path = Path(path)
    if not path.is_dir():
        return [f"{path}: not a folder"]
    releases = find_releases(path)
    if not releases:
        return [f"{path}: no {MANIFEST_NAME} here or in any <name>/<version>/ below"]
    problems = []
    for release in releases:
        prefix = "" if release == path else release.relative_to(path).as_posix() + "/"
        problems.extend(prefix + p for p in _verify_one(release, schema_dir, public_key))
    return problems


def _relative(problem: str, path: Path, rel: str) -> str:
    """A problem that names ``path`` in full, named by its release-relative ``rel`` instead."""
    return rel + problem.removeprefix(str(path)) if problem.startswith(str(path)) else problem


def _verify_one(release: Path, schema_dir: Path | None, public_key: str | None) -> list[str]:
    card = release / CARD_FILE
    card_key = card_public_key(card.read_text(encoding="utf-8", errors="replace")) if card.is_file() else None
    # First, as one line: with the signature broken, nothing else can be trusted.
    problems = signature_problems(release, card_key, CARD_FILE, public_key)
    manifest: ReleaseManifest | None = None
    manifest_path = release / MANIFEST_NAME
    try:
        manifest = ReleaseManifest.model_validate_json(manifest_path.read_text(encoding="utf-8"))
    except (ValidationError, ValueError, OSError) as exc:
        problems.append(f"{MANIFEST_NAME}: invalid ({exc})")
    if manifest is not None:
        # The signature cannot be listed in what it signs.
        unlisted_signature = f"{SIGNATURE_FILE}: not listed in the manifest"
        problems.extend(p for p in verify_folder(release, manifest.files) if p != unlisted_signature)
        if manifest.files != sorted(manifest.files, key=lambda e: PurePosixPath(e.path).parts):
            problems.append(f"{MANIFEST_NAME}: files are not sorted by path")
        if manifest.schema_versions != schema_versions():
            problems.append(f"{MANIFEST_NAME}: schema versions {manifest.schema_versions}, this code reads {schema_versions()}")

    schemas = _known_schemas(release, schema_dir)
    frames_of: dict[str, int] = {}
    subjects_found = []
    for subject_json in sorted(release.glob(f"subjects/*/{SUBJECT_FILE}")):
        rel = subject_json.relative_to(release).as_posix()
        try:
            document = parse_document(SubjectDocument, json.loads(subject_json.read_text(encoding="utf-8")))
        except (OSError, ValueError, ValidationError) as exc:
            problems.append(f"{rel}: invalid subject document ({str(exc).splitlines()[0]})")
            continue
        subjects_found.append(document.subject_id)
        if document.subject_id != subject_json.parent.name:
            problems.append(f"{rel}: names subject {document.subject_id}")
        for session in document.sessions:
            for rel_file in session.files.values():
                frames_of[(subject_json.parent / rel_file).relative_to(release).as_posix()] = session.n_frames
    if manifest is not None:
        if sorted(subjects_found) != manifest.subjects:
            problems.append(f"{MANIFEST_NAME}: subjects differ from the subjects/ folder")
        if not set(manifest.gate.waived) <= set(manifest.subjects):
            problems.append(f"{MANIFEST_NAME}: waivers name subjects the release does not hold")

    table_rows = 0
    for file in sorted(p for p in release.rglob("*") if p.is_file()):
        rel = file.relative_to(release).as_posix()
        if rel == MANIFEST_NAME:
            continue
        found: list[str]
        if file.suffix == ".mcap":
            found = verify_session_mcap(file)
        elif file.suffix in USD_SUFFIXES:
            found = validate_usd(file, frames_of.get(rel))
        elif file.suffix == ".parquet":
            found = verify_parquet(file)
            if not found:
                import pyarrow.parquet as pq

                table_rows += pq.ParquetFile(str(file)).metadata.num_rows
        elif file.suffix == ".bvh":
            found = verify_bvh(file, frames_of.get(rel))
        elif file.suffix == ".glb":
            found = verify_glb(file, frames_of.get(rel))
        elif file.suffix == ".npz":
            found = verify_npz(file, frames_of.get(rel))
        elif rel == CROISSANT_FILE:
            found = _verify_croissant(release, file, manifest)
        elif file.suffix == ".json":
            found = _verify_json(file, schemas)
        elif rel == CARD_FILE:
            found = _verify_card(file)
        elif file.suffix == ".mp4":
            found = _verify_video(file)
        else:
            found = []
        problems.extend(_relative(p, file, rel) for p in found)
    if manifest is not None and table_rows and table_rows != manifest.frames:
        problems.append(f"{DATA_DIR}/: {table_rows} rows, the manifest says {manifest.frames} frames")
    return problems


def _known_schemas(release: Path, schema_dir: Path | None) -> dict[str, dict[str, Any]]:
    """Schemas by ``$id``: this code's, and the release's own where the code has none."""
    schemas = {s["$id"]: s for s in (message_json_schema(m) for m in MESSAGE_MODELS)}
    schemas[schema_id(RELEASE_MANIFEST_SCHEMA, RELEASE_MANIFEST_VERSION)] = release_manifest_schema()
    for folder in (release / SCHEMAS_DIR, schema_dir or DEFAULT_SCHEMA_DIR):
        for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                schema = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            if isinstance(schema, dict) and isinstance(schema.get("$id"), str):
                schemas.setdefault(schema["$id"], schema)
    return schemas


def _verify_json(path: Path, schemas: dict[str, dict[str, Any]]) -> list[str]:
    """Parse one JSON file and validate it against the schema its ``"$schema"`` names."""
    try:
        instance = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return [f"{path}: not valid JSON ({exc})"]
    if not isinstance(instance, dict) or "$schema" not in instance:
        return []
    name = instance["$schema"]
    if not isinstance(name, str):
        return [f"{path}: $schema is not a string"]
    metaschema = validator_for({"$schema": name}, default=None)
    if metaschema is not None:
        # The file is itself a JSON schema: check it, and that it is the code's for its $id.
        try:
            metaschema.check_schema(instance)
        except jsonschema.SchemaError as exc:
            return [f"{path}: invalid JSON schema: {exc.message}"]
        ours = schemas.get(instance.get("$id", ""))
        if ours is not None and ours != instance:
            return [f"{path}: differs from the schema {instance['$id']} this code publishes"]
        return []
    schema = schemas.get(name)
    if schema is None:
        return [f"{path}: schema {name!r} unknown"]
    cls = validator_for(schema, default=jsonschema.Draft202012Validator)
    return [
        f"{path}: {'/'.join(map(str, error.absolute_path)) or '<root>'}: {error.message}"
        for error in cls(schema).iter_errors(instance)
    ]


def _verify_croissant(release: Path, path: Path, manifest: ReleaseManifest | None) -> list[str]:
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        return [f"{path}: not valid JSON ({exc})"]
    problems = croissant_problems(path)
    for item in document.get("distribution", []):
        if item.get("@type") != "cr:FileObject":
            continue
        target = release / str(item.get("contentUrl", ""))
        if not target.is_file():
            problems.append(f"{path}: distribution names a missing file {item.get('contentUrl')}")
        elif item.get("sha256") != sha256_file(target):
            problems.append(f"{path}: sha256 of {item.get('contentUrl')} differs from the file")
    return problems


def _verify_card(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8", errors="replace")
    if not text.startswith("---\n") or "\n---\n" not in text[4:]:
        return [f"{path}: no front matter"]
    try:
        front = yaml.safe_load(text[4:text.index("\n---\n", 4)])
    except yaml.YAMLError as exc:
        return [f"{path}: front matter does not parse ({exc})"]
    if not isinstance(front, dict) or "license" not in front or "configs" not in front:
        return [f"{path}: front matter lacks license or configs"]
    return []


def _verify_video(path: Path) -> list[str]:
    import av

    try:
        with av.open(str(path)) as container:
            if len(container.streams.audio):
                return [f"{path}: has an audio stream"]
            if not container.streams.video:
                return [f"{path}: no video stream"]
    except (av.FFmpegError, OSError) as exc:
        return [f"{path}: unreadable video ({exc})"]
    return []
