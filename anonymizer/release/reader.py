"""The objects :func:`open` returns: a release, its subjects and sessions, frames.

Only numpy is imported with the module, pyarrow when frames are first read; PyTorch (:meth:`Release.torch_dataset`) and the
body model (:meth:`Session.vertices`) are imported when first used, so the reader installs and imports on its own. Reading
the MCAP shard and verifying a release are the full package's, which sits above the reader
(:func:`anonymizer.package.mcap_shard.read_session_mcap`, :func:`anonymizer.package.release.verify_release`).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from anonymizer.release.errors import ReleaseError
from anonymizer.release.layout import CAMERA_FRAME, DATA_DIR, MANIFEST_NAME, SUBJECT_FILE, SUBJECTS_DIR
from anonymizer.release.records import Camera, ManifestRecord, SessionRecord, SubjectRecord, WorldRecord

# Frame-table columns and the numpy dtype each becomes.
ARRAY_FIELDS: dict[str, np.dtype] = {
    "frame": np.dtype(np.int64),
    "time_s": np.dtype(np.float64),
    "global_orient": np.dtype(np.float32),
    "transl": np.dtype(np.float32),
    "body_pose": np.dtype(np.float32),
    "joints3d": np.dtype(np.float32),
    "keypoints2d": np.dtype(np.float32),
    "has_keypoints": np.dtype(bool),
    "observed": np.dtype(bool),
    "reprojection_error_px": np.dtype(np.float32),
    # The world frame (z up against gravity, the floor z = 0): NaN where has_world is False.
    "has_world": np.dtype(bool),
    "global_orient_world": np.dtype(np.float32),
    "transl_world": np.dtype(np.float32),
    "joints3d_world": np.dtype(np.float32),
}
WORLD_FIELDS = ("global_orient_world", "transl_world", "joints3d_world")


def _column_array(column, dtype: np.dtype) -> np.ndarray:
    """A (nested fixed-size list) pyarrow column as an (N, *shape) numpy array."""
    import pyarrow as pa

    array = column.combine_chunks()
    shape = [len(array)]
    while pa.types.is_fixed_size_list(array.type):
        shape.append(array.type.list_size)
        array = array.flatten()
    return array.to_numpy(zero_copy_only=False).astype(dtype, copy=False).reshape(shape)


@dataclass(frozen=True)
class Frame:
    """One frame of one session (NB posed bones, K keypoints, P shape parameters)."""

    subject_id: str
    session_id: str
    frame: int
    time_s: float
    global_orient: np.ndarray  # (3,) axis-angle, radians, camera frame
    transl: np.ndarray  # (3,) metres, camera frame
    body_pose: np.ndarray  # (NB, 3) axis-angle, radians
    joints3d: np.ndarray  # (K, 3) metres, camera frame
    keypoints2d: np.ndarray  # (K, 3) x px, y px, confidence; NaN where not detected
    has_keypoints: bool
    observed: bool
    reprojection_error_px: float
    phenotype: np.ndarray  # (P,) shape parameters, Session.phenotype_labels order
    intrinsics: np.ndarray  # (3, 3) pinhole K of the source camera, pixels
    # The same in the session's world frame (Session.world); None where it has none.
    global_orient_world: np.ndarray | None = None  # (3,) axis-angle, radians
    transl_world: np.ndarray | None = None  # (3,) metres; the root's z is its height above the floor
    joints3d_world: np.ndarray | None = None  # (K, 3) metres


class Session:
    """One session (clip) of one subject."""

    def __init__(self, release: Release, subject: Subject, document: SessionRecord):
        self.release = release
        self.subject = subject
        self.document = document
        self.session_id = document.session_id

    def __repr__(self) -> str:
        return f"Session({self.subject.subject_id}/{self.session_id}, {self.n_frames} frames)"

    @property
    def n_frames(self) -> int:
        return self.document.n_frames

    @property
    def fps(self) -> float:
        return self.document.fps

    @property
    def phenotype(self) -> dict[str, float]:
        return dict(self.document.phenotype)

    @property
    def phenotype_labels(self) -> tuple[str, ...]:
        return tuple(self.document.phenotype)

    @property
    def camera(self) -> Camera:
        return self.document.camera

    @property
    def coordinate_frame(self) -> str:
        """What the session's positions and orientations (``transl``, ``joints3d``, ...) are in, plainly."""
        return CAMERA_FRAME

    @property
    def coordinate_frames(self) -> tuple[str, ...]:
        """``("camera",)``, or ``("camera", "world")`` where the camera and floor were calibrated."""
        return self.document.coordinate_frames

    @property
    def world(self) -> WorldRecord | None:
        """The gravity-aligned world frame (``*_world`` fields are in it), or None:
        :attr:`world_absent` says why."""
        return self.document.world

    @property
    def world_absent(self) -> str | None:
        return self.document.world_absent

    @property
    def formats(self) -> tuple[str, ...]:
        """The session's own files (``mcap``, ``usd``, ``bvh``, ``gltf``, ``npz``), sorted."""
        return tuple(sorted(self.document.files))

    def file(self, fmt: str) -> Path:
        """The session's file of a format (``mcap``, ``usd``, ``bvh``, ``gltf``, ``npz``)."""
        if fmt not in self.document.files:
            raise ReleaseError(f"session {self.session_id} has no {fmt} file", str(self.release.path))
        return self.subject.folder / self.document.files[fmt]

    def arrays(self, fields: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """The session's frames from the frame table: field -> (T, ...) numpy array, by frame.

        ``fields`` defaults to every array field (:data:`ARRAY_FIELDS`) the frame table holds (the
        world-frame ones since table version 1.3.0; NaN in sessions without a world frame).
        """
        fields = list(fields or [f for f in ARRAY_FIELDS if f in self.release._dataset.schema.names])
        unknown = [f for f in fields if f not in ARRAY_FIELDS]
        if unknown:
            raise ReleaseError(f"unknown fields {unknown}; known: {list(ARRAY_FIELDS)}")
        import pyarrow.dataset as ds  # imports pandas where installed: only when frames are read

        columns = list(dict.fromkeys(["frame", *fields]))
        table = self.release._dataset.to_table(
            columns=columns,
            filter=(ds.field("subject_id") == self.subject.subject_id) & (ds.field("session_id") == self.session_id),
        )
        if table.num_rows != self.n_frames:
            raise ReleaseError(
                f"frame table holds {table.num_rows} rows of session {self.session_id}, expected {self.n_frames}",
                str(self.release.path),
            )
        order = np.argsort(table.column("frame").to_numpy(), kind="stable")
        return {name: _column_array(table.column(name), ARRAY_FIELDS[name])[order] for name in fields}

    def frames(self) -> Iterator[Frame]:
        """Every frame of the session, in order."""
        a = self.arrays()
        phenotype = np.array(list(self.document.phenotype.values()), np.float32)
        intrinsics = self.camera.intrinsics
        for i in range(self.n_frames):
            yield Frame(
                subject_id=self.subject.subject_id,
                session_id=self.session_id,
                frame=int(a["frame"][i]),
                time_s=float(a["time_s"][i]),
                global_orient=a["global_orient"][i],
                transl=a["transl"][i],
                body_pose=a["body_pose"][i],
                joints3d=a["joints3d"][i],
                keypoints2d=a["keypoints2d"][i],
                has_keypoints=bool(a["has_keypoints"][i]),
                observed=bool(a["observed"][i]),
                reprojection_error_px=float(a["reprojection_error_px"][i]),
                phenotype=phenotype,
                intrinsics=intrinsics,
                **({name: a[name][i] for name in WORLD_FIELDS} if self.world is not None else {}),
            )

    def motion(self) -> dict[str, Any]:
        """The session's AMASS-like ``.npz`` (see :mod:`anonymizer.package.npz`) as a dict."""
        with np.load(self.file("npz"), allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}

    def vertices(
        self,
        frames: slice | Sequence[int] | np.ndarray | None = None,
        *,
        model_path: str | Path | None = None,
        kid_template_path: str | Path | None = None,
    ) -> np.ndarray:
        """(N, V, 3) meshes of the given frames (positions in the session, default all).

        Regenerated from the stored parameters with the release's body model; metres, OpenCV
        camera frame, like the joints. Memory is N x V x 12 bytes: ask for a range at a time.
        An SMPL-A release needs the user's licensed ``model_path`` and ``kid_template_path``.
        """
        from anonymizer.release.meshes import body_mesh_model

        a = self.arrays(["global_orient", "transl", "body_pose"])
        index = np.arange(self.n_frames)[frames if frames is not None else slice(None)]
        files = (str(model_path) if model_path else None, str(kid_template_path) if kid_template_path else None)
        model = body_mesh_model(self.subject.body_model, *files)
        return model.vertices(self.phenotype, self.subject.pose_bones, a["global_orient"][index], a["transl"][index], a["body_pose"][index])

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) triangle vertex indices of the body model's mesh."""
        from anonymizer.release.meshes import body_mesh_model

        return body_mesh_model(self.subject.body_model).faces


