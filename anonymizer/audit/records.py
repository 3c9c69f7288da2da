"""Records of the audit: per track, per clip, and the run report."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

REPORT_VERSION = "1.0.0"


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class TrackAudit(_Frozen):
    track_id: int
    subject_id: str
    frames_compared: int = Field(description="frames where the original had this track")
    redetected_fraction: float = Field(ge=0, le=1, description="share of those frames where the mesh video's person was found")
    pck_005: float = Field(ge=0, le=1, description="PCK@0.05 of the larger side of the original 2D box")
    pck_010: float = Field(ge=0, le=1, description="PCK@0.1 of the larger side of the original 2D box")
    passed: bool


class ClipAudit(_Frozen):
    clip_id: str
    frames: int
    tracks: list[TrackAudit]
    mesh_video_audio_streams: int = Field(ge=0)
    mesh_video_codec: str
    passed: bool


class LeakFinding(_Frozen):
    file: str = Field(description="path relative to the output folder")
    what: str = Field(description="kind of identifying text found (never the text itself)")


class PrivacyAudit(_Frozen):
    scanned_files: int
    scanned_bytes: int
    findings: list[LeakFinding]
    audio_streams_in_outputs: int
    passed: bool


class RunReport(_Frozen):
    """The JSON audit report of one run."""

    report_version: str = REPORT_VERSION
    pipeline: str
    clips: list[ClipAudit]
    failed_inputs: int = Field(ge=0, description="inputs that failed a stage (named only on the steward's terminal)")
    privacy: PrivacyAudit
    passed: bool
