"""Configuration of the ingest stage."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class IngestConfig(BaseModel):
    """How sources are read."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    image_folder_fps: float = Field(
        default=1.0, gt=0, description="frames per second given to a folder of images"
    )
    max_frames: int | None = Field(
        default=None, ge=1, description="read at most this many frames (previews, tests)"
    )
