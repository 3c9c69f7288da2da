"""The release's JSON documents as the reader sees them: plain frozen dataclasses.

The writer validates these documents with pydantic and the release ships their JSON Schemas;
the reader needs neither (it installs with numpy and pyarrow alone), so it checks what it relies
on, the schema id and the fields it reads, and names the file when something is missing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from anonymizer.release.errors import ReleaseError
from anonymizer.release.layout import NO_WORLD_REASON, READABLE_SUBJECT_SCHEMA_IDS, SUBJECT_SCHEMA_ID


def _get(payload: dict[str, Any], key: str, source: Path) -> Any:
    try:
        return payload[key]
    except (KeyError, TypeError):
        raise ReleaseError(f"lacks {key!r}", str(source)) from None


def _fields(payload: Any, source: Path, **read: Callable[[Any], Any]) -> dict[str, Any]:
    """Each named field of ``payload`` passed through its reader (``fps=float``), read in the order
    given: a document missing several fields is reported for the first of them."""
    return {key: convert(_get(payload, key, source)) for key, convert in read.items()}


def _float_map(value: Any) -> dict[str, float]:
    return {str(k): float(v) for k, v in dict(value).items()}


def _str_map(value: Any) -> dict[str, str]:
    return {str(k): str(v) for k, v in dict(value).items()}


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


@dataclass(frozen=True)
class Camera:
    """Pinhole camera at the origin, OpenCV axes (x right, y down, z forward); pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) K matrix, float32."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float32)


@dataclass(frozen=True)
class WorldRecord:
    """A session's gravity-aligned world frame (z up against gravity, the floor z = 0)."""

    world_from_camera: np.ndarray  # (4, 4) float64: x_world = M @ (x_camera, 1), metres
    gravity: tuple[float, float, float]  # unit, world frame: (0, 0, -1)
    description: str

    @classmethod
    def from_json(cls, payload: Any, source: Path) -> WorldRecord:
        matrix = np.asarray(_get(payload, "world_from_camera", source), np.float64)
        if matrix.shape != (4, 4):
            raise ReleaseError(f"world_from_camera is {matrix.shape}, not 4 x 4", str(source))
        gravity = tuple(float(v) for v in _get(payload, "gravity", source))
        return cls(world_from_camera=matrix, gravity=gravity, description=str(_get(payload, "description", source)))  # type: ignore[arg-type]


@dataclass(frozen=True)
class SessionRecord:
    """One session's entry of ``subject.json`` (:class:`~anonymizer.package.messages.SessionDocument`)."""

    session_id: str
    fps: float
    first_frame: int
    n_frames: int
    observed_frames: int
    keypoint_frames: int
    phenotype: dict[str, float]  # label -> value, in the stored arrays' order
    height_m: float
    camera: Camera
    files: dict[str, str]  # format -> path relative to the subject folder
    age_years: float | None = None
    height_sd_m: float | None = None
    coordinate_frames: tuple[str, ...] = ("camera",)  # and "world" where world is set
    world: WorldRecord | None = None
    world_absent: str | None = NO_WORLD_REASON  # why there is no world frame; None with one

    @classmethod
    def from_json(cls, payload: dict[str, Any], source: Path) -> SessionRecord:
        cam = _get(payload, "camera", source)
        world = WorldRecord.from_json(payload["world"], source) if payload.get("world") is not None else None
        return cls(
            **_fields(payload, source, session_id=str, fps=float, first_frame=int, n_frames=int, observed_frames=int,
                      keypoint_frames=int, phenotype=_float_map, height_m=float),
            camera=Camera(**_fields(cam, source, fx=float, fy=float, cx=float, cy=float, width=int, height=int)),
            files=_str_map(_get(payload, "files", source)),
            age_years=_optional_float(payload.get("age_years")),
            height_sd_m=_optional_float(payload.get("height_sd_m")),
            # Sessions of Subject 1.0.0 predate the world frame: camera only.
            coordinate_frames=tuple(str(f) for f in payload.get("coordinate_frames", ["camera"])),
            world=world,
            world_absent=None if world is not None else str(payload.get("world_absent") or NO_WORLD_REASON),
        )


@dataclass(frozen=True)
class SubjectRecord:
    """``subjects/<subject>/subject.json`` (:class:`~anonymizer.package.messages.SubjectDocument`)."""

    subject_id: str
    body_model: str
    pose_bones: tuple[str, ...]
    keypoint_names: tuple[str, ...]
    sessions: tuple[SessionRecord, ...]

    @classmethod
    def from_json(cls, payload: Any, source: Path) -> SubjectRecord:
        if not isinstance(payload, dict) or payload.get("$schema") not in READABLE_SUBJECT_SCHEMA_IDS:
            found = payload.get("$schema") if isinstance(payload, dict) else type(payload).__name__
            raise ReleaseError(f"$schema is {found!r}, this reader reads {SUBJECT_SCHEMA_ID!r}", str(source))
        return cls(
            **_fields(payload, source, subject_id=str, body_model=str, pose_bones=tuple, keypoint_names=tuple),
            sessions=tuple(SessionRecord.from_json(s, source) for s in _get(payload, "sessions", source)),
        )


@dataclass(frozen=True)
class ManifestRecord:
    """What ``manifest.json`` says (:class:`~anonymizer.package.release.ReleaseManifest`)."""

    manifest_version: str
    dataset: str
    version: str
    license: str
    body_model: str
    subjects: tuple[str, ...]
    sessions: tuple[str, ...]
    frames: int
    gate: dict[str, Any]  # overrides, reason, waived: subject -> checks
    files: tuple[dict[str, Any], ...]  # path, size, sha256
    shape_mitigation: dict[str, Any] | None = None
    schema_versions: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_json(cls, payload: Any, source: Path) -> ManifestRecord:
        if not isinstance(payload, dict):
            raise ReleaseError("is not a JSON object", str(source))
        return cls(
            **_fields(payload, source, manifest_version=str, dataset=str, version=str, license=str, body_model=str,
                      subjects=tuple, sessions=tuple, frames=int, gate=dict, files=tuple),
            shape_mitigation=payload.get("shape_mitigation"),
            schema_versions=dict(payload.get("schema_versions", {})),
        )
