"""The one interface every body model offers, and the factory that builds one by name.

A body model turns shape parameters and per-bone rotations into a posed mesh, its joints and the
23 keypoints the fit compares with 2D detections: COCO-17 followed by six foot points. Every
backend is batched over frames, differentiable in every input, runs in float32 or float64 and on
the device it was built for.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol, runtime_checkable

import torch

from anonymizer.core.errors import ConfigError

from anonymizer.core.records import KEYPOINT_NAMES  # noqa: F401 - the layout every body model regresses

BodyModelName = Literal["anny", "smpl-a"]


@dataclass(frozen=True)
class BodyOutput:
    """What one forward pass gives, in metres, in the frame ``global_orient``/``transl`` map into.

    ``joints`` are the model's own skeleton joints (SMPL: 24; anny: the head of each bone).
    ``vertices`` is None when the caller asked only for what a keypoint loss needs.
    """

    keypoints: torch.Tensor  # (B, 23, 3) in KEYPOINT_NAMES order
    joints: torch.Tensor  # (B, J, 3)
    vertices: torch.Tensor | None  # (B, V, 3)


@runtime_checkable
class BodyModel(Protocol):
    """A differentiable body model: shape and pose in; keypoints, joints, mesh and height out.

    Attributes:
        name: backend name, as :func:`load_body_model` takes it.
        device, dtype: where and in which precision every output is computed.
        faces: (F, 3) int64 triangles of the mesh, on the CPU.
        shape_labels: the meaning of each column of ``shape``.
        pose_bones: the bones ``body_pose`` rotates, in its order.
    """

    name: str
    device: torch.device
    dtype: torch.dtype
    faces: torch.Tensor
    shape_labels: tuple[str, ...]
    pose_bones: tuple[str, ...]

    def pose(
        self,
        shape: torch.Tensor,
        global_orient: torch.Tensor,
        transl: torch.Tensor,
        body_pose: torch.Tensor,
        *,
        vertices: bool = False,
    ) -> BodyOutput:
        """Pose the body.

        Args:
            shape: (1 or B, len(shape_labels)); one row is shared by every frame.
            global_orient: (B, 3) axis-angle of the whole body, radians.
            transl: (B, 3) metres.
            body_pose: (B, len(pose_bones), 3) axis-angle per bone, radians.
            vertices: also skin and return the full mesh; without it only what the keypoints
                need is computed.
        """
        ...

    def height(self, shape: torch.Tensor) -> torch.Tensor:
        """(P,) rest-pose standing height, metres, of (P, len(shape_labels)) shapes."""
        ...

    def initial_shape(self) -> torch.Tensor:
        """(1, len(shape_labels)) the shape a fit starts from: a child, as AionHMR starts."""
        ...

    def camera_facing_orient(self, batch: int) -> torch.Tensor:
        """(B, 3) global orientation that stands the body upright facing a camera (y down, z forward)."""
        ...


def load_body_model(
    name: BodyModelName,
    *,
    model_path: str | Path | None = None,
    kid_template_path: str | Path | None = None,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> BodyModel:
    """Build the body model called ``name``.

    Args:
        name: ``"anny"`` (embedded, needs no file) or ``"smpl-a"`` (SMPL with the AGORA kid
            shape direction; needs both files, which the user supplies under SMPL's licence).
        model_path: SMPL-format ``.pkl`` or ``.npz`` (``smpl-a`` only).
        kid_template_path: ``.npy`` kid template in SMPL topology (``smpl-a`` only).
        device: torch device string.
        dtype: ``torch.float32`` or ``torch.float64``.
    Raises:
        ConfigError: an unknown name, a missing or superfluous path, or an unsupported dtype.
        ModelFileError: a model file is missing or malformed.
    """
    if dtype not in (torch.float32, torch.float64):
        raise ConfigError(f"body models run in float32 or float64, not {dtype}")
    if name == "anny":
        if model_path is not None or kid_template_path is not None:
            raise ConfigError("the anny body model is embedded: give no model_path or kid_template_path")
        from anonymizer.body.anny_model import AnnyBody

        return AnnyBody(device=device, dtype=dtype)
    if name == "smpl-a":
        missing = [n for n, p in (("model_path", model_path), ("kid_template_path", kid_template_path)) if p is None]
        if missing:
            raise ConfigError(f"the smpl-a body model needs {' and '.join(missing)} (user-supplied SMPL files)")
        from anonymizer.body.smpl import SMPLABody

        assert model_path is not None and kid_template_path is not None
        return SMPLABody(model_path, kid_template_path, device=device, dtype=dtype)
    raise ConfigError(f"unknown body model {name!r}; choose 'anny' or 'smpl-a'")
