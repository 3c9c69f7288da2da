"""A subject's USD shard: the fitted body as an animated mesh (a point cache), and its validation.

The stage holds one ``UsdGeom.Mesh`` at ``/Subject/Body`` under the default prim ``/Subject``
(an ``Xform`` of kind ``component`` whose asset name is the pseudonymous subject id), with
static topology and one time sample of ``points`` and ``extent`` per frame. Time code ``t`` is
frame ``t`` of the clip, so ``timeCodesPerSecond = fps`` puts it at ``t / fps`` seconds from the
clip start, the same clock as the MCAP shard. Stage metadata: ``metersPerUnit = 1``,
``upAxis = Y``. No timestamps, user names or source names are authored.

Axes: the fit works in the OpenCV camera frame (x right, y down, z forward); USD is Y-up, so
points are written in the OpenGL camera frame (x right, y up, z backward): y and z negated. That
is a rotation (180 degrees about x), so triangle winding and handedness are unchanged.

Format: write ``.usdc`` (binary crate) for shards. It stores each frame's points as raw float32,
12 bytes per vertex (about 165 KB per frame for a 13,718-vertex body), where ``.usda`` text takes
more than four times that and is slow to parse; ``.usda`` is still accepted for small debugging
files. The whole animation is held in memory until the layer is exported (USD layers cannot be
appended to): about 165 KB per frame, so ~300 MB for a minute at 30 fps.
"""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path
from typing import Iterable

import numpy as np
from pxr import Kind, Sdf, Tf, Usd, UsdGeom, UsdValidation, Vt

from anonymizer.core.errors import StageError

logger = logging.getLogger(__name__)

ROOT_PATH = "/Subject"
MESH_PATH = "/Subject/Body"
USD_SUFFIXES = (".usd", ".usda", ".usdc")
# OpenCV camera frame -> OpenGL camera frame (Y up): negate y and z.
_CV_TO_GL = np.array([1.0, -1.0, -1.0])


def opencv_to_usd(points_cv: np.ndarray) -> np.ndarray:
    """(..., 3) points in the OpenCV camera frame -> the same points in the Y-up USD frame."""
    return np.asarray(points_cv, dtype=np.float64) * _CV_TO_GL


def write_subject_usd(
    path: str | Path,
    faces: np.ndarray,
    vertex_frames: Iterable[np.ndarray],
    fps: float,
    subject_id: str,
    *,
    first_frame: int = 0,
) -> dict[str, int]:
    """Write one subject's animated mesh; return ``{"frames": n, "bytes": size}``.

    ``faces``: (F, 3) vertex indices, int. ``vertex_frames``: one (V, 3) array per frame,
    metres, OpenCV camera frame, consecutive frames starting at clip frame ``first_frame``.
    ``fps``: frames per second of the clip. The file is exported under a temporary name and
    renamed when whole; its format follows the suffix of ``path`` (``.usdc`` recommended).
    """
    path = Path(path)
    if path.suffix not in USD_SUFFIXES:
        raise StageError("package", subject_id, f"USD shard suffix must be one of {USD_SUFFIXES}")
    if not fps > 0:
        raise StageError("package", subject_id, f"fps must be positive, got {fps}")
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise StageError("package", subject_id, f"faces must be (F, 3) integers, got {faces.shape}")

    layer = Sdf.Layer.CreateAnonymous(path.suffix)
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)

    root = UsdGeom.Xform.Define(stage, ROOT_PATH)
    stage.SetDefaultPrim(root.GetPrim())
    model = Usd.ModelAPI(root.GetPrim())
    model.SetKind(Kind.Tokens.component)
    model.SetAssetName(subject_id)

    mesh = UsdGeom.Mesh.Define(stage, MESH_PATH)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.astype(np.int32).reshape(-1)))
    points_attr = mesh.CreatePointsAttr()
    extent_attr = mesh.CreateExtentAttr()

    n_vertices: int | None = None
    n_frames = 0
    for verts_cv in vertex_frames:  # (V, 3) metres, OpenCV camera frame
        verts_cv = np.asarray(verts_cv)
        if n_vertices is None:
            n_vertices = len(verts_cv)
            if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
                raise StageError("package", subject_id, f"face indices outside 0..{n_vertices - 1}")
        if verts_cv.shape != (n_vertices, 3):
            raise StageError(
                "package", subject_id, f"frame {n_frames}: vertices {verts_cv.shape}, "
                f"expected ({n_vertices}, 3)"
            )
        if not np.isfinite(verts_cv).all():
            raise StageError("package", subject_id, f"frame {n_frames}: non-finite vertices")
        verts_usd = opencv_to_usd(verts_cv).astype(np.float32)  # (V, 3) metres, Y up
        time = Usd.TimeCode(first_frame + n_frames)
        points_attr.Set(Vt.Vec3fArray.FromNumpy(verts_usd), time)
        extent = np.stack([verts_usd.min(axis=0), verts_usd.max(axis=0)])  # (2, 3) metres
        extent_attr.Set(Vt.Vec3fArray.FromNumpy(extent), time)
        n_frames += 1
    if n_frames == 0:
        raise StageError("package", subject_id, "no frames to write")
    stage.SetStartTimeCode(first_frame)
    stage.SetEndTimeCode(first_frame + n_frames - 1)

    tmp = path.with_name(f"{path.stem}.incomplete{path.suffix}")
    try:
        if not layer.Export(str(tmp)):
            raise StageError("package", subject_id, f"USD export to {tmp.name} failed")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    size = path.stat().st_size
    logger.debug("wrote %s: %d frames, %d bytes", path.name, n_frames, size)
    return {"frames": n_frames, "bytes": size}


@functools.cache
def _validation_context() -> UsdValidation.ValidationContext:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return UsdValidation.ValidationContext(validators)


def validate_usd(path: str | Path) -> list[str]:
    """Open a USD file and run every registered ``UsdValidation`` validator on it.

    Returns one message per error (opening errors included); warnings are only logged.
    """
    path = Path(path)
    if not path.is_file():
        return [f"{path}: missing"]
    mark = Tf.Error.Mark()
    try:
        stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        return [f"{path}: cannot open: {str(exc).strip()}"]
    if stage is None:
        return [f"{path}: cannot open"]
    problems = [f"{path}: {error.commentary}" for error in mark.GetErrors()]
    mark.Clear()
    for error in _validation_context().Validate(stage):
        if error.HasNoError():
            continue
        text = f"{path}: {error.GetIdentifier()}: {error.GetMessage()}"
        if error.GetType() == UsdValidation.ValidationErrorType.Error:
            problems.append(text)
        else:
            logger.info("%s", text)
    return problems
