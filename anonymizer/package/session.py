"""A subject's session as the shard writers see it: static facts once, frames in batches.

Writers take :class:`FrameBatch` arrays, not per-frame records, so the per-frame cost is numpy
work and memory holds one batch (``batch_size`` frames) however long the session.
:func:`fit_batches` turns the fit's and tracker's record streams into batches.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

import numpy as np

from anonymizer.audit.records import ReleasedShape
from anonymizer.core.errors import StageError
from anonymizer.core.records import Camera, FitFrame, FitTrack, Person2D
from anonymizer.package.world import WorldFrame

DEFAULT_BATCH = 1024


@dataclass(frozen=True)
class SessionInfo:
    """What is fixed over one session of one subject."""

    subject_id: str
    session_id: str
    body_model: str
    phenotype: dict[str, float]
    pose_bones: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    fps: float
    first_frame: int
    n_frames: int
    height_m: float
    camera: Camera
    age_years: float | None = None
    height_sd_m: float | None = None
    world: WorldFrame | None = None  # None: no calibrated camera and floor, camera frame only
    age_band_years: tuple[float, float] | None = None  # [low, high) years holding age_years; None: no age or no bands

    @classmethod
    def from_fit(
        cls,
        track: FitTrack,
        session_id: str,
        fps: float,
        camera: Camera,
        keypoint_names: Iterable[str],
        shape: ReleasedShape | None = None,
        world: WorldFrame | None = None,
        age_bands_years: Sequence[float] | None = None,
    ) -> SessionInfo:
        """The session of a fitted track, with the shape it is released with.

        ``shape`` (the run's :class:`~anonymizer.audit.records.ReleasedShape` of this track)
        replaces the fitted phenotype, height, its uncertainty and age; None releases the fit's.
        ``world``: the session's gravity-aligned frame (:func:`~anonymizer.package.world.world_frame`)
        where the camera and floor were calibrated. ``age_bands_years``: the run's age-band edges
        (:class:`~anonymizer.audit.config.ReidConfig`), which name the band of the released age.
        """
        if shape is not None and (shape.track_id, shape.subject_id) != (track.track_id, track.subject_id):
            raise StageError("package", session_id, f"the released shape of track {shape.track_id} was given for track {track.track_id}")
        age_years = shape.age_years if shape is not None else track.age_years
        return cls(
            subject_id=track.subject_id,
            session_id=session_id,
            body_model=track.body_model,
            phenotype=dict(shape.phenotype if shape is not None else track.phenotype),
            pose_bones=tuple(track.pose_bones),
            keypoint_names=tuple(keypoint_names),
            fps=fps,
            first_frame=track.first_frame,
            n_frames=track.n_frames,
            height_m=shape.height_m if shape is not None else track.height_m,
            camera=camera,
            age_years=age_years,
            height_sd_m=shape.height_sd_m if shape is not None else track.height_sd_m,
            world=world,
            age_band_years=age_band(age_years, age_bands_years) if age_years is not None and age_bands_years else None,
        )

    @property
    def n_bones(self) -> int:
        return len(self.pose_bones)

    @property
    def n_keypoints(self) -> int:
        return len(self.keypoint_names)


def age_band(age_years: float, edges: Sequence[float]) -> tuple[float, float]:
    """The band ``[edges[i], edges[i + 1])`` holding ``age_years``; ages outside the edges take the
    first or last band, as the age-band mitigation does (:func:`anonymizer.shapes.generalise.age_band_template`)."""
    if len(edges) < 2:
        raise ValueError(f"age bands need at least two edges, got {list(edges)}")
    band = max(0, min(len(edges) - 2, int(np.searchsorted(edges, age_years, side="right")) - 1))
    return float(edges[band]), float(edges[band + 1])


@dataclass(frozen=True)
class FrameBatch:
    """Consecutive frames of one session (T frames, NB posed bones, K keypoints).

    Attributes:
        frame: (T,) int64 clip frame indices, consecutive.
        global_orient: (T, 3) axis-angle, radians, camera frame.
        transl: (T, 3) metres, camera frame.
        body_pose: (T, NB, 3) axis-angle per posed bone, radians.
        joints3d: (T, K, 3) metres, camera frame.
        keypoints2d: (T, K, 3) x px, y px, confidence; NaN where ``has_keypoints`` is False.
        has_keypoints: (T,) bool, whether the subject was detected in the frame.
        reprojection_error_px: (T,) float.
        observed: (T,) bool, False where the frame was interpolated.
        joints_observed: (T, K) bool, True where the fit used a detection of the keypoint (False
            out of view, rejected as a detector error, or in an interpolated frame); None where
            the fit records predate it, read as every keypoint of a fitted frame.
    """

    frame: np.ndarray
    global_orient: np.ndarray
    transl: np.ndarray
    body_pose: np.ndarray
    joints3d: np.ndarray
    keypoints2d: np.ndarray
    has_keypoints: np.ndarray
    reprojection_error_px: np.ndarray
    observed: np.ndarray
    joints_observed: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frame)

    def check(self, info: SessionInfo) -> None:
        """Raise :class:`StageError` unless shapes fit ``info`` and values are finite."""
        n = len(self.frame)
        expected = {
            "global_orient": (n, 3),
            "transl": (n, 3),
            "body_pose": (n, info.n_bones, 3),
            "joints3d": (n, info.n_keypoints, 3),
            "keypoints2d": (n, info.n_keypoints, 3),
            "has_keypoints": (n,),
            "reprojection_error_px": (n,),
            "observed": (n,),
        }
        if self.joints_observed is not None:
            expected["joints_observed"] = (n, info.n_keypoints)
        for name, shape in expected.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise StageError("package", info.session_id, f"{name} is {value.shape}, expected {shape}")
            if name != "keypoints2d" and value.dtype.kind == "f" and not np.isfinite(value).all():
                raise StageError("package", info.session_id, f"{name} holds non-finite values")
        if not np.isfinite(self.keypoints2d[self.has_keypoints]).all():
            raise StageError("package", info.session_id, "keypoints2d holds non-finite values")
        if n and np.any(np.diff(self.frame) != 1):
            raise StageError("package", info.session_id, "frames of a batch are not consecutive")


class FrameSequence:
    """Checks that batches continue one another and cover the session exactly."""

    def __init__(self, info: SessionInfo):
        self.info = info
        self.next_frame = info.first_frame

    def admit(self, batch: FrameBatch) -> None:
        batch.check(self.info)
        if len(batch) == 0:
            return
        if int(batch.frame[0]) != self.next_frame:
            raise StageError(
                "package", self.info.session_id, f"batch starts at frame {int(batch.frame[0])}, "
                f"expected {self.next_frame}"
            )
        if self.next_frame + len(batch) > self.info.first_frame + self.info.n_frames:
            raise StageError("package", self.info.session_id, "more frames than the session has")
        self.next_frame += len(batch)

    @property
    def written(self) -> int:
        return self.next_frame - self.info.first_frame

    def require_complete(self) -> None:
        if self.written != self.info.n_frames:
            raise StageError(
                "package", self.info.session_id, f"{self.written} frames written, session has "
                f"{self.info.n_frames}"
            )


def fit_batches(
    info: SessionInfo,
    frames: Iterable[FitFrame],
    keypoints2d: Iterable[tuple[int, Person2D]],
    batch_size: int = DEFAULT_BATCH,
) -> Iterator[FrameBatch]:
    """Batches of one track's fit records, with its 2D keypoints where it was detected.

    Both streams must be in increasing frame order; they are merged as consumed, so neither is
    held in memory. Frames without a fit record (outside the track) are an error.
    """
    # Keypoints sort before the fit record of the same frame, so they are pending when it comes.
    points = ((frame, 0, person) for frame, person in keypoints2d)
    fits = ((f.frame, 1, f) for f in frames)
    pending: dict[int, Person2D] = {}
    rows: list[tuple[FitFrame, Person2D | None]] = []
    for frame, kind, item in heapq.merge(fits, points, key=lambda entry: entry[:2]):
        if kind == 0:
            pending[frame] = item
            continue
        rows.append((item, pending.pop(frame, None)))
        pending.clear()  # keypoints of earlier frames belong to frames outside the track
        if len(rows) == batch_size:
            yield _batch(info, rows)
            rows = []
    if rows:
        yield _batch(info, rows)


def _batch(info: SessionInfo, rows: list[tuple[FitFrame, Person2D | None]]) -> FrameBatch:
    n, k = len(rows), info.n_keypoints
    keypoints = np.full((n, k, 3), np.nan)
    has = np.zeros(n, dtype=bool)
    for i, (_, person) in enumerate(rows):
        if person is not None:
            keypoints[i] = person.keypoints
            has[i] = True
    return FrameBatch(
        frame=np.array([fit.frame for fit, _ in rows], dtype=np.int64),
        global_orient=np.array([fit.global_orient for fit, _ in rows], dtype=np.float64),
        transl=np.array([fit.transl for fit, _ in rows], dtype=np.float64),
        body_pose=np.array([fit.body_pose for fit, _ in rows], dtype=np.float64).reshape(n, info.n_bones, 3),
        joints3d=np.array([fit.joints3d for fit, _ in rows], dtype=np.float64).reshape(n, k, 3),
        keypoints2d=keypoints,
        has_keypoints=has,
        reprojection_error_px=np.array([fit.reprojection_error_px for fit, _ in rows], dtype=np.float64),
        observed=np.array([fit.observed for fit, _ in rows], dtype=bool),
        joints_observed=np.array([fit.joints_observed for fit, _ in rows], dtype=bool).reshape(n, k)
        if all(fit.joints_observed is not None for fit, _ in rows) else None,
    )