class Subject:
    """One pseudonymous subject and its sessions."""

    def __init__(self, release: Release, folder: Path, document: SubjectRecord):
        self.release = release
        self.folder = folder
        self.document = document
        self.subject_id = document.subject_id
        self.body_model = document.body_model
        self.pose_bones = tuple(document.pose_bones)
        self.keypoint_names = tuple(document.keypoint_names)
        self.sessions: dict[str, Session] = {s.session_id: Session(release, self, s) for s in document.sessions}

    def __repr__(self) -> str:
        return f"Subject({self.subject_id}, {len(self.sessions)} sessions)"


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ReleaseError(f"unreadable ({exc})", str(path)) from None


class Release:
    """A release folder opened for reading."""

    def __init__(self, path: Path):
        self.path = path
        self.manifest = ManifestRecord.from_json(_read_json(path / MANIFEST_NAME), path / MANIFEST_NAME)
        self.subjects: dict[str, Subject] = {}
        for subject_id in self.manifest.subjects:
            folder = path / SUBJECTS_DIR / subject_id
            document = SubjectRecord.from_json(_read_json(folder / SUBJECT_FILE), folder / SUBJECT_FILE)
            self.subjects[subject_id] = Subject(self, folder, document)

    def __repr__(self) -> str:
        return f"Release({self.manifest.dataset} {self.manifest.version}, {len(self.subjects)} subjects)"

    @property
    def body_model(self) -> str:
        return self.manifest.body_model

    @property
    def sessions(self) -> list[Session]:
        """Every session of every subject, by subject then session id."""
        return [s for subject in self.subjects.values() for s in subject.sessions.values()]

    def frames(self) -> Iterator[Frame]:
        for session in self.sessions:
            yield from session.frames()

    @functools.cached_property
    def _dataset(self):
        import pyarrow.dataset as ds

        shards = sorted((self.path / DATA_DIR).glob("*.parquet"))
        if not shards:
            raise ReleaseError("no Parquet shards in data/", str(self.path))
        return ds.dataset([str(p) for p in shards], format="parquet")

    def torch_dataset(self, window: int | None = None, stride: int = 1, fields: Sequence[str] | None = None):
        """A PyTorch dataset of frames (``window=None``) or of windows of consecutive frames."""
        try:
            from anonymizer.release.torch_data import FrameDataset
        except ImportError as exc:
            raise ReleaseError(f"PyTorch datasets need torch: pip install 'anonymizer-reader[torch]' ({exc.name} missing)") from None
        return FrameDataset(self, window=window, stride=stride, fields=fields)

    def info(self) -> dict[str, Any]:
        """What the release holds, from its manifest and subject documents alone (JSON-able)."""
        from anonymizer.release.summary import release_info

        return release_info(self)


def find_releases(path: str | Path) -> list[Path]:
    """The release folders at or under ``path``: itself if it holds a manifest, else any
    ``<name>/<version>/`` below it that does."""
    path = Path(path)
    if (path / MANIFEST_NAME).is_file():
        return [path]
    return sorted(p.parent for p in path.glob(f"*/*/{MANIFEST_NAME}") if p.is_file())


def open(path: str | Path) -> Release:  # noqa: A001 - the documented one-line entry point
    """Open a release folder, or the one release under ``path``."""
    path = Path(path)
    releases = find_releases(path) if path.is_dir() else []
    if len(releases) != 1:
        found = ", ".join(str(r) for r in releases) or "none"
        raise ReleaseError(f"expected one release (a folder with {MANIFEST_NAME}), found {found}", str(path))
    return Release(releases[0])

