"""Configuration of the package stage."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class PackageConfig(BaseModel):
    """What goes into each subject's shards."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dataset_name: str = Field("anonymized-dataset", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    include_mesh_video: bool = Field(True, description="ship each clip's rendered mesh video")
    usd: bool = Field(True, description="write a USD animated mesh per subject and clip")
