"""Records of the audit: per track, per clip, per subject and action, and the run report.

No record holds a source name, path, pixel or the steward's person labels: subjects appear under
their pseudonymous ids, actions under the steward's action labels.
"""

from __future__ import annotations

from enum import Enum

from pydantic import BaseModel, ConfigDict, Field

from anonymizer.shapes.records import RELEASED_SHAPES_VERSION, ReleasedShape, ReleasedShapes  # noqa: F401 - part of the report's vocabulary

REPORT_VERSION = "2.2.0"  # 2.1.0: release section, switched-off gates, stand-ins, flags; 2.2.0: a clip's redetect_every


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class TrackAudit(_Frozen):
    track_id: int
    subject_id: str
    frames_compared: int = Field(description="frames where the original had this track")
    redetected_fraction: float = Field(ge=0, le=1, description="share of those frames where the mesh video's person was found")
    pck_005: float = Field(
        ge=0, le=1, description="mesh-video agreement at 0.05 of the box's larger side: keypoints re-detected on the mesh "
        "video against the detections the fit was fitted to (the render against the fit, not accuracy)"
    )
    pck_010: float = Field(
        ge=0, le=1, description="mesh-video agreement at 0.1 of the box's larger side: keypoints re-detected on the mesh "
        "video against the detections the fit was fitted to (the render against the fit, not accuracy)"
    )
    pck_010_by_group: dict[str, float | None] = Field(
        default_factory=dict, description="mesh-video agreement at 0.1 per joint group (None: not measured, the original never saw the group)"
    )
    angle_correlation: dict[str, float | None] = Field(
        default_factory=dict,
        description="Pearson correlation of each limb's joint-angle time series, detections the fit was fitted to vs "
        "re-detected on the mesh video (None: not measured, too few frames or no motion; never the same as r = 0)",
    )
    passed: bool


class PixelLeakAudit(_Frozen):
    """Every rendered frame against the render model (background + mesh shading) and its source."""

    frames_checked: int = Field(ge=0)
    source_compared: bool = Field(description="every frame was compared with its source frame")
    worst_unexplained_fraction: float = Field(ge=0, le=1, description="largest share of a frame's pixels that are neither background nor mesh shading")
    worst_unexplained_region_px: int = Field(ge=0, description="largest connected patch of unexplained pixels in a frame")
    worst_source_similarity: float | None = Field(description="largest correlation of a frame's fine detail with its source frame's")
    failing_frames: list[int] = Field(description="indices of failing frames (first 50)")
    failing_frame_count: int = Field(ge=0)
    problems: list[str] = Field(default_factory=list)
    passed: bool


class ClipAudit(_Frozen):
    clip_id: str
    frames: int
    tracks: list[TrackAudit]
    mesh_video_audio_streams: int = Field(ge=0)
    mesh_video_codec: str
    pixel_leak: PixelLeakAudit
    redetect_every: int = Field(
        1, ge=1, description="the agreement with the fit was measured on frames 0, n, 2n, ... (1: every frame); the pixel-leak check saw every frame"
    )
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


class Interval(_Frozen):
    """A mean with its bootstrap 95 % interval."""

    mean: float
    low: float
    high: float
    n: int = Field(ge=0, description="scores behind the mean")


class Scenario(str, Enum):
    FLOOR = "different_action_different_child"
    SAME_ACTION_OTHER_CHILD = "same_action_different_child"
    SAME_CHILD = "same_action_same_child"  # an original against its reconstruction
    CEILING = "repeated_description"  # two descriptions of the same original


class ActionScores(_Frozen):
    """The four scenarios (similarity in %, 0-100) and the normalised preservation."""

    scenarios: dict[Scenario, Interval | None]
    normalised_preservation: Interval | None = Field(description="(same child - floor) / (ceiling - floor)")


class CallFailure(_Frozen):
    clip_id: str
    what: str = Field(description="which call failed, e.g. 'describe original', 'judge'")
    problem: str


