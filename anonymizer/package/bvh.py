"""BVH export of a session's skeleton animation, and a strict reader for checking it.

The hierarchy is the root and the bones the fit poses (every other bone keeps its reference
pose, so leaving it out changes no position: its offset is folded into its posed descendant's).
Joint names are the body model's bone names. Units are metres; axes are Y up with the
character facing +Z in the zero pose, which is the body model's reference pose. The root has
six channels (``Xposition Yposition Zposition Zrotation Xrotation Yrotation``), every other
joint three; rotations are intrinsic Z, X, Y Euler angles in degrees, as BVH readers expect.
Leaves end in an ``End Site`` at their first child bone's head.

A frame line holds 6 + 3 x len(pose_bones) numbers; the file streams, so memory holds one batch.
Root positions follow the fit's camera frame turned Y up (x right, y up, z toward the camera).

Any rig exports: anny's, or SMPL-A's (:meth:`SkeletonRig.from_smpl`: its 24 joints, offsets from
the subject's shaped rest joints). BVH carries no mesh, so an SMPL-A BVH holds no licensed
geometry beyond joint offsets; SMPL's pose correctives are a mesh effect and have no BVH form.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from anonymizer.package.ledger import FileLedger, HashingFile, SealedOutput
from anonymizer.package.rig import ANNY_TO_Y_UP, CV_TO_Y_UP, SkeletonRig
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo

logger = logging.getLogger(__name__)

ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
# anny's body frame (z up, facing -y) -> BVH's (y up, facing +z).
BODY_TO_BVH = ANNY_TO_Y_UP  # anny's; each rig names its own (SkeletonRig.body_to_y_up)
_END_SITE_LENGTH = 0.05  # metres, for a leaf bone without a child bone


@dataclass(frozen=True)
class BvhSkeleton:
    """The reduced hierarchy: the rig's animated joints, each under its nearest animated ancestor."""

    names: tuple[str, ...]
    parents: np.ndarray  # (A,) index into names, -1 for the root
    offsets: np.ndarray  # (A, 3) metres, BVH axes, from the parent's head
    end_sites: dict[int, np.ndarray]  # leaf index -> (3,) offset of its end site

    def order(self) -> list[int]:
        """Joint indices in the order the file lists them (depth first, children by index)."""
        out: list[int] = []
        stack = [0]
        while stack:
            index = stack.pop()
            out.append(index)
            stack.extend(reversed(np.flatnonzero(self.parents == index).tolist()))
        return out

    @classmethod
    def of(cls, rig: SkeletonRig) -> BvhSkeleton:
        animated = [int(j) for j in rig.animated]
        position = {j: i for i, j in enumerate(animated)}
        reference = _reference_world(rig)
        heads = reference[:, :3, 3]  # (J, 3) body frame
        parents = []
        for j in animated:
            ancestor = rig.parents[j]
            while ancestor >= 0 and ancestor not in position:
                ancestor = rig.parents[ancestor]
            parents.append(position[ancestor] if ancestor >= 0 else -1)
        parents_arr = np.array(parents)
        offsets = np.zeros((len(animated), 3))
        for i, j in enumerate(animated):
            if parents_arr[i] >= 0:
                offsets[i] = rig.body_to_y_up @ (heads[j] - heads[animated[parents_arr[i]]])
        end_sites = {}
        for i, j in enumerate(animated):
            if i in parents_arr:
                continue
            children = np.flatnonzero(rig.parents == j)
            if len(children):
                end_sites[i] = rig.body_to_y_up @ (heads[children[0]] - heads[j])
            else:
                end_sites[i] = rig.body_to_y_up @ (reference[j, :3, 1] * _END_SITE_LENGTH)
        return cls(tuple(rig.joint_names[j] for j in animated), parents_arr, offsets, end_sites)

    @property
    def n_channels(self) -> int:
        return len(ROOT_CHANNELS) + len(JOINT_CHANNELS) * (len(self.names) - 1)


def _reference_world(rig: SkeletonRig) -> np.ndarray:
    """(J, 4, 4) the reference pose (every delta the identity) in the body frame."""
    return rig.world_transforms(rig.reference_local[rig.animated][None])[0]


def bvh_motion(rig: SkeletonRig, batch: FrameBatch) -> np.ndarray:
    """(T, C) BVH channel values of a batch: root position (metres) then Euler angles (degrees).

    With ``W_j`` a joint's posed world pose and ``Q_j`` its reference pose, its BVH world rotation
    is ``A_j = C rot(W_j Q_j^-1) B^T`` (C: camera -> Y up, B: body -> BVH axes); channels hold
    ``A_parent^T A_j``.
    """
    local = rig.local_transforms(batch.global_orient, batch.transl, batch.body_pose)
    world = rig.world_transforms(local)[:, rig.animated]  # (T, A, 4, 4) camera frame
    reference = _reference_world(rig)[rig.animated]  # (A, 4, 4) body frame
    c = CV_TO_Y_UP[:3, :3]
    rotation = c @ world[..., :3, :3] @ np.swapaxes(reference[..., :3, :3], -1, -2) @ rig.body_to_y_up.T
    skeleton = BvhSkeleton.of(rig)
    relative = rotation.copy()
    has_parent = skeleton.parents >= 0
    relative[:, has_parent] = np.swapaxes(rotation[:, skeleton.parents[has_parent]], -1, -2) @ rotation[:, has_parent]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock: any valid angles are fine
        euler = Rotation.from_matrix(relative.reshape(-1, 3, 3)).as_euler("ZXY", degrees=True)
    euler = euler.reshape(len(batch), -1, 3)[:, skeleton.order()].reshape(len(batch), -1)
    root_position = world[:, 0, :3, 3] @ c.T
    return np.concatenate([root_position, euler], axis=1)


