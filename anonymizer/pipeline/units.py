"""Units of work: one stage on one clip, as a picklable spec and the function that runs it."""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from anonymizer.core.artifacts import StageStore
from anonymizer.core.codeversion import code_version
from anonymizer.core.errors import AnonymizerError, StageError

# Stage name -> module with run(spec, folder, progress) -> summary dict. The module is also where
# the walk that derives the stage's code version starts (anonymizer.core.codeversion).
STAGE_MODULES = {
    "ingest": "anonymizer.ingest.stage",
    "keypoints": "anonymizer.keypoints.stage",
    "track": "anonymizer.track.stage",
    "fit": "anonymizer.fit.stage",
    "render": "anonymizer.render.stage",
    "audit": "anonymizer.audit.stage",
    "package": "anonymizer.package.stage",
}


def stage_module(stage: str):
    return importlib.import_module(STAGE_MODULES[stage])


def stage_code_version(stage: str) -> str:
    """``<package version>/<digest>`` of the code a stage's results come from: its module, the
    ``anonymizer`` modules it imports and the versions of the distributions they import."""
    return code_version(STAGE_MODULES[stage])


@dataclass(frozen=True)
class UnitSpec:
    """Everything one unit needs. The source path and secret live only in memory: they are
    never written into the unit's output, its manifest or its key."""

    stage: str
    key: str
    clip_id: str
    code_version: str
    config: BaseModel
    pipeline: BaseModel
    store_root: Path
    inputs: dict[str, str]  # stage -> key of the outputs read, e.g. "fit"; "shapes" for render and package
    source: Path | None = field(default=None, repr=False)
    secret: bytes | None = field(default=None, repr=False)
    extras: dict[str, Any] = field(default_factory=dict, repr=False)  # in-memory inputs, e.g. scale cues

    def input_dir(self, stage: str) -> Path:
        return StageStore(self.store_root).path(stage, self.inputs[stage])


def execute_unit(spec: UnitSpec, progress) -> dict[str, Any]:
    """Run one unit into ``<key>.incomplete/`` and seal it; return its summary."""
    module = stage_module(spec.stage)
    store = StageStore(spec.store_root)
    try:
        with store.writing(
            spec.stage,
            spec.key,
            code_version=spec.code_version,
            unit=spec.clip_id,
            inputs=sorted(spec.inputs.values()),
            config=spec.config.model_dump(mode="json"),
        ) as writer:
            writer.summary = module.run(spec, writer.folder, progress) or {}
    except AnonymizerError:
        raise
    except Exception as exc:  # noqa: BLE001 - one clear line per failed unit, not a traceback
        raise StageError(spec.stage, spec.clip_id, f"{type(exc).__name__}: {exc}") from exc
    return writer.summary
