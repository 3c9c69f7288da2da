"""Configuration of the audit: per-clip checks, model adapters and their prompts, re-identification,
mitigation, and the gates a release must pass.

The default prompts are the AionHMR paper's. Adapter names are looked up in the entry-point
groups of :mod:`anonymizer.audit.adapters.registry`.
"""

from __future__ import annotations

from enum import Enum
from pydantic import BaseModel, ConfigDict, Field, model_validator

# The mitigation is applied by the shapes stage, which owns its config; the audit measures it.
from anonymizer.shapes.config import Mitigation, ReidConfig  # noqa: F401 - [audit.reid], and the audit's view of it

DESCRIBER_PROMPT = (
    "Provide a detailed description of the actions of the human, initial position and the sequence of the "
    "movements. How the arms and the legs move, the orientation, as well as the head movements. Do not focus on "
    "the fingers and the facial expressions and do not describe the kid."
)
JUDGE_PROMPT = (
    "Compare the two descriptions and give a percentage of similarity. Focus exclusively on the semantic "
    "similarity of the actions, movements, and implied behaviors of the human figure, while completely ignoring "
    "all details related to the setting (e.g., green mat, furniture, room description), clothing, and other "
    "appearance details."
)


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class AdapterConfig(_Frozen):
    """One model adapter: which implementation, which model, where, and how calls are made."""

    adapter: str = Field(description="entry-point name, e.g. fake-motion, openai-chat, gemini, embedding-minilm")
    model: str = Field("", description="model name the adapter asks for (empty: the adapter's default)")
    base_url: str | None = Field(None, description="API base URL (OpenAI-compatible: .../v1; Gemini: its host)")
    api_key_env: str | None = Field(None, description="environment variable holding the API key")
    allow_remote: bool = Field(
        False,
        description="send frames or descriptions to a host other than this machine (127.0.0.1/localhost); "
        "off by default because source frames show children",
    )
    timeout_s: float = Field(60.0, gt=0, description="seconds per call")
    retries: int = Field(3, ge=0, description="retries after a transient failure (timeout, 429, 5xx)")
    backoff_s: float = Field(1.0, ge=0, description="first retry delay; doubles each retry, with jitter")
    max_concurrency: int = Field(2, ge=1, description="calls in flight at once")
    temperature: float | None = Field(None, ge=0, le=2, description="sampling temperature (None: the model's default)")
    max_tokens: int = Field(800, ge=16, description="longest answer, tokens")
    max_answer_bytes: int = Field(
        64 * 1024,
        ge=1024,
        description="longest answer accepted, bytes of UTF-8 text; a longer one is refused (an HTTP adapter stops "
        "reading the body once it cannot hold a shorter one), and the call fails",
    )


class ActionConfig(_Frozen):
    """Action preservation: how clips are described and descriptions compared."""

    describer: AdapterConfig = AdapterConfig(
        adapter="openai-chat", model="Qwen/Qwen2.5-VL-7B-Instruct", base_url="http://127.0.0.1:8000/v1", api_key_env="OPENAI_API_KEY"
    )
    judge: AdapterConfig = AdapterConfig(adapter="embedding-minilm")
    describer_prompt: str = DESCRIBER_PROMPT
    judge_prompt: str = JUDGE_PROMPT
    frames_per_clip: int = Field(8, ge=1, le=64, description="frames sampled evenly from each video for the describer")
    frame_max_side_px: int = Field(512, ge=64, le=2048, description="sampled frames are shrunk to this longer side")
    repeats: int = Field(2, ge=2, le=10, description="descriptions of each original (their agreement is the ceiling)")
    bootstrap_samples: int = Field(2000, ge=100, description="resamples for the 95 % intervals")
    seed: int = 0
    cache_max_entries: int = Field(20_000, ge=1, description="responses each audit cache keeps; the least recently used go first")
    cache_max_bytes: int = Field(
        64 * 2**20, ge=2**20, description="bytes each audit cache keeps on disk; the least recently used responses go first"
    )


