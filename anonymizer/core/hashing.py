"""Canonical JSON, file digests and stage keys.

A stage's key is the hash of its name, its code version, the canonical JSON of its config and
the keys or digests of its inputs: equal keys mean equal work, so a stage whose key already has a
complete output is skipped.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Iterable

from pydantic import BaseModel

_CHUNK = 1 << 20


def _normalise(obj: Any) -> Any:
    if isinstance(obj, BaseModel):
        return _normalise(obj.model_dump(mode="json"))
    if isinstance(obj, dict):
        return {str(k): _normalise(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_normalise(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ValueError("canonical JSON cannot hold NaN or infinity")
    if isinstance(obj, Path):
        return str(obj)
    return obj


def canonical_json(obj: Any) -> bytes:
    """Deterministic JSON bytes: sorted keys, no whitespace, UTF-8."""
    return json.dumps(
        _normalise(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode("utf-8")


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB chunks so memory stays flat."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def stage_key(stage: str, code_version: str, config: Any, inputs: Iterable[str]) -> str:
    """Key of one unit of a stage: 24 hex digits of SHA-256 over its identity."""
    payload = canonical_json(
        {"stage": stage, "code_version": code_version, "config": config, "inputs": list(inputs)}
    )
    return sha256_bytes(payload)[:24]
