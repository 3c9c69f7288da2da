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
    SHAPES = "shapes"  # one run-level unit: the released shape of every fitted track
    RENDER = "render"
    AUDIT = "audit"
    PACKAGE = "package"


STAGE_ORDER: tuple[StageName, ...] = tuple(StageName)


# Stages that run on a GPU when the fit's device is CUDA: the fit's optimisation and the render's
# rasterisation. The others decode, detect (MediaPipe runs on CPU here), track and write files.
GPU_STAGES = frozenset({StageName.FIT, StageName.RENDER})


class StageResources(BaseModel):
    """What one unit of a stage holds on a Ray node while it runs; unset fields take defaults."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    num_cpus: float | None = Field(None, gt=0, description="CPUs (and compute threads) of one unit; default threads_per_worker")
    num_gpus: float | None = Field(
        None, ge=0, description="GPUs of one unit; default 1 for fit and render when fit.device is CUDA, else 0"
    )
    memory_mb: int | None = Field(None, gt=0, description="memory Ray reserves for one unit on its node")
    custom: dict[str, float] = Field(
        default_factory=dict, description="custom Ray resources of one unit, by name (a node started with --resources offers them)"
    )


class ExecutorConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["inline", "process", "ray"] = Field(
        "process", description="inline runs units in the driver, process in local worker processes, ray on a Ray cluster"
    )
    workers: int = Field(1, ge=1, description="process: worker processes (fitted to the usable CPUs)")
    threads_per_worker: int = Field(
        2, ge=1, description="compute threads in each worker, at most the CPUs it really has (affinity, cgroup quota)"
    )
    address: str = Field(
        "",
        description="ray: the cluster to join ('auto', 'head:6379', 'ray://head:10001'); empty: RAY_ADDRESS, a cluster on this machine, else a new one here",
    )
    resources: dict[StageName, StageResources] = Field(default_factory=dict, description="ray: what one unit of each stage holds")
    max_retries: int = Field(3, ge=0, description="ray: runs again of a unit whose worker or node died")

    def resources_for(self, stage: StageName, device: str = "cpu") -> dict:
        """Ray task options of one unit of ``stage`` (``device``: the fit's torch device)."""
        declared = self.resources.get(stage, StageResources())
        gpus = declared.num_gpus
        if gpus is None:
            gpus = 1.0 if stage in GPU_STAGES and device.startswith("cuda") else 0.0
        options: dict = {"num_cpus": declared.num_cpus or float(self.threads_per_worker), "num_gpus": gpus}
        if declared.custom:
            options["resources"] = dict(declared.custom)
        if declared.memory_mb is not None:
            options["memory"] = declared.memory_mb * 1024 * 1024
        return options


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
        if stage is StageName.SHAPES:
            return self.audit.reid  # configured beside the audit that measures what it leaves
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
