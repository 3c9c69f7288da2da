"""Settings of the render stage: GL backend, plain background, mesh colours, H.264 quality."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

UnitFloat = Annotated[float, Field(ge=0.0, le=1.0)]
RGB = tuple[UnitFloat, UnitFloat, UnitFloat]

# Mesh colours, one per track in order: plain blues, greens and greys and one saturated orange,
# none of them a skin tone, so a rendered mesh never reads as a person's skin.
DEFAULT_PALETTE: tuple[RGB, ...] = (
    (0.45, 0.58, 0.78),  # steel blue
    (0.93, 0.55, 0.18),  # orange, saturated well past any skin tone
    (0.50, 0.70, 0.52),  # sage green
    (0.66, 0.56, 0.76),  # lavender grey
    (0.56, 0.59, 0.64),  # slate grey
    (0.42, 0.68, 0.72),  # teal grey
)

X264Preset = Literal["ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow"]


class RenderConfig(BaseModel):
    """How meshes are drawn and encoded.

    Colours are display (sRGB) values in [0, 1]. Lighting is a directional light shining from the
    camera plus ambient light, balanced so a surface facing the camera shows about its colour.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    backend: Literal["auto", "egl", "osmesa"] = Field(
        default="auto", description="offscreen OpenGL platform; auto keeps $PYOPENGL_PLATFORM, else egl, else osmesa"
    )
    background_rgb: RGB = Field(default=(0.92, 0.92, 0.92), description="constant plain background")
    palette: tuple[RGB, ...] = Field(default=DEFAULT_PALETTE, min_length=1, description="mesh colour per track, cycled")
    ambient: float = Field(default=0.30, ge=0, le=1, description="share of a surface's colour lit by ambient light")
    key_light_direction: tuple[float, float, float] = Field(
        default=(0.3, 0.6, 0.75), description="direction the key light travels, camera frame (from above, left, front)"
    )
    key_light: float = Field(default=0.55, ge=0, le=1, description="strength of the key light; a camera fill adds 0.25")
    region_tints: dict[str, float] = Field(
        default_factory=lambda: {"head": 0.55, "eyes": 0.55, "hands": 0.35, "feet": -0.4},
        description=(
            "per body region, mix of the track colour towards white (+) or black (-): a mesh of one flat "
            "colour hides its limbs from keypoint detectors, and the audit re-detects keypoints on it"
        ),
    )
    crf: int = Field(default=18, ge=0, le=51, description="x264 constant rate factor (lower is better)")
    preset: X264Preset = "medium"
