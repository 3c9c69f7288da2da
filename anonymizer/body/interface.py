"""The one interface every body model offers (:mod:`anonymizer.body.registry` builds one by name).

A body model turns shape parameters and per-bone rotations into a posed mesh, its joints and the
23 keypoints the fit compares with 2D detections: COCO-17 followed by six foot points. Every
backend is batched over frames, differentiable in every input, runs in float32 or float64 and on
the device it was built for.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from anonymizer.core.records import KEYPOINT_NAMES  # noqa: F401 - the layout every body model regresses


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
        name: backend name, as :func:`~anonymizer.body.registry.load_body_model` takes it.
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
