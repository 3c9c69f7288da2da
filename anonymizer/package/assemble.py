"""Assemble the release folder from every clip's package output."""

from __future__ import annotations

import json
import re
from typing import Iterable
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from anonymizer.core.artifacts import StageStore
from anonymizer.core.codeversion import code_version
from anonymizer.core.hashing import canonical_json, sha256_bytes, sha256_file
from anonymizer.detect.config import DetectorKind
from anonymizer.package.card import TEMPLATE_DIR, RunFacts, template_files
from anonymizer.package.config import GateCheck
from anonymizer.package.errors import ReleaseError
from anonymizer.package.messages import SessionDocument, parse_document
from anonymizer.package.release import PackagedSession, build_release, built_date, publication_date
from anonymizer.package.stage import CLIPS_DIR, PARTS_DIR, SESSIONS_DIR, SUBJECTS_DIR
from anonymizer.render.stage import VIDEO_FILE


def packaged_sessions(folder: Path, summary: dict) -> list[PackagedSession]:
    """The sessions one package-stage output holds, with the gate checks waived for each."""
    from anonymizer.package.mcap_shard import read_subject_message

    waived = summary.get("waived", {})
    sessions = []
    for path in sorted((folder / SESSIONS_DIR).glob("*/*.json")):
        subject_id = path.parent.name
        try:
            document = parse_document(SessionDocument, json.loads(path.read_text(encoding="utf-8")))
        except ValueError as exc:
            raise ReleaseError(f"unreadable session document ({exc})", str(path)) from exc
        subject_dir = folder / SUBJECTS_DIR / subject_id
        files = {fmt: subject_dir / name for fmt, name in document.files.items()}
        subject = read_subject_message(files["mcap"])
        video = folder / CLIPS_DIR / document.session_id / VIDEO_FILE
        sessions.append(PackagedSession(
            subject_id=subject_id,
            document=document,
            body_model=subject.body_model,
            pose_bones=tuple(subject.pose_bones),
            keypoint_names=tuple(subject.keypoint_names),
            files=files,
            table_part=folder / PARTS_DIR / subject_id / f"{document.session_id}.parquet",
            video=video if video.is_file() else None,
            waived=tuple(GateCheck(c) for c in waived.get(subject_id, [])),
        ))
    return sessions


def model_name(path: Path) -> str:
    """A model file's name for the documents: its stem, never the folder it lies in (a path can
    name a person or a place), with anything but letters, digits and ``._+-`` as ``_``."""
    return re.sub(r"[^A-Za-z0-9._+-]", "_", Path(path).stem) or "unnamed"


def run_facts(config, flags: Iterable[str] | None = None) -> RunFacts:
    """What the card states of the run beyond its sessions: the ``[keypoints]`` detector (with the
    ONNX models' names where ``onnx-topdown`` ran), the gates switched off with their reasons and
    ``flags``, the full audit report's (:attr:`~anonymizer.audit.records.RunReport.flags`; None
    where no full audit built the release)."""
    keypoints = config.keypoints
    onnx = keypoints.onnx if keypoints.detector is DetectorKind.ONNX_TOPDOWN else None
    return RunFacts(
        detector=keypoints.detector.value,
        detector_models=(model_name(onnx.detector_model), model_name(onnx.pose_model)) if onnx is not None else (),
        audit_flags=tuple(flags) if flags is not None else None,
        switched_off=tuple(sorted((g.value, r) for g, r in config.audit.gates.switched_off.items())),
    )


# A build key is the hash of the release's data (these many hex digits) followed by the hash of
# what its documents state of the run (:class:`RunFacts`).
CONTENT_KEY_CHARS = 16


