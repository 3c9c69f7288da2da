"""A synthetic input clip: an anny child waving or walking in a textured room, with ground truth.

The main demo cannot ship videos of real children, so it makes its own: anny at the spec's age,
posed by a hand-written animation, coloured with skin, hair and clothes, standing on a
wooden floor in front of a brick wall, seen by a camera a metre above the floor and tilted
slightly down. Frames are rendered offscreen and streamed into an H.264 MP4; the camera, shape
and every frame's pose, 3D joints and 2D projections are kept as :class:`GroundTruth`.

Everything is deterministic for a given :class:`SynthSpec` (textures and colours come from its
seed). Coordinates: a *world* frame with x right, y down, z forward (horizontal), origin at the
camera, floor at ``y = CAMERA_HEIGHT_M``; the camera is that frame pitched down by
``CAMERA_PITCH_DEG``. Ground truth is in the OpenCV frame of the camera, like every stage.

Pose conventions, found by posing anny and watching its keypoints (rotation vectors are in each
bone's rest frame, whose axes are anny's: x towards the body's left, y backwards, z up):
x bends legs and arms forwards (-) or backwards (+), so +x on ``lowerleg01`` bends the knee and
-x on ``lowerarm01`` bends the elbow; y moves a limb sideways in the frontal plane, raising the
right arm when positive and the left arm when negative; z twists about the vertical.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Iterator, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from anonymizer.body.anny_model import POSE_BONES, AnnyBody, age_param_to_years, years_to_age_param
from anonymizer.body.kernels import rotvec_to_rotmat
from anonymizer.body.registry import load_body_model
from anonymizer.core.records import NUM_KEYPOINTS, Camera
from anonymizer.render.offscreen import SceneLight, SceneRenderer, SurfaceMesh
from anonymizer.render.video import H264Writer

logger = logging.getLogger(__name__)

CAMERA_HEIGHT_M = 1.0
CAMERA_PITCH_DEG = 8.0
WALL_GAP_M = 1.8  # from the person's start depth to the wall
WALK_FACING_DEG = 75.0  # 0 faces the camera, 90 walks straight across to the image's right
_BATCH = 8  # frames posed per anny call
_CRF = 18


class SynthSpec(BaseModel):
    """What clip to make."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    age_years: float = Field(default=6.0, ge=0.5, le=80.0)
    gender: float = Field(default=0.5, ge=0.0, le=1.0, description="anny gender parameter")
    height_param: float = Field(default=0.5, ge=0.0, le=1.0, description="anny height parameter (0.5: average for the age)")
    action: Literal["wave", "walk", "stand", "arms_up", "sit", "crawl"] = "wave"
    seconds: float = Field(default=4.0, gt=0, le=120)
    fps: float = Field(default=25.0, gt=0, le=120)
    width: int = Field(default=1280, ge=16, le=4096)
    height: int = Field(default=720, ge=16, le=4096)
    distance_m: float = Field(default=3.2, ge=1.5, le=20.0, description="horizontal camera-to-person distance")
    focal_px: float | None = Field(default=None, gt=0, description="default: a 60 degree horizontal field of view")
    seed: int = 0

    @property
    def n_frames(self) -> int:
        return max(1, round(self.seconds * self.fps))


class GroundTruthFrame(BaseModel):
    """The truth of one frame, OpenCV camera frame, metres and pixels."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    frame: int = Field(ge=0)
    joints3d: list[tuple[float, float, float]] = Field(
        min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS, description="KEYPOINT_NAMES order, metres"
    )
    keypoints2d: list[tuple[float, float]] = Field(
        min_length=NUM_KEYPOINTS, max_length=NUM_KEYPOINTS, description="projections of joints3d, pixels"
    )
    global_orient: tuple[float, float, float] = Field(description="axis-angle, radians")
    transl: tuple[float, float, float] = Field(description="metres")
    body_pose: list[float] = Field(
        min_length=3 * len(POSE_BONES), max_length=3 * len(POSE_BONES), description="POSE_BONES x 3 axis-angle, radians"
    )


class GroundTruth(BaseModel):
    """Camera, shape and per-frame pose of a synthesised clip."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    spec: SynthSpec
    camera: Camera
    pose_bones: list[str] = Field(default_factory=lambda: list(POSE_BONES))
    phenotype: list[float] = Field(min_length=6, max_length=6, description="PHENOTYPE_LABELS order")
    height_m: float = Field(gt=0, description="rest-pose standing height")
    age_years: float = Field(description="the phenotype's age through anny's age mapping")
    frames: list[GroundTruthFrame]