class ActionPreservation(_Frozen):
    describer: str = Field(description="adapter/model")
    judge: str = Field(description="adapter/model")
    stand_ins: list[str] = Field(
        default_factory=list,
        description="adapters that are fakes or dry runs (no model): their scores measure nothing and the report cannot pass",
    )
    clips: int
    overall: ActionScores
    per_action: dict[str, ActionScores]
    per_clip_same_child: dict[str, float | None] = Field(description="clip id -> similarity of original and reconstruction, %")
    failures: list[CallFailure]
    complete: bool = Field(description="every description and score was obtained")


class LinkageResult(_Frozen):
    """Top-1 linkage across clips from one kind of feature."""

    features: str
    probes: int = Field(ge=0, description="tracks that had another clip of the same person to be linked to")
    top1: float | None = Field(description="share of probes whose nearest track in another clip is the same person")
    chance: float | None = Field(description="expected top-1 of a random guess")


class ReidAudit(_Frozen):
    mitigation: str
    before: list[LinkageResult]
    after: list[LinkageResult]
    kinematic_cost_mpjpe_mm: float | None = Field(description="mean 3D joint displacement the mitigation causes")
    kinematic_cost_pck_010: float | None = Field(description="PCK@0.1 of mitigated joints' projections minus the unmitigated ones'")
    reidentified_subjects: list[str] = Field(description="subjects linked to their other clip by some feature after mitigation")


class Gate(_Frozen):
    name: str
    value: float | None
    threshold: float
    comparison: str = Field(description="'>=' or '<='")
    passed: bool
    applies_to: str = Field(description="'run', a clip id or a subject id")


class SubjectAudit(_Frozen):
    subject_id: str
    clip_id: str
    action: str | None
    gates: list[Gate]
    passed: bool


class SwitchedOff(_Frozen):
    """A gate the pipeline switched off (``[audit.gates.switched_off]``), with its reason."""

    gate: str
    reason: str


class ReleaseEntry(_Frozen):
    """Whether one fitted subject is in the release, and what decided it.

    The release holds exactly the subjects whose entry says ``released``: the runner admits no
    other (:func:`anonymizer.audit.report.release_entries`).
    """

    subject_id: str
    clip_id: str
    released: bool
    decided_by: list[str] = Field(description="the failed gates or steward checks that kept the subject out (empty: released)")
    waived: list[str] = Field(default_factory=list, description="steward checks waived with the package's override_reason")


class ReportScope(str, Enum):
    PIPELINE = "pipeline"  # written by `anonymizer run`: mesh-video agreement, pixel and metadata checks
    FULL = "full"  # written by `anonymizer audit`: also action preservation and re-identification


class RunReport(_Frozen):
    """The JSON audit report of one run."""

    report_version: str = REPORT_VERSION
    pipeline: str
    scope: ReportScope = ReportScope.PIPELINE
    clips: list[ClipAudit]
    failed_inputs: int = Field(ge=0, description="inputs that failed a stage (named only on the steward's terminal)")
    privacy: PrivacyAudit
    action_preservation: ActionPreservation | None = None
    reidentification: ReidAudit | None = None
    subjects: list[SubjectAudit] = Field(default_factory=list)
    gates: list[Gate] = Field(default_factory=list, description="run-level gates")
    missing: list[str] = Field(default_factory=list, description="measurements the scope needs that are absent")
    complete: bool = Field(True, description="every measurement of the scope is present")
    release: list[ReleaseEntry] = Field(default_factory=list, description="every fitted subject: released or not, and why")
    switched_off: list[SwitchedOff] = Field(default_factory=list, description="gates switched off, with the reasons")
    stand_ins: list[str] = Field(
        default_factory=list, description="fake or dry-run adapters behind a measurement: the report can then never pass"
    )
    flags: list[str] = Field(default_factory=list, description="findings a reviewer must see (e.g. a mitigation that raised re-identification)")
    passed: bool

    @property
    def decision(self) -> str:
        """PASS, FAIL, INCOMPLETE, or DRY RUN when a fake adapter measured something."""
        if self.stand_ins:
            return "DRY RUN"
        if self.passed:
            return "PASS"
        return "INCOMPLETE" if not self.complete else "FAIL"
