"""Synthetic multi-person scenes with ground truth: anny people in a textured room.

Detector tests, the tracking test and ``benchmarks/keypoints.py`` need frames with several
people whose true boxes, keypoints and visibility are known. Each person is an anny body with its
own phenotype and clothing (:func:`anonymizer.demo.synth.body_colours`), walking along a straight
line on the floor (or standing), posed by a small gait cycle; frames are drawn with
:class:`~anonymizer.render.offscreen.SceneRenderer` over a floor and a brick wall.

Frame: OpenCV camera at the origin, level, ``CAMERA_HEIGHT_M`` above the floor (the floor is the
plane ``y = CAMERA_HEIGHT_M``). Ground truth per person and frame: the 23 keypoints projected to
pixels, the box of the projected mesh, and the share of the person's pixels that no one else
covers (1: fully visible; 0: hidden or out of frame).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from anonymizer.body.anny_model import POSE_BONES, years_to_age_param
from anonymizer.body.registry import load_body_model
from anonymizer.core.records import Camera

logger = logging.getLogger(__name__)

CAMERA_HEIGHT_M = 1.0
WALL_DEPTH_M = 9.0
_BATCH = 16


@dataclass(frozen=True)
class Walker:
    """One person of a scene.

    Attributes:
        age_years: anny age (1-80).
        start: (x, z) metres on the floor at frame 0 (x right, z away from the camera).
        velocity: (vx, vz) metres per second along the floor.
        yaw_deg: rotation about the vertical; 0 faces the camera, +90 faces the image's right.
        gender: anny gender parameter 0-1.
        gait_hz: steps cycle per second; 0 stands still.
        seed: clothing colours.
    """

    age_years: float
    start: tuple[float, float]
    velocity: tuple[float, float] = (0.0, 0.0)
    yaw_deg: float = 0.0
    gender: float = 0.5
    gait_hz: float = 0.0
    seed: int = 0

    def position(self, t: np.ndarray) -> np.ndarray:
        """(B, 3) root translation, metres, camera frame, after walking ``t`` (B,) seconds."""
        x = self.start[0] + self.velocity[0] * t
        z = self.start[1] + self.velocity[1] * t
        return np.stack([x, np.zeros_like(x), z], 1)

    def gait(self, t: np.ndarray) -> np.ndarray:
        """(B, bones, 3) body pose after walking ``t`` (B,) seconds; standing when ``gait_hz`` is 0."""
        return np.stack([_gait_pose(2 * math.pi * self.gait_hz * ti + self.seed if self.gait_hz > 0 else None) for ti in t])


@dataclass
class PersonTruth:
    """Ground truth of one person in one frame."""

    person: int  # index into the scene's walkers
    keypoints_px: np.ndarray  # (23, 2) projected keypoints, pixels
    box: tuple[float, float, float, float]  # projected mesh, clipped to the frame, pixels
    visible_fraction: float  # 0-1
    depth_m: float


@dataclass
class SceneFrame:
    index: int
    image: np.ndarray  # (H, W, 3) uint8 RGB
    people: list[PersonTruth] = field(default_factory=list)


def scene_camera(width: int, height: int, hfov_deg: float = 60.0) -> Camera:
    focal = (width / 2) / math.tan(math.radians(hfov_deg / 2))
    return Camera(fx=focal, fy=focal, cx=width / 2, cy=height / 2, width=width, height=height)


def _gait_pose(phase: float | None) -> np.ndarray:
    """(16, 3) pose of a simple walk at gait phase ``phase`` radians, or standing for None.

    Conventions as in :mod:`anonymizer.demo.synth`: -x swings a thigh or arm forwards, +x on
    ``lowerleg01`` bends the knee, y lowers the arms from anny's A-pose.
    """
    pose = np.zeros((len(POSE_BONES), 3))
    bone = POSE_BONES.index
    for side, offset, arm_down in (("L", 0.0, 0.55), ("R", math.pi, -0.55)):
        swing = 0.0 if phase is None else math.sin(phase + offset)
        lift = 0.0 if phase is None else max(0.0, math.cos(phase + offset))
        pose[bone(f"upperleg01.{side}")] = (-0.35 * swing, 0.0, 0.0)
        pose[bone(f"lowerleg01.{side}")] = (0.05 + 0.6 * lift, 0.0, 0.0)
        arm = Rotation.from_rotvec((0.3 * swing, 0.0, 0.0)) * Rotation.from_rotvec((0.0, arm_down, 0.0))
        pose[bone(f"upperarm01.{side}")] = arm.as_rotvec()
        pose[bone(f"lowerarm01.{side}")] = (-0.3, 0.0, 0.0)
    return pose


def _room(camera: Camera, rng: np.random.Generator):
    from anonymizer.demo.synth import brick_texture, plank_texture
    from anonymizer.render.offscreen import SurfaceMesh

    half_x = WALL_DEPTH_M * camera.cx / camera.fx * 1.3 + 1.0
    top = -WALL_DEPTH_M * camera.cy / camera.fy * 1.3 - 1.0
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    floor = np.array([[-half_x, CAMERA_HEIGHT_M, 0.1], [half_x, CAMERA_HEIGHT_M, 0.1], [half_x, CAMERA_HEIGHT_M, WALL_DEPTH_M], [-half_x, CAMERA_HEIGHT_M, WALL_DEPTH_M]])
    wall = np.array([[-half_x, CAMERA_HEIGHT_M, WALL_DEPTH_M], [-half_x, top, WALL_DEPTH_M], [half_x, top, WALL_DEPTH_M], [half_x, CAMERA_HEIGHT_M, WALL_DEPTH_M]])
    planks, (plank_w, plank_d) = plank_texture(rng)
    bricks, (brick_w, brick_h) = brick_texture(rng)
    return [
        SurfaceMesh(floor, faces, uv=np.stack([floor[:, 0] / plank_w, floor[:, 2] / plank_d], 1), texture=planks),
        SurfaceMesh(wall, faces[:, ::-1], uv=np.stack([wall[:, 0] / brick_w, (CAMERA_HEIGHT_M - wall[:, 1]) / brick_h], 1), texture=bricks),
    ]


class SceneSynth:
    """Renders scenes of :class:`Walker` people with ground truth. Use as a context manager.

    Args:
        walkers: the people.
        width, height: frame size in pixels.
        fps: frames per second of the motion.
        seed: room textures.
    """

    def __init__(self, walkers: Sequence[Walker], width: int = 640, height: int = 480, fps: float = 25.0, seed: int = 0):
        from anonymizer.demo.synth import body_colours
        from anonymizer.render.offscreen import SceneLight, SceneRenderer

        self.walkers = list(walkers)
        self.fps = fps
        self.camera = scene_camera(width, height)
        self.body = load_body_model("anny")
        self._faces = self.body.faces.numpy()
        self._phenotypes = []
        self._colours = []
        for walker in self.walkers:
            age = float(years_to_age_param(torch.tensor(walker.age_years, dtype=torch.float64)))
            phenotype = torch.tensor([[walker.gender, age, 0.5, 0.5, 0.5, 0.5]], dtype=torch.float32)
            self._phenotypes.append(phenotype)
            self._colours.append(body_colours(self.body, phenotype, np.random.default_rng(walker.seed)))
        lights = (SceneLight((0.3, 0.7, 0.65), 0.5), SceneLight((0.0, 0.0, 1.0), 0.22))
        self._renderer = SceneRenderer(self.camera, background_rgb=(0.5, 0.5, 0.5), ambient=0.33, lights=lights)
        for mesh in _room(self.camera, np.random.default_rng(seed)):
            self._renderer.add_static(mesh)
        # Renders one person alone, for the visibility of people whose outlines overlap.
        self._mask_renderer = SceneRenderer(self.camera, background_rgb=(0.0, 0.0, 0.0), ambient=1.0, lights=())

    def _pose_people(self, frames: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per walker: vertices (B, V, 3) and keypoints (B, 23, 3), metres, camera frame."""
        facing = self.body.camera_facing_orient(1).double()[0].numpy()
        t = np.asarray(frames, dtype=np.float64) / self.fps
        return [self._posed(phenotype, *self._motion(p, t, facing)) for p, phenotype in enumerate(self._phenotypes)]

    def _motion(self, person: int, t: np.ndarray, facing: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Person ``person``'s root orientation (B, 3) axis-angle, translation (B, 3) and body pose
        (B, bones, 3) at times ``t`` (B,) seconds; ``facing`` (3,) is the orientation facing the camera.

        The one place a scene's motion is decided: a subclass that moves people otherwise (the
        tracking benchmark's sitting, lying and turning people) overrides this alone.
        """
        walker = self.walkers[person]
        orient = np.stack([(Rotation.from_euler("y", -math.radians(walker.yaw_deg)) * Rotation.from_rotvec(facing)).as_rotvec()] * len(t))
        return orient, walker.position(t), walker.gait(t)

    def _posed(self, phenotype: torch.Tensor, orient: np.ndarray, transl: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (B, V, 3) and keypoints (B, 23, 3) of one person in that motion, standing on the floor."""
        with torch.no_grad():
            posed = self.body.pose(
                phenotype,
                torch.tensor(orient, dtype=torch.float32),
                torch.tensor(transl, dtype=torch.float32),
                torch.tensor(pose, dtype=torch.float32),
                vertices=True,
            )
        assert posed.vertices is not None
        verts = posed.vertices.double().numpy()
        joints = posed.keypoints.double().numpy()
        drop = CAMERA_HEIGHT_M - verts[:, :, 1].max(1)  # (B,) lowest vertex onto the floor
        verts[:, :, 1] += drop[:, None]
        joints[:, :, 1] += drop[:, None]
        return verts, joints

    def frames(self, n_frames: int) -> Iterator[SceneFrame]:
        """Render frames 0 .. n_frames - 1 with their ground truth."""
        from anonymizer.render.offscreen import SurfaceMesh

        camera = self.camera
        for start in range(0, n_frames, _BATCH):
            indices = list(range(start, min(start + _BATCH, n_frames)))
            posed = self._pose_people(indices)
            for k, index in enumerate(indices):
                meshes = [SurfaceMesh(verts[k], self._faces, vertex_rgb=colours) for (verts, _), colours in zip(posed, self._colours)]
                drawn = self._renderer.render(meshes)
                image, together = drawn.color, drawn.depth  # the room lies behind everyone
                projected = [verts[k, :, :2] / verts[k, :, 2:3] * (camera.fx, camera.fy) + (camera.cx, camera.cy) for verts, _ in posed]
                spans = np.array([[uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()] for uv in projected])
                people = []
                for p, ((verts, joints), uv) in enumerate(zip(posed, projected)):
                    others = np.delete(spans, p, axis=0)
                    apart = not len(others) or bool(
                        ((others[:, 0] > spans[p, 2]) | (others[:, 2] < spans[p, 0]) | (others[:, 1] > spans[p, 3]) | (others[:, 3] < spans[p, 1])).all()
                    )
                    if apart:
                        own_pixels = visible_pixels = 1  # nobody else's outline reaches this person's
                    else:
                        depth = self._mask_renderer.render([SurfaceMesh(verts[k], self._faces, rgb=(1.0, 1.0, 1.0))]).depth
                        own = depth > 0
                        own_pixels = int(own.sum())
                        visible_pixels = int((own & (np.abs(together - depth) < 1e-3)).sum())
                    # The share of the whole body in view: vertices off-frame count as hidden.
                    in_frame = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
                    fraction = float(in_frame.mean()) * visible_pixels / max(own_pixels, 1)
                    box = (
                        float(np.clip(uv[:, 0].min(), 0, camera.width)),
                        float(np.clip(uv[:, 1].min(), 0, camera.height)),
                        float(np.clip(uv[:, 0].max(), 0, camera.width)),
                        float(np.clip(uv[:, 1].max(), 0, camera.height)),
                    )
                    kp = joints[k, :, :2] / joints[k, :, 2:3] * (camera.fx, camera.fy) + (camera.cx, camera.cy)
                    people.append(PersonTruth(p, kp, box, fraction, float(joints[k, :, 2].mean())))
                yield SceneFrame(index, image, people)

    def close(self) -> None:
        self._renderer.close()
        self._mask_renderer.close()

    def __enter__(self) -> "SceneSynth":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