class SessionBvhWriter(SealedOutput):
    """Context manager writing one session's BVH file; ``write`` takes frame batches."""

    def __init__(self, path: str | Path, info: SessionInfo, rig: SkeletonRig, ledger: FileLedger | None = None):
        super().__init__(path, ledger)
        self.info = info
        self.rig = rig
        self.skeleton = BvhSkeleton.of(rig)
        self._sequence = FrameSequence(info)
        self._file: HashingFile | None = None

    def _open(self) -> None:
        self._file = HashingFile(self.tmp)
        self._text(_hierarchy(self.skeleton))
        self._text(f"MOTION\nFrames: {self.info.n_frames}\nFrame Time: {1.0 / self.info.fps:.8f}\n")

    def _text(self, text: str) -> None:
        assert self._file is not None
        self._file.write(text.encode("ascii"))

    def write(self, batch: FrameBatch) -> None:
        self._sequence.admit(batch)
        motion = bvh_motion(self.rig, batch)
        lines = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in motion.tolist())
        self._text(lines + "\n" if lines else "")

    def _finish(self) -> tuple[int, str]:
        assert self._file is not None
        self._sequence.require_complete()
        self._file.close()
        return self._file.size, self._file.sha256

    def _abort(self) -> None:
        if self._file is not None:
            self._file.close()


def _hierarchy(skeleton: BvhSkeleton) -> str:
    lines = ["HIERARCHY"]

    def emit(index: int, depth: int) -> None:
        pad = "  " * depth
        kind = "ROOT" if skeleton.parents[index] < 0 else "JOINT"
        channels = ROOT_CHANNELS if skeleton.parents[index] < 0 else JOINT_CHANNELS
        lines.append(f"{pad}{kind} {skeleton.names[index]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET " + " ".join(f"{v:.6f}" for v in skeleton.offsets[index]))
        lines.append(f"{pad}  CHANNELS {len(channels)} " + " ".join(channels))
        for child in np.flatnonzero(skeleton.parents == index):
            emit(int(child), depth + 1)
        if index in skeleton.end_sites:
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET " + " ".join(f"{v:.6f}" for v in skeleton.end_sites[index]))
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class BvhData:
    """A parsed BVH file."""

    names: tuple[str, ...]
    parents: np.ndarray  # (N,) -1 for the root
    offsets: np.ndarray  # (N, 3)
    channels: tuple[tuple[str, ...], ...]
    frame_time: float
    motion: np.ndarray  # (frames, sum of channels)


class BvhError(ValueError):
    """A BVH file does not parse."""


def read_bvh(path: str | Path) -> BvhData:
    """Parse a BVH file strictly; raise :class:`BvhError` saying where it fails."""
    tokens = Path(path).read_text(encoding="ascii").split()
    at = 0

    def take(expected: str | None = None) -> str:
        nonlocal at
        if at >= len(tokens):
            raise BvhError("unexpected end of file")
        token = tokens[at]
        at += 1
        if expected is not None and token != expected:
            raise BvhError(f"expected {expected!r}, found {token!r} (token {at})")
        return token

    def number() -> float:
        token = take()
        try:
            value = float(token)
        except ValueError:
            raise BvhError(f"expected a number, found {token!r} (token {at})") from None
        if not np.isfinite(value):
            raise BvhError(f"non-finite number (token {at})")
        return value

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []

    def joint(parent: int) -> None:
        index = len(names)
        names.append(take())
        parents.append(parent)
        take("{")
        take("OFFSET")
        offsets.append([number() for _ in range(3)])
        take("CHANNELS")
        count = int(number())
        channels.append(tuple(take() for _ in range(count)))
        while True:
            token = take()
            if token == "}":
                return
            if token == "JOINT":
                joint(index)
            elif token == "End":
                take("Site")
                take("{")
                take("OFFSET")
                [number() for _ in range(3)]
                take("}")
            else:
                raise BvhError(f"unexpected {token!r} in joint {names[index]} (token {at})")

    take("HIERARCHY")
    take("ROOT")
    joint(-1)
    take("MOTION")
    take("Frames:")
    frames = int(number())
    take("Frame")
    take("Time:")
    frame_time = number()
    width = sum(len(c) for c in channels)
    values = tokens[at:]
    if len(values) != frames * width:
        raise BvhError(f"{len(values)} motion values, expected {frames} frames x {width} channels")
    try:
        motion = np.array(values, dtype=np.float64).reshape(frames, width)
    except ValueError as exc:
        raise BvhError(f"motion values do not parse ({exc})") from None
    if not np.isfinite(motion).all():
        raise BvhError("non-finite motion values")
    return BvhData(tuple(names), np.array(parents), np.array(offsets), tuple(channels), frame_time, motion)


def verify_bvh(path: str | Path, expected_frames: int | None = None) -> list[str]:
    """Problems with a BVH file: it does not parse, or has another frame count than expected."""
    try:
        data = read_bvh(path)
    except (BvhError, OSError, UnicodeDecodeError) as exc:
        return [f"{path}: invalid BVH ({exc})"]
    if expected_frames is not None and len(data.motion) != expected_frames:
        return [f"{path}: {len(data.motion)} frames, the session has {expected_frames}"]
    return []
