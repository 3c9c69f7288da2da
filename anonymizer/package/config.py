"""Configuration of the package stage and of the release it assembles."""

from __future__ import annotations

import datetime
from enum import Enum

from pydantic import BaseModel, ConfigDict, Field, model_validator


class GateCheck(str, Enum):
    """A check of the release gate (see :mod:`anonymizer.package.gate`)."""

    CONSENT = "consent"
    AUDIT = "audit"
    ROLE = "role"


class CardConfig(BaseModel):
    """Texts of the dataset card and Croissant metadata; unset ones take the templates' defaults."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    description: str | None = Field(None, description="what the dataset is, one paragraph")
    data_collection: str | None = Field(None, description="how the source videos were recorded and consented")
    personal_information: str | None = Field(None, description="what personal or sensitive information remains")
    limitations: str | None = Field(None, description="known limitations of the data")
    biases: str | None = Field(None, description="known biases of the data")
    use_cases: str | None = Field(None, description="intended and out-of-scope uses")
    citation: str | None = Field(None, description="BibTeX to cite the dataset")


class PackageConfig(BaseModel):
    """What goes into each subject's shards and the release."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dataset_name: str = Field("anonymized-dataset", pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
    version: str = Field("1.0.0", pattern=r"^[0-9]+\.[0-9]+\.[0-9]+$", description="release version")
    license: str = Field(
        "other",
        pattern=r"^[a-z0-9][a-z0-9.-]*$",
        description="Hugging Face licence id of the data; 'other' points to the release's LICENSE.md",
    )
    include_mesh_video: bool = Field(True, description="ship each clip's rendered mesh video")
    usd: bool = Field(True, description="write a UsdSkel file per subject and session")
    bvh: bool = Field(True, description="write a BVH skeleton animation per subject and session")
    gltf: bool = Field(True, description="write a skinned, animated GLB per subject and session")
    mcap_mesh: bool = Field(
        True,
        description="the MCAP scene also carries the body mesh posed in every frame (Foxglove does not play a GLB's "
        "skinning): about 110 kB a frame for anny against 1.7 kB without; needs a mesh in the rig (anny, or smpl-a "
        "with embed_licensed_mesh)",
    )
    embed_licensed_mesh: bool = Field(
        False,
        description="smpl-a: USD and glTF also carry the shaped SMPL mesh, skin and pose correctives, which SMPL's "
        "licence may forbid redistributing; off: skeleton and animation only (anny always carries its CC0 mesh)",
    )
    pose_corrective_components: int = Field(
        207, ge=0, le=207,
        description="smpl-a with embed_licensed_mesh: pose-corrective blend shapes / morph targets; 207 is SMPL-A "
        "exactly (~17 MB a file), fewer keep the leading principal directions of posedirs, 0 none",
    )
    parquet_rows_per_shard: int = Field(250_000, gt=0, description="rows per data/<split>-k-of-n.parquet")
    split: str = Field("train", pattern=r"^[a-z][a-z0-9_]*$", description="split name of the Parquet shards")
    gate_overrides: tuple[GateCheck, ...] = Field(
        (), description="release-gate checks to waive; written into the release manifest"
    )
    override_reason: str | None = Field(None, description="why the overrides are justified (required with them)")
    card: CardConfig = CardConfig()
    date_published: datetime.date | None = Field(
        None,
        description="publication date the Croissant metadata and card state; unset: the UTC day the release is built "
        "(kept while its content is unchanged; none where that day is a source's recording, file or metadata date)",
    )
    homepage: str | None = Field(
        None, pattern=r"^https://", description="where the release is published (e.g. its Hugging Face dataset page); unset: no URL is stated"
    )
    gated: bool = Field(
        True, description="the Hugging Face card asks for access (gated dataset with an access form): the default for data of children"
    )

    @model_validator(mode="after")
    def _overrides_need_a_reason(self) -> PackageConfig:
        if self.gate_overrides and not (self.override_reason or "").strip():
            raise ValueError("gate_overrides need an override_reason")
        if len(set(self.gate_overrides)) != len(self.gate_overrides):
            raise ValueError("gate_overrides lists a check twice")
        return self
