"""Synthetic sessions: plausible, deterministic motion for tests and benchmarks of the package's writers.

Nothing here comes from a person. Poses are smooth sums of sines per bone (radians), the body
walks on a circle in front of the camera, joints and keypoints are derived consistently with
a pinhole camera, and every tenth frame is marked interpolated with no detection.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Iterator

import numpy as np

from anonymizer.core.records import KEYPOINT_NAMES, Camera
from anonymizer.package.session import DEFAULT_BATCH, FrameBatch, SessionInfo

# anny's standing, camera-facing orientation (axis-angle): +90 degrees about x.
_FACING = np.array([np.pi / 2, 0.0, 0.0])
DEFAULT_PHENOTYPE = {"gender": 0.5, "age": 0.3, "muscle": 0.5, "weight": 0.5, "height": 0.5, "proportions": 0.5}


def synthetic_session(
    n_frames: int,
    *,
    subject_id: str = "s0000000000000000",
    session_id: str = "c0000000000000000",
    first_frame: int = 0,
    fps: float = 30.0,
    pose_bones: tuple[str, ...] | None = None,
    phenotype: dict[str, float] | None = None,
) -> SessionInfo:
    """A session's static facts (anny, 640x480 camera)."""
    if pose_bones is None:
        from anonymizer.body.anny_model import POSE_BONES

        pose_bones = POSE_BONES
    return SessionInfo(
        subject_id=subject_id,
        session_id=session_id,
        body_model="anny",
        phenotype=dict(phenotype or DEFAULT_PHENOTYPE),
        pose_bones=tuple(pose_bones),
        keypoint_names=KEYPOINT_NAMES,
        fps=fps,
        first_frame=first_frame,
        n_frames=n_frames,
        height_m=1.15,
        camera=Camera(fx=600.0, fy=600.0, cx=320.0, cy=240.0, width=640, height=480),
        age_years=6.0,
    )


def synthetic_batches(info: SessionInfo, batch_size: int = DEFAULT_BATCH, seed: int = 0) -> Iterator[FrameBatch]:
    """The session's frames in batches; the same ``seed`` gives the same values."""
    rng = np.random.default_rng(seed)
    nb, k = info.n_bones, info.n_keypoints
    amplitude = rng.uniform(0.05, 0.5, size=(nb, 3))
    frequency = rng.uniform(0.2, 1.5, size=(nb, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(nb, 3))
    offsets = rng.normal(scale=0.25, size=(k, 3))
    cam = info.camera
    for start in range(0, info.n_frames, batch_size):
        frame = np.arange(info.first_frame + start, info.first_frame + min(start + batch_size, info.n_frames))
        n = len(frame)
        t = frame / info.fps  # seconds
        transl = np.stack([0.8 * np.sin(0.2 * t), 0.3 + 0.02 * np.sin(2 * t), 3.5 + 0.8 * np.cos(0.2 * t)], axis=1)
        orient = np.tile(_FACING, (n, 1))
        orient[:, 1] = 0.2 * t % (2 * np.pi)
        pose = amplitude * np.sin(2 * np.pi * frequency * t[:, None, None] + phase)  # (T, NB, 3) radians
        joints = transl[:, None, :] + offsets[None] + 0.01 * np.sin(t)[:, None, None]  # (T, K, 3) metres
        projected = np.stack(
            [cam.fx * joints[..., 0] / joints[..., 2] + cam.cx, cam.fy * joints[..., 1] / joints[..., 2] + cam.cy], -1
        )
        confidence = np.clip(0.9 + 0.1 * np.sin(t)[:, None], 0, 1)[..., None] * np.ones((n, k, 1))
        observed = frame % 10 != 9
        keypoints = np.concatenate([projected, confidence], -1)
        keypoints[~observed] = np.nan
        yield FrameBatch(
            frame=frame.astype(np.int64),
            global_orient=orient,
            transl=transl,
            body_pose=pose,
            joints3d=joints,
            keypoints2d=keypoints,
            has_keypoints=observed.copy(),
            reprojection_error_px=1.0 + 0.5 * np.abs(np.sin(t)),
            observed=observed,
            # Legs out of view in two frames of seven: a child at the frame's lower edge.
            joints_observed=observed[:, None] & ~((frame % 7 < 2)[:, None] & (np.arange(k) >= 13)[None]),
        )


def with_ids(info: SessionInfo, subject_id: str, session_id: str) -> SessionInfo:
    return replace(info, subject_id=subject_id, session_id=session_id)
