"""The records of the shapes stage: the shape each fitted track is released with."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from anonymizer.shapes.config import ReidConfig

RELEASED_SHAPES_VERSION = "1.0.0"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class ReleasedShape(_Frozen):
    """The shape one fitted track is released with (see :mod:`anonymizer.shapes.mitigation`)."""

    clip_id: str = Field(description="pseudonymous clip id")
    track_id: int = Field(ge=0)
    subject_id: str = Field(description="pseudonymous subject id")
    body_model: str
    generalised: bool = Field(description="False when the fitted shape is released unchanged (mitigation none)")
    phenotype: dict[str, float] = Field(description="body-model shape parameters of the release")
    height_m: float = Field(gt=0, description="rest-pose standing height of the released phenotype, metres")
    height_sd_m: float | None = Field(
        description="one-SD uncertainty of the fitted height; None when generalised (it would describe the fitted shape)"
    )
    age_years: float | None = Field(description="age the released phenotype's age parameter stands for")


class ReleasedShapes(_Frozen):
    """``shapes.json`` of the run-level ``shapes`` output: every fitted track's released shape."""

    shapes_version: str = RELEASED_SHAPES_VERSION
    mitigation: ReidConfig = Field(description="the generalisation applied")
    fit_keys: list[str] = Field(description="keys of the fit outputs the shapes were computed from, sorted")
    shapes: list[ReleasedShape] = Field(description="sorted by clip id, then track id")

    def for_clip(self, clip_id: str) -> dict[int, ReleasedShape]:
        """Track id -> released shape, of one clip."""
        return {s.track_id: s for s in self.shapes if s.clip_id == clip_id}
