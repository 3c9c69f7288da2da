"""Meshes regenerated from stored body parameters, per body model.

A release stores parameters, not per-frame meshes. :func:`body_mesh_model` gives the model that
turns them back into vertices: anny ships with this package (Apache-2.0 code, CC0 assets), so an
anny release needs no licensed file. SMPL-A (derived from SMPL and SMIL) needs the user's own
licensed files (``model_path``, ``kid_template_path``); without them :class:`ReleaseError` says so.
"""

from __future__ import annotations

import functools
from typing import Protocol, Sequence

import numpy as np

from anonymizer.release.errors import ReleaseError

_BATCH = 64
_LICENSED = {"smpl-a": "SMPL-A meshes need the SMPL model and kid template files (model_path, kid_template_path), which their licences forbid redistributing"}


class MeshModel(Protocol):
    faces: np.ndarray  # (F, 3)

    def vertices(
        self,
        phenotype: dict[str, float],
        pose_bones: Sequence[str],
        global_orient: np.ndarray,
        transl: np.ndarray,
        body_pose: np.ndarray,
    ) -> np.ndarray: ...


class AnnyMeshModel:
    """anny, as the fit used it (:class:`~anonymizer.body.anny_model.AnnyBody`)."""

    def __init__(self) -> None:
        from anonymizer.body.registry import load_body_model

        self._body = load_body_model("anny")
        self.faces = self._body.faces.numpy()

    def vertices(self, phenotype, pose_bones, global_orient, transl, body_pose) -> np.ndarray:
        """(N, V, 3) metres, camera frame, from (N, 3), (N, 3), (N, NB, 3) parameters."""
        import torch

        from anonymizer.body.anny_model import PHENOTYPE_LABELS

        if tuple(pose_bones) != tuple(self._body.pose_bones):
            raise ReleaseError(f"the release poses bones {list(pose_bones)}, this anny wrapper poses {list(self._body.pose_bones)}")
        dtype = self._body.dtype
        pheno = torch.tensor([[phenotype[k] for k in PHENOTYPE_LABELS]], dtype=dtype)
        out = []
        with torch.no_grad():
            for start in range(0, len(body_pose), _BATCH):
                window = slice(start, start + _BATCH)
                posed = self._body.pose(
                    pheno,
                    torch.as_tensor(np.asarray(global_orient[window]), dtype=dtype),
                    torch.as_tensor(np.asarray(transl[window]), dtype=dtype),
                    torch.as_tensor(np.asarray(body_pose[window]), dtype=dtype),
                    vertices=True,
                )
                assert posed.vertices is not None
                out.append(posed.vertices.numpy())
        return np.concatenate(out) if out else np.zeros((0, self.faces.max() + 1, 3), np.float32)


class LicensedMeshModel:
    """A body model built from user-supplied files (:func:`anonymizer.body.registry.load_body_model`)."""

    def __init__(self, name: str, model_path: str, kid_template_path: str):
        from anonymizer.body.registry import load_body_model

        self._body = load_body_model(name, model_path=model_path, kid_template_path=kid_template_path)  # type: ignore[arg-type]
        self.faces = self._body.faces.numpy()

    def vertices(self, phenotype, pose_bones, global_orient, transl, body_pose) -> np.ndarray:
        import torch

        if tuple(pose_bones) != tuple(self._body.pose_bones):
            raise ReleaseError(f"the release poses bones {list(pose_bones)}, the model poses {list(self._body.pose_bones)}")
        dtype = self._body.dtype
        shape = torch.tensor([[phenotype[k] for k in self._body.shape_labels]], dtype=dtype)
        out = []
        with torch.no_grad():
            for start in range(0, len(body_pose), _BATCH):
                window = slice(start, start + _BATCH)
                posed = self._body.pose(
                    shape,
                    torch.as_tensor(np.asarray(global_orient[window]), dtype=dtype),
                    torch.as_tensor(np.asarray(transl[window]), dtype=dtype),
                    torch.as_tensor(np.asarray(body_pose[window]), dtype=dtype),
                    vertices=True,
                )
                out.append(posed.vertices.numpy())
        return np.concatenate(out)


@functools.cache
def body_mesh_model(name: str, model_path: str | None = None, kid_template_path: str | None = None) -> MeshModel:
    """The mesh model of a body model by its release name (licensed ones need their files)."""
    if name == "anny":
        try:
            return AnnyMeshModel()
        except ImportError as exc:
            raise ReleaseError(
                f"anny meshes need the body model: pip install 'anonymizer-reader[meshes]' or the full anonymizer ({exc.name} missing)"
            ) from None
    if name in _LICENSED:
        if model_path is None or kid_template_path is None:
            raise ReleaseError(_LICENSED[name])
        return LicensedMeshModel(name, str(model_path), str(kid_template_path))
    raise ReleaseError(f"unknown body model {name!r}")