def synth_camera(spec: SynthSpec) -> Camera:
    """Pinhole camera of the clip: principal point at the image centre, square pixels."""
    focal = spec.focal_px or (spec.width / 2) / math.tan(math.radians(30.0))
    return Camera(fx=focal, fy=focal, cx=spec.width / 2, cy=spec.height / 2, width=spec.width, height=spec.height)


def synth_calibration(spec: SynthSpec):
    """The clip's camera as a lab would calibrate it: intrinsics, world-to-camera rotation and
    the floor (world y points down, the floor is y = CAMERA_HEIGHT_M)."""
    from anonymizer.fit.cues import CalibratedCamera

    camera = synth_camera(spec)
    rotation = tuple(tuple(float(v) for v in row) for row in _camera_from_world())
    return CalibratedCamera(
        fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy, rotation=rotation, translation=(0.0, 0.0, 0.0),
        floor_normal=(0.0, -1.0, 0.0), floor_offset=-CAMERA_HEIGHT_M,
    )


def _camera_from_world() -> np.ndarray:
    """(3, 3) rotation taking world vectors into the camera frame (camera pitched down)."""
    return Rotation.from_euler("x", CAMERA_PITCH_DEG, degrees=True).as_matrix()


# --- animation ---------------------------------------------------------------------------------


def _compose(*rotvecs: tuple[float, float, float]) -> np.ndarray:
    """(3,) rotation vector of the rotations applied in the given order."""
    total = Rotation.identity()
    for rotvec in rotvecs:
        total = Rotation.from_rotvec(rotvec) * total
    return total.as_rotvec()


def _bone(name: str) -> int:
    return POSE_BONES.index(name)


def _relaxed_arms(pose: np.ndarray) -> None:
    """Bring the arms from anny's A-pose (arms 41 degrees out, elbows bent 48 degrees forward)
    down to the sides, elbows bent about 20 degrees."""
    pose[_bone("upperarm01.L")] = (0.0, 0.55, 0.0)
    pose[_bone("upperarm01.R")] = (0.0, -0.55, 0.0)
    pose[_bone("lowerarm01.L")] = (0.45, 0.0, 0.0)
    pose[_bone("lowerarm01.R")] = (0.45, 0.0, 0.0)


def _wave_pose(t: float, phase: float) -> np.ndarray:
    """(16, 3) pose at time t seconds: right hand raised and waving, weight shifting gently."""
    pose = np.zeros((len(POSE_BONES), 3))
    _relaxed_arms(pose)
    wave = math.sin(2 * math.pi * 1.6 * t + phase)
    sway = math.sin(2 * math.pi * 0.45 * t + phase)
    # Upper arm out to the side, a little above the shoulder; forearm up, swinging side to side.
    pose[_bone("clavicle.R")] = (0.0, 0.20, 0.0)
    pose[_bone("upperarm01.R")] = _compose((0.0, 1.05, 0.0), (-0.30, 0.0, 0.0))
    pose[_bone("lowerarm01.R")] = _compose((0.40, 0.0, 0.0), (0.0, 1.30 + 0.45 * wave, 0.0))
    pose[_bone("spine02")] = (0.0, 0.05 * sway, 0.04 * sway)
    pose[_bone("spine04")] = (0.0, 0.03 * sway, 0.0)
    pose[_bone("neck01")] = (0.05, -0.04 * sway, 0.0)
    pose[_bone("head")] = (0.0, 0.02 * wave, 0.08 * sway)
    pose[_bone("upperleg01.L")] = (0.0, -0.04 - 0.02 * sway, 0.0)
    pose[_bone("upperleg01.R")] = (0.0, 0.04 - 0.02 * sway, 0.0)
    return pose


def _periodic(keys: tuple[tuple[float, float], ...]) -> CubicSpline:
    """Smooth periodic curve through (gait-cycle fraction, degrees) keys; the last key is at 1."""
    fractions, degrees = zip(*keys)
    return CubicSpline(fractions, np.radians(degrees), bc_type="periodic")


