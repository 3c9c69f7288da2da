"""The pipeline config: one frozen model composed of every stage's, loaded from TOML.

This is the project's only config system. Stage configs live beside their stages; this module
composes them, so that ``anonymizer.core`` stays free of stage imports.
"""

from __future__ import annotations

import tomllib
from enum import Enum
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anonymizer.audit.config import AuditConfig
from anonymizer.core.errors import ConfigError, format_validation_error
from anonymizer.fit.config import FitConfig
from anonymizer.ingest.config import IngestConfig
from anonymizer.keypoints.config import KeypointsConfig
from anonymizer.package.config import PackageConfig
from anonymizer.render.config import RenderConfig
from anonymizer.track.config import TrackConfig


class StageName(str, Enum):
    INGEST = "ingest"
    KEYPOINTS = "keypoints"
    TRACK = "track"
    FIT = "fit"
    RENDER = "render"
    AUDIT = "audit"
    PACKAGE = "package"


STAGE_ORDER: tuple[StageName, ...] = tuple(StageName)


class ExecutorConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["inline", "process"] = Field("process", description="inline runs units in the driver")
    workers: int = Field(1, ge=1, description="worker processes")
    threads_per_worker: int = Field(2, ge=1, description="torch threads in each worker")


class PipelineConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = "aionhmr-anny-default"
    config_version: Literal[1] = 1
    executor: ExecutorConfig = ExecutorConfig()
    ingest: IngestConfig = IngestConfig()
    keypoints: KeypointsConfig = KeypointsConfig()
    track: TrackConfig = TrackConfig()
    fit: FitConfig = FitConfig()
    render: RenderConfig = RenderConfig()
    audit: AuditConfig = AuditConfig()
    package: PackageConfig = PackageConfig()

    def stage_config(self, stage: StageName) -> BaseModel:
        return getattr(self, stage.value)


def load_pipeline(path: str | Path) -> PipelineConfig:
    """Read and validate a pipeline TOML file; every problem is reported with its path."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read the pipeline file ({exc.strerror})", path) from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML ({exc})", path) from exc
    try:
        return PipelineConfig.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc), path) from exc
