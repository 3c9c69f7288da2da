"""The committed schemas are the ones the code generates, and records validate against them."""

from __future__ import annotations

import json
from pathlib import Path

from anonymizer.core.records import ClipInfo, SourceKind
from anonymizer.package.messages import MESSAGE_MODELS, message_json_schema
from anonymizer.pipeline.config import PipelineConfig, load_pipeline
from anonymizer.pipeline.schemas import schema_path, validate_record, write_schemas

REPO = Path(__file__).resolve().parents[2]
SCHEMAS = REPO / "schemas"


def test_committed_schemas_match_the_code():
    changed = write_schemas(SCHEMAS, check=True)
    assert changed == [], f"run `anonymizer schemas` to regenerate: {changed}"


def test_message_schemas_equal_those_embedded_in_shards():
    for model in MESSAGE_MODELS:
        committed = json.loads(schema_path(SCHEMAS, model.SCHEMA_NAME).read_text())
        assert committed == message_json_schema(model)


def test_a_record_validates_and_a_broken_one_does_not():
    clip = ClipInfo(clip_id="c0123", kind=SourceKind.VIDEO, fps=25, width=64, height=48, n_frames=3, duration_s=0.12)
    payload = clip.model_dump(mode="json")
    assert validate_record("clip-info", payload, SCHEMAS) == []
    payload["fps"] = -1
    payload["source_name"] = "kid.mp4"
    problems = validate_record("clip-info", payload, SCHEMAS)
    assert any("fps" in p for p in problems) and any("source_name" in p for p in problems)


def test_shipped_pipelines_load():
    for path in sorted((REPO / "pipelines").glob("*.toml")):
        assert isinstance(load_pipeline(path), PipelineConfig)