# One gait cycle from this leg's heel strike, after the textbook curves of children's gait.
_HIP_FLEX = _periodic(((0, 25), (0.15, 20), (0.3, 8), (0.5, -10), (0.62, -4), (0.75, 14), (0.88, 26), (1, 25)))
_KNEE_FLEX = _periodic(((0, 4), (0.15, 18), (0.4, 5), (0.6, 38), (0.73, 62), (0.87, 28), (1, 4)))
_ANKLE_DORSI = _periodic(((0, 0), (0.1, -6), (0.45, 10), (0.62, -18), (0.75, 0), (1, 0)))
_HIP_RANGE = float(np.ptp(_HIP_FLEX(np.linspace(0, 1, 101))))
_HIP_MEAN = float(np.mean(_HIP_FLEX(np.linspace(0, 1, 101))))


def _walk_pose(cycle: float, stride_scale: float) -> np.ndarray:
    """(16, 3) pose at a fraction ``cycle`` of the gait cycle (left heel strike at 0).

    ``stride_scale`` scales the hip swing (and so the stride); knees and ankles keep their curves.
    """
    pose = np.zeros((len(POSE_BONES), 3))
    for side, offset in (("L", 0.0), ("R", 0.5)):
        c = (cycle + offset) % 1.0
        hip = _HIP_MEAN + stride_scale * (float(_HIP_FLEX(c)) - _HIP_MEAN)
        pose[_bone(f"upperleg01.{side}")] = (-hip, 0.0, 0.0)
        pose[_bone(f"lowerleg01.{side}")] = (float(_KNEE_FLEX(c)), 0.0, 0.0)
        pose[_bone(f"foot.{side}")] = (-float(_ANKLE_DORSI(c)), 0.0, 0.0)
        # Each arm swings with the opposite leg: forward while that leg is forward.
        opposite = (c + 0.5) % 1.0
        arm = 0.9 * stride_scale * (float(_HIP_FLEX(opposite)) - _HIP_MEAN)
        lower = 0.55 if side == "L" else -0.55
        pose[_bone(f"upperarm01.{side}")] = _compose((0.0, lower, 0.0), (-arm, 0.0, 0.0))
        pose[_bone(f"lowerarm01.{side}")] = (0.45 - 0.8 * max(0.0, arm), 0.0, 0.0)
    twist = math.sin(2 * math.pi * cycle)
    pose[_bone("spine02")] = (0.04, 0.0, 0.06 * twist)
    pose[_bone("spine04")] = (0.0, 0.0, 0.03 * twist)
    pose[_bone("neck01")] = (0.04, 0.0, -0.06 * twist)
    return pose


def _stand_pose(t: float, phase: float) -> np.ndarray:
    """(16, 3) standing with relaxed arms, breathing sway."""
    pose = np.zeros((len(POSE_BONES), 3))
    _relaxed_arms(pose)
    sway = math.sin(2 * math.pi * 0.4 * t + phase)
    pose[_bone("spine02")] = (0.02 * sway, 0.03 * sway, 0.0)
    pose[_bone("head")] = (0.0, 0.0, 0.1 * sway)
    return pose


def _arms_up_pose(t: float, phase: float) -> np.ndarray:
    """(16, 3) both arms raised above the head, swaying slowly."""
    pose = np.zeros((len(POSE_BONES), 3))
    sway = math.sin(2 * math.pi * 0.5 * t + phase)
    pose[_bone("upperarm01.R")] = (0.0, 2.3 + 0.15 * sway, 0.0)
    pose[_bone("upperarm01.L")] = (0.0, -2.3 + 0.15 * sway, 0.0)
    pose[_bone("lowerarm01.R")] = (0.2, 0.0, 0.0)
    pose[_bone("lowerarm01.L")] = (0.2, 0.0, 0.0)
    pose[_bone("spine02")] = (0.0, 0.05 * sway, 0.0)
    return pose


