"""The re-identification mitigation: how shape is generalised before release.

It is configured under ``[audit.reid]`` (the audit measures what it leaves), but applied by the
shapes stage, so the stage owns the model and the audit composes it.
"""

from __future__ import annotations

from enum import Enum

from pydantic import BaseModel, ConfigDict, Field


class Mitigation(str, Enum):
    NONE = "none"
    AGE_BAND = "age_band"  # snap shape to its age band's template, round height
    K_ANONYMOUS = "k_anonymous"  # replace shape by the centroid of a cluster of at least k subjects


class ReidConfig(BaseModel):
    """The shape generalisation the release applies against re-identification.

    Not only measured: the run computes every track's released shape from it once, after the
    fit (the shapes stage, :mod:`anonymizer.shapes`), and the mesh video, every shard, the released
    height and joints, the card and the manifest hold that shape. The audit's linkage attack
    "after mitigation" runs on those very shapes. ``none`` releases the fitted shapes.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    mitigation: Mitigation = Mitigation.AGE_BAND
    k: int = Field(3, ge=2, description="cluster size of k-anonymous clustering")
    age_bands_years: tuple[float, ...] = Field(
        (0.0, 1.0, 3.0, 6.0, 10.0, 14.0, 18.0, 65.0), min_length=2, description="band edges, years"
    )
    height_round_cm: float = Field(5.0, gt=0, description="heights are rounded to this step")
