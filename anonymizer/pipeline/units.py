"""Units of work: the stage modules, and the function that runs one :class:`~anonymizer.core.stage.Unit` of one."""

from __future__ import annotations

import importlib
from typing import Any

from anonymizer.core.artifacts import StageStore
from anonymizer.core.codeversion import code_version
from anonymizer.core.errors import AnonymizerError, StageError
from anonymizer.core.stage import Unit

# Stage name -> module with its declaration STAGE (anonymizer.core.stage.Stage) and
# run(unit, folder, progress) -> summary dict (a run-level stage's run also takes every clip's
# input, see anonymizer.shapes.stage). The module is also where the walk that derives the stage's
# code version starts (anonymizer.core.codeversion).
STAGE_MODULES = {
    "ingest": "anonymizer.ingest.stage",
    "keypoints": "anonymizer.keypoints.stage",
    "track": "anonymizer.track.stage",
    "fit": "anonymizer.fit.stage",
    "shapes": "anonymizer.shapes.stage",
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


def execute_unit(spec: Unit, progress) -> dict[str, Any]:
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