def _sit_pose(t: float, phase: float) -> np.ndarray:
    """(16, 3) sitting on the floor, legs stretched forward, hands resting beside the hips."""
    pose = np.zeros((len(POSE_BONES), 3))
    _relaxed_arms(pose)
    sway = math.sin(2 * math.pi * 0.4 * t + phase)
    for side in ("L", "R"):
        pose[_bone(f"upperleg01.{side}")] = (-1.5, 0.0, 0.0)
        pose[_bone(f"lowerleg01.{side}")] = (0.15 + 0.05 * sway, 0.0, 0.0)
    pose[_bone("spine02")] = (-0.1, 0.0, 0.05 * sway)
    pose[_bone("head")] = (0.0, 0.0, 0.15 * sway)
    return pose


def _crawl_pose(t: float, phase: float) -> np.ndarray:
    """(16, 3) on hands and knees (the root is pitched forward by ``_ROOT_PITCH['crawl']``),
    limbs stepping in a diagonal gait."""
    pose = np.zeros((len(POSE_BONES), 3))
    step = math.sin(2 * math.pi * 0.8 * t + phase)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        pose[_bone(f"upperleg01.{side}")] = (-1.45 - 0.15 * sign * step, 0.0, 0.0)
        pose[_bone(f"lowerleg01.{side}")] = (1.5, 0.0, 0.0)
        pose[_bone(f"upperarm01.{side}")] = _compose((0.0, 0.2 * sign, 0.0), (-1.45 + 0.15 * sign * step, 0.0, 0.0))
        pose[_bone(f"lowerarm01.{side}")] = (0.0, 0.0, 0.0)
    pose[_bone("neck01")] = (-0.5, 0.0, 0.0)
    pose[_bone("head")] = (-0.4, 0.0, 0.0)
    return pose


_STILL_POSES = {"wave": _wave_pose, "stand": _stand_pose, "arms_up": _arms_up_pose, "sit": _sit_pose, "crawl": _crawl_pose}
# Forward pitch of the whole body about its left-right axis (crawling is on all fours), and the
# yaw that shows the action best (a crawl or a sit reads best from the side or three-quarters).
_ROOT_PITCH = {"crawl": math.pi / 2}
_ROOT_YAW_DEG = {"crawl": 70.0, "sit": 35.0}


class _Motion:
    """Per-frame yaw, root position and body pose of the spec's action."""

    def __init__(self, spec: SynthSpec, leg_length_m: float, camera: Camera, rng: np.random.Generator):
        self.spec = spec
        self.phase0 = float(rng.uniform(0, 1))
        self.yaw = 0.0
        self.direction = np.zeros(3)
        self.speed = self.gait_hz = 0.0
        self.stride_scale = 1.0
        self.start = np.array([0.0, 0.0, spec.distance_m])
        if spec.action == "walk":
            facing = math.radians(WALK_FACING_DEG)
            self.direction = np.array([math.sin(facing), 0.0, -math.cos(facing)])  # world, unit
            self.yaw = -facing
            # The whole body stays in view: the path ends half a metre inside the image edges.
            half_view = (spec.distance_m - 0.5) * (camera.cx / camera.fx) - 0.5
            path = max(0.0, min(0.9 * spec.seconds, 2 * half_view / self.direction[0]))
            self.speed = path / spec.seconds  # m/s
            # Stride of the nominal curves: two steps, each spanning the hip's range of swing.
            nominal_stride = 2 * 2 * leg_length_m * math.sin(_HIP_RANGE / 2)
            # A child walks at about two steps a second; the stride follows the speed so that
            # the feet do not slide, within bounds that still look like walking.
            self.stride_scale = float(np.clip(self.speed / (1.0 * nominal_stride), 0.55, 1.2))
            self.gait_hz = max(0.6, self.speed / (self.stride_scale * nominal_stride))
            self.start = np.array([0.0, 0.0, spec.distance_m]) - self.direction * path / 2
        else:
            self.yaw = -math.radians(_ROOT_YAW_DEG.get(spec.action, 0.0))
        self.pitch = _ROOT_PITCH.get(spec.action, 0.0)

    def at(self, frame: int) -> tuple[float, np.ndarray, np.ndarray]:
        """(yaw radians about world y, root position in world (3,) with y=0, pose (16, 3))."""
        t = frame / self.spec.fps
        root = self.start + self.direction * self.speed * t
        if self.spec.action == "walk":
            pose = _walk_pose((self.gait_hz * t + self.phase0) % 1.0, self.stride_scale)
        else:
            pose = _STILL_POSES[self.spec.action](t, 2 * math.pi * self.phase0)
        return self.yaw, root, pose