class PixelLeakConfig(_Frozen):
    """Pixel-leak check of every rendered frame."""

    background_tolerance: int = Field(6, ge=0, le=64, description="8-bit levels a background pixel may differ from the set colour")
    shading_tolerance: float = Field(0.12, gt=0, le=1, description="relative distance (linear RGB) a mesh pixel may have from a shade of its palette colour")
    edge_band_px: int = Field(3, ge=0, le=8, description="pixels around a silhouette where mesh and background blend")
    max_unexplained_fraction: float = Field(
        0.005, ge=0, le=1, description="share of pixels neither background nor mesh shading a frame may hold"
    )
    max_unexplained_region_px: int = Field(
        100, ge=0, description="largest connected patch of unexplained pixels a frame may hold (about 10x10 px, too small to show a face)"
    )
    max_source_similarity: float = Field(
        0.4, ge=-1, le=1, description="highest allowed correlation of a frame's fine detail with its source frame's"
    )


class SwitchableGate(str, Enum):
    """Gates of the report (and so of the release) a pipeline may switch off, with a reason."""

    ACTION_PRESERVATION = "action_preservation"
    REIDENTIFICATION = "reidentification"


class GateConfig(_Frozen):
    """Thresholds a clip, subject and run must meet.

    The report and the release gate read these same gates (:func:`anonymizer.audit.report.subject_gates`):
    a subject is released only when every gate the report shows for it passes. Action
    preservation and re-identification are measured by ``anonymizer audit`` only, so a plain
    ``anonymizer run`` releases nobody while they are on; ``switched_off`` turns one off with
    the reason, which the report and the dataset card then state.
    """

    min_angle_correlation: float = Field(
        0.3,
        ge=-1,
        le=1,
        description="mean over measured limbs of the joint-angle correlation (fit vs mesh video) a track must reach; "
        "0.3 because a mean near 0 means the mesh video's limbs do not move with the fit's",
    )
    min_normalised_preservation: float = Field(
        0.5, description="action preservation (same child - floor) / (ceiling - floor) a subject and the run must reach"
    )
    max_reid_advantage: float = Field(
        0.25, ge=0, le=1, description="top-1 re-identification may exceed chance by at most this (after mitigation)"
    )
    switched_off: dict[SwitchableGate, str] = Field(
        default_factory=dict,
        description="gates switched off, each with the reason (shown in the report and the dataset card)",
    )

    @model_validator(mode="after")
    def _switched_off_needs_a_reason(self) -> GateConfig:
        blank = [gate.value for gate, reason in self.switched_off.items() if not reason.strip()]
        if blank:
            raise ValueError(f"switched_off gates need a reason: {', '.join(blank)}")
        return self

    def is_on(self, gate: SwitchableGate) -> bool:
        return gate not in self.switched_off


class AuditConfig(_Frozen):
    """Every setting of the audit."""

    min_keypoint_confidence: float = Field(0.3, ge=0, le=1, description="keypoints of the original counted in PCK")
    body_keypoints_only: bool = Field(True, description="PCK on the 12 body joints (no face, no feet)")
    min_pck_010: float = Field(
        0.7,
        ge=0,
        le=1,
        description="a track passes when its mesh-video agreement reaches this: PCK@0.1 of keypoints re-detected on "
        "the mesh video against the detections the fit was fitted to (agreement of the render with the fit, not accuracy)",
    )
    redetect_every: int = Field(
        3,
        ge=1,
        description="re-detect the mesh video's keypoints on every n-th frame (0, n, 2n, ...) for the agreement with the "
        "fit, where the clip still gets redetect_min_frames compared frames; the pixel-leak check sees every frame",
    )
    redetect_min_frames: int = Field(
        60, ge=1, description="frames a clip's agreement is measured on at least: a shorter clip is re-detected on more (or every) frame"
    )
    pixel_leak: PixelLeakConfig = PixelLeakConfig()
    action: ActionConfig = ActionConfig()
    reid: ReidConfig = ReidConfig()
    gates: GateConfig = GateConfig()
    thumbnails: int = Field(4, ge=0, le=16, description="mesh-video frames shown per clip in the HTML report")
