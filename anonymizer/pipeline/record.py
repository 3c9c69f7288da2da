"""The steward's files a run used, kept so that later commands need not be told them again.

``anonymizer run`` and ``anonymizer audit`` (which runs the pipeline too, and may be the first
command on an output folder) record the ``--camera``, ``--roster`` and ``--overrides-dir`` they
ran with (absolute paths) in ``<private-dir>/runs/<digest of the output folder>.json``; a later
``anonymizer audit`` of the same ``--out`` reads them back where it is not given them. The record
names the steward's files, so it lives in the private folder, never under ``--out``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from pydantic import BaseModel, ConfigDict, ValidationError

from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.hashing import sha256_bytes

logger = logging.getLogger(__name__)

RUNS_DIR = "runs"


class RunRecord(BaseModel):
    """What one output folder's last run (or audit) was given beyond its pipeline and inputs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    out_dir: Path
    camera: Path | None = None
    roster: Path | None = None
    overrides_dir: Path | None = None


def record_path(private_dir: Path, out_dir: Path) -> Path:
    digest = sha256_bytes(str(Path(out_dir).resolve()).encode("utf-8"))[:16]
    return Path(private_dir) / RUNS_DIR / f"{digest}.json"


def _absolute(path: Path | None) -> Path | None:
    return Path(path).resolve() if path is not None else None


def write_run_record(private_dir: Path, out_dir: Path, *, camera: Path | None, roster: Path | None, overrides_dir: Path | None) -> Path:
    record = RunRecord(out_dir=Path(out_dir).resolve(), camera=_absolute(camera), roster=_absolute(roster), overrides_dir=_absolute(overrides_dir))
    path = record_path(private_dir, out_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, record)
    return path


def read_run_record(private_dir: Path, out_dir: Path) -> RunRecord | None:
    """The record of ``out_dir``'s last run, or None (no run recorded, or an unreadable record)."""
    path = record_path(private_dir, out_dir)
    try:
        return RunRecord.model_validate(json.loads(path.read_text(encoding="utf-8")))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, ValidationError) as exc:
        logger.warning("%s: the run record cannot be read (%s); give --camera, --roster and --overrides-dir again", path, exc)
        return None