# --- appearance --------------------------------------------------------------------------------

_SKIN = (0.87, 0.68, 0.55)
_HAIR = (0.26, 0.17, 0.11)
_EYES = (0.12, 0.09, 0.08)
_SHIRTS = ((0.85, 0.25, 0.22), (0.20, 0.50, 0.80), (0.95, 0.75, 0.20), (0.30, 0.65, 0.35))
_TROUSERS = ((0.18, 0.22, 0.40), (0.35, 0.30, 0.25), (0.25, 0.25, 0.28))
_SHOES = ((0.92, 0.92, 0.90), (0.15, 0.15, 0.18))


def body_colours(body: AnnyBody, phenotype: torch.Tensor, rng: np.random.Generator) -> np.ndarray:
    """(V, 3) display colours: skin, hair, eyes and a shirt, trousers and shoes from ``rng``.

    Regions follow each vertex's dominant skinning bone, with straight cuts in the rest pose
    where a bone boundary would be ragged: the waistband between shirt and trousers, the
    neckline, and the hairline (top and back of the head, placed relative to the eyes).
    """
    clothing = {"hands": "skin", "upper_arms": "shirt", "feet": "shoes"}
    groups = np.array([clothing.get(r, r) for r in body.vertex_regions()], dtype="<U10")
    with torch.no_grad():
        zeros = torch.zeros(1, 3)
        rest = body.pose(phenotype, zeros, zeros, torch.zeros(1, len(POSE_BONES), 3), vertices=True)
    assert rest.vertices is not None
    verts = rest.vertices[0].double().numpy()  # (V, 3) anny frame: x left, y back, z up
    joints = rest.keypoints[0].double().numpy()
    shoulder_z, hip_z, ear_z = joints[5:7, 2].mean(), joints[11:13, 2].mean(), joints[3:5, 2].mean()
    waist_z = hip_z + 0.30 * (shoulder_z - hip_z)
    neckline_z = shoulder_z + 0.25 * (ear_z - shoulder_z)
    z = verts[:, 2]
    trunk = groups == "trunk"
    groups[trunk & (z < waist_z)] = "trousers"
    groups[trunk & (z >= waist_z)] = "shirt"
    groups[(groups == "shirt") & (z > neckline_z)] = "skin"
    eyes = groups == "eyes"
    head = groups == "head"
    eye_y, eye_z = verts[eyes, 1].mean(), verts[eyes, 2].mean()
    top_z, back_y = verts[head, 2].max(), verts[head, 1].max()
    up = (z - eye_z) / (top_z - eye_z)  # 0 at the eyes, 1 at the crown
    back = (verts[:, 1] - eye_y) / (back_y - eye_y)  # 0 in the eyes' plane, 1 at the back
    groups[head & ((up > 0.40) | ((back > 0.55) & (up > -0.60)) | ((back > 0.25) & (up > 0.05)))] = "hair"
    groups[groups == "head"] = "skin"
    palette = {
        "skin": _SKIN,
        "hair": _HAIR,
        "eyes": _EYES,
        "shirt": _SHIRTS[rng.integers(len(_SHIRTS))],
        "trousers": _TROUSERS[rng.integers(len(_TROUSERS))],
        "shoes": _SHOES[rng.integers(len(_SHOES))],
    }
    return np.array([palette[g] for g in groups], dtype=np.float32)


def _periodic_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float | tuple[float, float]) -> np.ndarray:
    """(h, w) smooth noise with unit standard deviation that tiles seamlessly.

    White noise blurred by a Gaussian of ``sigma`` pixels (rows, cols) with wrap-around, done in
    the Fourier domain (several times faster than a spatial blur at large sigma).
    """
    sigma_r, sigma_c = (sigma, sigma) if np.isscalar(sigma) else sigma
    freq_r = np.fft.fftfreq(shape[0])[:, None]
    freq_c = np.fft.rfftfreq(shape[1])[None, :]
    kernel = np.exp(-2 * np.pi**2 * ((sigma_r * freq_r) ** 2 + (sigma_c * freq_c) ** 2))
    noise = np.fft.irfft2(np.fft.rfft2(rng.normal(0.0, 1.0, shape)) * kernel, s=shape)
    return noise / noise.std()