def release_build_key(config, package_keys: dict[str, str], admitted: set[str] | None = None, facts: RunFacts | None = None) -> str:
    """Hash of what a release is made of: code, package config (with a configured publication
    date), package outputs, templates and the subjects the report admits (its first
    :data:`CONTENT_KEY_CHARS` digits), then of what the card states of the run
    (``facts``, else :func:`run_facts` without flags: the detector, the gates switched off, the
    audit's flags). Not the day it is built on: a release whose content part is unchanged keeps
    the date it states (:func:`~anonymizer.package.release.publication_date`), so the card that
    ``anonymizer run`` writes (no flags known) and the one the full audit writes over it share it."""
    templates = [(p.relative_to(TEMPLATE_DIR).as_posix(), sha256_file(p)) for p in template_files()]
    content = sha256_bytes(canonical_json({
        "code_version": code_version(__name__),  # this module and the package stage it reads
        "config": config.package,
        "packages": sorted(package_keys.items()),
        "templates": templates,
        "admitted": sorted(admitted) if admitted is not None else None,
    }))
    stated = sha256_bytes(canonical_json((facts or run_facts(config)).key()))
    return content[:CONTENT_KEY_CHARS] + stated[: 24 - CONTENT_KEY_CHARS]


def card_config(config):
    """The package config the card is written from: with gates switched off, the card's
    limitations say which and why, ahead of the configured (or template) text."""
    from anonymizer.package.card import CARD_DEFAULTS

    off = config.audit.gates.switched_off
    if not off:
        return config.package
    card = config.package.card
    limitations = card.limitations or json.loads((TEMPLATE_DIR / CARD_DEFAULTS).read_text(encoding="utf-8"))["limitations"]
    named = "; ".join(f"{g.value.replace('_', ' ')}: {r}" for g, r in sorted(off.items(), key=lambda i: i[0].value))
    note = f"Release gates switched off by the steward, so the released subjects were not checked for them ({named})."
    return config.package.model_copy(update={"card": card.model_copy(update={"limitations": f"{note} {limitations}"})})


def assemble_release(
    config,
    store: StageStore,
    keys: dict[str, dict[str, str]],
    final: Path,
    signing_key: Ed25519PrivateKey,
    admitted: set[str] | None = None,
    withheld: Iterable[str] = (),
    flags: Iterable[str] | None = None,
) -> Path | None:
    """Build ``<final>/<dataset name>/<version>/`` from every clip's package output.

    ``final`` is the run's release root (``OUT/release``); ``signing_key`` the steward's
    (:func:`~anonymizer.package.signing.release_signing_key`), which signs the manifest. Returns
    the release folder, or None when no subject passed the gate. A rebuild from the same package outputs, config and
    templates leaves the release untouched. ``admitted``: the subjects the run's report releases
    (:func:`anonymizer.audit.report.released_subjects`); a packaged session of anyone else is left
    out. None admits every packaged session. ``withheld``: the sources' names, metadata and
    timestamps, none of which the release may state as its date
    (:func:`~anonymizer.package.release.publication_date`). ``flags``: the full audit report's
    (:attr:`~anonymizer.audit.records.RunReport.flags`), which the card lists under its known
    risks; None where no full audit decided the release (the card then says none are known).
    """
    sessions: list[PackagedSession] = []
    package_keys = {}
    for clip_id, clip_keys in sorted(keys.items()):
        manifest = store.load("package", clip_keys["package"])
        if manifest is None:
            raise ReleaseError(f"package output of clip {clip_id} is missing or incomplete")
        package_keys[clip_id] = clip_keys["package"]
        packaged = packaged_sessions(store.path("package", clip_keys["package"]), manifest.summary)
        sessions.extend(s for s in packaged if admitted is None or s.subject_id in admitted)
    facts = run_facts(config, flags)
    build = release_build_key(config, package_keys, admitted, facts)
    built, published = built_date(Path(final), card_config(config), build, CONTENT_KEY_CHARS)
    if sessions and not built:
        published = publication_date(config.package, withheld)
    return build_release(
        card_config(config), sessions, Path(final), build=build, signing_key=signing_key, shape_mitigation=config.audit.reid,
        date_published=published, facts=facts,
    )
