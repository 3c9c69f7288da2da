"""The versioned JSON Schemas of every record, manifest and report, generated from the models.

``schemas/<name>-<version>.schema.json`` is written by ``anonymizer schemas`` and checked by a
test, so code and schema cannot drift apart. A schema's version changes when its model does.
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel

SCHEMA_BASE = "https://anonymizer.invalid/schemas"


def registry() -> dict[str, tuple[str, type[BaseModel]]]:
    """Schema name -> (version, model)."""
    from anonymizer.audit.records import REPORT_VERSION, ClipAudit, RunReport
    from anonymizer.core.artifacts import STAGE_MANIFEST_VERSION, StageManifest
    from anonymizer.core import records
    from anonymizer.package import messages
    from anonymizer.package.release import RELEASE_MANIFEST_VERSION, ReleaseManifest
    from anonymizer.pipeline.config import PipelineConfig
    from anonymizer.shapes.records import RELEASED_SHAPES_VERSION, ReleasedShapes

    entries: dict[str, tuple[str, type[BaseModel]]] = {
        "clip-info": ("1.0.0", records.ClipInfo),
        "camera": ("1.0.0", records.Camera),
        "frame-detections": ("1.0.0", records.FrameDetections),
        "tracked-frame": ("1.0.0", records.TrackedFrame),
        "fit-frame": ("1.0.0", records.FitFrame),
        "fit-track": ("1.0.0", records.FitTrack),
        "stage-manifest": (STAGE_MANIFEST_VERSION, StageManifest),
        "release-manifest": (RELEASE_MANIFEST_VERSION, ReleaseManifest),
        "clip-audit": (REPORT_VERSION, ClipAudit),
        "audit-report": (REPORT_VERSION, RunReport),
        "released-shapes": (RELEASED_SHAPES_VERSION, ReleasedShapes),
        "pipeline-config": ("1.0.0", PipelineConfig),
    }
    for model in messages.MESSAGE_MODELS:
        entries[model.SCHEMA_NAME] = (model.SCHEMA_VERSION, model)
    return entries


def schema_of(name: str) -> dict:
    from anonymizer.package.messages import MESSAGE_MODELS, message_json_schema

    version, model = registry()[name]
    if model in MESSAGE_MODELS:
        return message_json_schema(model)  # the very schema embedded in every MCAP shard
    schema = model.model_json_schema()
    schema["$id"] = f"{SCHEMA_BASE}/{name}/{version}"
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema.setdefault("title", name)
    return schema


def schema_path(folder: Path, name: str) -> Path:
    version, _ = registry()[name]
    return folder / f"{name}-{version}.schema.json"


def write_schemas(folder: Path, check: bool = False) -> list[str]:
    """Write every schema (or only compare when ``check``); return the names that differ."""
    changed = []
    folder.mkdir(parents=True, exist_ok=True)
    for name in sorted(registry()):
        text = json.dumps(schema_of(name), indent=2, sort_keys=True) + "\n"
        path = schema_path(folder, name)
        if not path.is_file() or path.read_text(encoding="utf-8") != text:
            changed.append(name)
            if not check:
                path.write_text(text, encoding="utf-8")
    return changed


def validate_record(name: str, payload: dict, folder: Path) -> list[str]:
    """Validate a JSON payload against the committed schema ``name``; list every problem."""
    import jsonschema

    schema = json.loads(schema_path(folder, name).read_text(encoding="utf-8"))
    validator = jsonschema.Draft202012Validator(schema)
    return [f"{'/'.join(str(p) for p in e.absolute_path) or '(root)'}: {e.message}" for e in validator.iter_errors(payload)]