def brick_texture(rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float]]:
    """A tileable brick wall: ((h, w, 3) uint8 sRGB, (tile width, tile height) metres).

    24 courses of 9 bricks, 22.2 x 7.7 cm each with mortar joints, every other course offset.
    """
    course_px, brick_px, courses, bricks = 40, 112, 24, 9
    rows, cols = np.mgrid[0 : courses * course_px, 0 : bricks * brick_px]
    course = rows // course_px
    shifted = (cols + (course % 2) * (brick_px // 2)) % (bricks * brick_px)
    brick_id = course * bricks + shifted // brick_px
    mortar = ((rows % course_px) < 3) | ((shifted % brick_px) < 3)
    tone = rng.uniform(-0.03, 0.03, (courses * bricks, 3)) + rng.uniform(-0.07, 0.05, (courses * bricks, 1))
    image = np.array((0.70, 0.45, 0.37)) + tone[brick_id]
    image += 0.025 * _periodic_noise(rng, rows.shape, 1.0)[..., None]
    image += 0.02 * _periodic_noise(rng, rows.shape, 40.0)[..., None]
    image[mortar] = 0.80 + 0.015 * _periodic_noise(rng, rows.shape, 1.0)[mortar][:, None]
    tile = (bricks * 0.2222, courses * 0.077)
    return (np.clip(image, 0, 1) * 255).round().astype(np.uint8), tile


def plank_texture(rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float]]:
    """A tileable wooden floor: ((h, w, 3) uint8 sRGB, (tile width, tile depth) metres).

    16 planks of 12.5 cm across 2 m, each 1 m long, with staggered butt joints and grain.
    """
    plank_px, planks, length_px = 64, 16, 512
    rows, cols = np.mgrid[0 : 2 * length_px, 0 : planks * plank_px]
    plank = cols // plank_px
    along = rows + rng.integers(0, length_px, planks)[plank]
    plank_id = plank * 3 + (along // length_px) % 2
    gap = ((cols % plank_px) < 2) | ((along % length_px) < 2)
    tone = rng.uniform(-0.07, 0.07, (planks * 3, 1)) * np.array((1.0, 0.9, 0.7))
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * cols / 8.0 + 2.5 * _periodic_noise(rng, rows.shape, (30.0, 4.0)))
    image = np.array((0.66, 0.50, 0.33)) + tone[plank_id] - 0.06 * grain[..., None] ** 3
    image += 0.02 * _periodic_noise(rng, rows.shape, (6.0, 0.6))[..., None]
    image[gap] *= 0.55
    return (np.clip(image, 0, 1) * 255).round().astype(np.uint8), (2.0, 2.0)


def _room(spec: SynthSpec, camera: Camera, rng: np.random.Generator) -> list[SurfaceMesh]:
    """Floor and back wall, in the camera frame, large enough to fill the view."""
    cam_from_world = _camera_from_world()
    wall_z = spec.distance_m + WALL_GAP_M
    half_h = math.atan2(max(camera.cx, camera.width - camera.cx), camera.fx)
    up_angle = math.atan2(max(camera.cy, camera.height - camera.cy), camera.fy) - math.radians(CAMERA_PITCH_DEG)
    half_x = wall_z * math.tan(half_h) * 1.3 + 1.0
    wall_top = CAMERA_HEIGHT_M + wall_z * math.tan(min(up_angle, math.radians(80))) * 1.2 + 0.5
    floor_y = CAMERA_HEIGHT_M
    floor_texture, (floor_tile_x, floor_tile_z) = plank_texture(rng)
    wall_texture, (wall_tile_x, wall_tile_y) = brick_texture(rng)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    # Front faces wind clockwise in image coordinates (y down), i.e. counter-clockwise in GL's.
    floor = np.array([[-half_x, floor_y, 0.05], [half_x, floor_y, 0.05], [half_x, floor_y, wall_z], [-half_x, floor_y, wall_z]])
    floor_uv = np.stack([floor[:, 0] / floor_tile_x, floor[:, 2] / floor_tile_z], 1)
    wall = np.array(
        [[-half_x, floor_y, wall_z], [-half_x, floor_y - wall_top, wall_z], [half_x, floor_y - wall_top, wall_z], [half_x, floor_y, wall_z]]
    )
    wall_uv = np.stack([wall[:, 0] / wall_tile_x, (floor_y - wall[:, 1]) / wall_tile_y], 1)
    to_camera = lambda points: points @ cam_from_world.T  # noqa: E731
    return [
        SurfaceMesh(to_camera(floor), faces, uv=floor_uv, texture=floor_texture),
        SurfaceMesh(to_camera(wall), faces[:, ::-1], uv=wall_uv, texture=wall_texture),
    ]


# --- the clip ----------------------------------------------------------------------------------


def who_height_param(body: AnnyBody, age_years: float, z: float = 0.0) -> float:
    """anny height parameter that makes a subject of ``age_years`` as tall as the WHO growth
    reference's median shifted by ``z`` SD (anny's average child is taller than the median)."""
    from anonymizer.fit.aionhmr import initial_phenotype
    from anonymizer.fit.config import FitConfig
    from anonymizer.fit.cues import SubjectPrior
    from anonymizer.body.growth import height_for_age

    median, sd = height_for_age(age_years * 12)
    pheno = initial_phenotype(body, SubjectPrior(age_months=age_years * 12, height_m=median + z * sd), FitConfig())
    return float(pheno[0, 4])


def child_phenotype(spec: SynthSpec) -> torch.Tensor:
    """(1, 6) anny phenotype: the spec's gender, age and height parameter, the others average."""
    age = float(years_to_age_param(torch.tensor(spec.age_years, dtype=torch.float64)))
    return torch.tensor([[spec.gender, age, 0.5, 0.5, spec.height_param, 0.5]], dtype=torch.float32)


class _Clip:
    """Everything fixed over a clip: camera, body, colours, motion, lights, room."""

    def __init__(self, spec: SynthSpec, with_room: bool = True):
        rng = np.random.default_rng(spec.seed)
        self.spec = spec
        self.camera = synth_camera(spec)
        self.body = load_body_model("anny")
        self.phenotype = child_phenotype(spec)
        self.faces = self.body.faces.numpy()
        self.colours = body_colours(self.body, self.phenotype, rng)
        self.cam_from_world = _camera_from_world()
        self.facing = rotvec_to_rotmat(self.body.camera_facing_orient(1).double())[0].numpy()  # upright, facing -z
        with torch.no_grad():
            zeros = torch.zeros(1, 3)
            rest = self.body.pose(self.phenotype, zeros, zeros, torch.zeros(1, len(POSE_BONES), 3)).keypoints[0]
        leg_length = float((rest[11] - rest[15]).norm())  # hip to ankle, metres
        self.motion = _Motion(spec, leg_length, self.camera, rng)
        # Drawn last from the generator, so the truth is the same with or without the room.
        self.room = _room(spec, self.camera, rng) if with_room else []
        # Key light from above, in front and to the left; a weaker fill from the camera.
        key = self.cam_from_world @ np.array([0.35, 0.75, 0.55])
        self.lights = (SceneLight(tuple(key / np.linalg.norm(key)), 0.50), SceneLight((0.0, 0.0, 1.0), 0.22))

    def posed(self, indices: list[int]) -> list[tuple[np.ndarray, GroundTruthFrame]]:
        """(vertices (V, 3) camera frame, truth) of each frame, feet on the floor."""
        orients, transls, poses = [], [], []
        for index in indices:
            yaw, root, pose = self.motion.at(index)
            # Pitch about anny's x (the body's left): positive leans the head forward.
            pitch = Rotation.from_euler("x", self.motion.pitch).as_matrix()
            world_rot = Rotation.from_euler("y", yaw).as_matrix() @ self.facing @ pitch
            orients.append(Rotation.from_matrix(self.cam_from_world @ world_rot).as_rotvec())
            transls.append(self.cam_from_world @ (root + np.array([0.0, CAMERA_HEIGHT_M - 0.6, 0.0])))
            poses.append(pose)
        with torch.no_grad():
            out = self.body.pose(
                self.phenotype,
                torch.tensor(np.stack(orients), dtype=torch.float32),
                torch.tensor(np.stack(transls), dtype=torch.float32),
                torch.tensor(np.stack(poses), dtype=torch.float32),
                vertices=True,
            )
        assert out.vertices is not None
        verts = out.vertices.double().numpy()  # (B, V, 3) camera frame, metres
        joints = out.keypoints.double().numpy()  # (B, 23, 3)
        camera = self.camera
        posed = []
        for k, index in enumerate(indices):
            # Drop the body onto the floor: its lowest vertex touches it.
            lowest = (verts[k] @ self.cam_from_world)[:, 1].max()  # world y points down
            shift = self.cam_from_world @ np.array([0.0, CAMERA_HEIGHT_M - lowest, 0.0])
            frame_joints = joints[k] + shift
            uv = frame_joints[:, :2] / frame_joints[:, 2:3] * (camera.fx, camera.fy) + (camera.cx, camera.cy)
            truth = GroundTruthFrame(
                frame=index,
                joints3d=[tuple(p) for p in frame_joints.tolist()],
                keypoints2d=[tuple(p) for p in uv.tolist()],
                global_orient=tuple(orients[k].tolist()),
                transl=tuple((transls[k] + shift).tolist()),
                body_pose=np.asarray(poses[k], dtype=np.float32).reshape(-1).tolist(),
            )
            posed.append((verts[k] + shift, truth))
        return posed

    def truth(self, frames: list[GroundTruthFrame]) -> GroundTruth:
        return GroundTruth(
            spec=self.spec,
            camera=self.camera,
            phenotype=self.phenotype[0].tolist(),
            height_m=float(self.body.height(self.phenotype)[0]),
            age_years=float(age_param_to_years(self.phenotype[0, 1].double())),
            frames=frames,
        )


def _render(clip: _Clip, indices: list[int]) -> Iterator[tuple[np.ndarray, GroundTruthFrame]]:
    with SceneRenderer(clip.camera, background_rgb=(0.5, 0.5, 0.5), ambient=0.33, lights=clip.lights) as renderer:
        for mesh in clip.room:
            renderer.add_static(mesh)
        for start in range(0, len(indices), _BATCH):
            for verts, truth in clip.posed(indices[start : start + _BATCH]):
                frame = renderer.render([SurfaceMesh(verts, clip.faces, vertex_rgb=clip.colours)])
                yield frame.color, truth


def iter_frames(spec: SynthSpec, indices: list[int] | None = None) -> Iterator[tuple[np.ndarray, GroundTruthFrame]]:
    """Render frames of the clip one by one, without encoding: ((H, W, 3) uint8 RGB, truth) each.

    Args:
        indices: frames to render, in order; default every frame of the spec.
    """
    yield from _render(_Clip(spec), list(range(spec.n_frames)) if indices is None else list(indices))


def synthesize_truth(spec: SynthSpec) -> GroundTruth:
    """The clip's ground truth alone, posed without rendering (for fit tests and checks)."""
    clip = _Clip(spec, with_room=False)
    indices = list(range(spec.n_frames))
    frames = [truth for start in range(0, len(indices), _BATCH) for _, truth in clip.posed(indices[start : start + _BATCH])]
    return clip.truth(frames)


def synthesize_clip(spec: SynthSpec, video_path: Path, truth_path: Path) -> GroundTruth:
    """Render the clip into ``video_path`` (H.264 MP4) and its truth into ``truth_path`` (JSON).

    Frames are posed in small batches and streamed into the encoder: memory stays flat in length.

    Returns:
        The ground truth written to ``truth_path``.
    """
    video_path, truth_path = Path(video_path), Path(truth_path)
    logger.info("synthesising %d frames of %s at %dx%d", spec.n_frames, spec.action, spec.width, spec.height)
    frames: list[GroundTruthFrame] = []
    clip = _Clip(spec)
    # Both files are written beside their targets and renamed when whole.
    partial_video = video_path.with_name(video_path.name + ".partial")
    with H264Writer(partial_video, spec.width, spec.height, spec.fps, crf=_CRF) as writer:
        for image, truth in _render(clip, list(range(spec.n_frames))):
            writer.write(image)
            frames.append(truth)
    truth = clip.truth(frames)
    partial_truth = truth_path.with_name(truth_path.name + ".partial")
    partial_truth.write_text(truth.model_dump_json(), encoding="utf-8")
    partial_video.replace(video_path)
    partial_truth.replace(truth_path)
    logger.info("synthesised %s and %s", video_path.name, truth_path.name)
    return truth
