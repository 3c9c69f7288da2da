"""A subject's USD shard of one session: a UsdSkel skeleton, its animation and the skinned mesh.

Prims (default prim ``/Subject``, kind ``component``, asset name = the subject pseudonym)::

    /Subject            SkelRoot; xformOp:rotateX = 180 turns the fit's OpenCV camera frame Y-up
    /Subject/Skeleton   Skeleton: every body-model bone, bind and rest transforms,
                        skel:animationSource -> /Subject/Motion
    /Subject/Motion     SkelAnimation: the root and the posed bones, rotations and translations
                        sampled per frame; scales static
    /Subject/Body       Mesh, stored once in the bind pose, skinned by SkelBindingAPI with every
                        influence of the body model (primvars:skel:jointIndices/jointWeights)

The mesh and skeleton are authored once and only the animated joints' transforms per frame, so a
frame costs about 0.4 KB where a point cache costs 12 bytes a vertex (~165 KB a frame for
anny's 13,718 vertices). Skinning the stage with UsdSkel gives anny's vertices (a test checks
it to float32 precision).

Time code ``t`` is clip frame ``t`` and ``timeCodesPerSecond = fps``, the same clock as the
MCAP shard. Stage metadata: ``metersPerUnit = 1``, ``upAxis = Y``. No timestamps, user names or
source names are authored. Joint names are the body model's bone names with every character a USD
path element cannot hold (``.``, ``-``) replaced by ``_``.

Memory: USD layers cannot be appended to, so time samples are held until export: the animation
costs about 0.5 KB a frame in memory, independent of the mesh size.
"""

from __future__ import annotations

import functools
import logging
import re
from pathlib import Path

import numpy as np
from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, UsdSkel, UsdValidation, Vt

from anonymizer.core.errors import StageError
from anonymizer.core.hashing import sha256_file
from anonymizer.package.ledger import FileLedger, SealedOutput
from anonymizer.package.rig import SkeletonRig, matrix_to_quat_xyzw
from anonymizer.package.session import FrameBatch, FrameSequence, SessionInfo

logger = logging.getLogger(__name__)

ROOT_PATH = "/Subject"
SKELETON_PATH = "/Subject/Skeleton"
ANIMATION_PATH = "/Subject/Motion"
MESH_PATH = "/Subject/Body"
USD_SUFFIXES = (".usd", ".usda", ".usdc")


def usd_joint_name(bone: str) -> str:
    """A bone name as a USD path element: every character other than ``[A-Za-z0-9_]`` -> ``_``."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", bone)
    if not Sdf.Path.IsValidIdentifier(name):
        raise StageError("package", "usd", f"bone name {bone!r} cannot name a USD joint")
    return name


def joint_paths(rig: SkeletonRig) -> list[str]:
    """UsdSkel joint tokens: each joint's path from the root, e.g. ``root/pelvis_L``."""
    names = [usd_joint_name(n) for n in rig.joint_names]
    if len(set(names)) != len(names):
        raise StageError("package", "usd", "two bone names map to one USD joint name")
    paths: list[str] = []
    for j, name in enumerate(rig.joint_names):
        parent = rig.parents[j]
        paths.append(usd_joint_name(name) if parent < 0 else f"{paths[parent]}/{usd_joint_name(name)}")
    return paths


def _matrices(transforms: np.ndarray) -> Vt.Matrix4dArray:
    """(N, 4, 4) column-vector transforms -> USD's row-vector matrices."""
    return Vt.Matrix4dArray.FromNumpy(np.ascontiguousarray(np.swapaxes(transforms, -1, -2)))


class SessionUsdWriter(SealedOutput):
    """Context manager writing one session's UsdSkel shard; ``write`` takes frame batches.

    The format follows the suffix of ``path`` (``.usdc``, binary crate, recommended).
    """

    def __init__(
        self, path: str | Path, info: SessionInfo, rig: SkeletonRig, ledger: FileLedger | None = None
    ):
        super().__init__(path, ledger)
        if self.path.suffix not in USD_SUFFIXES:
            raise StageError("package", info.session_id, f"USD shard suffix must be one of {USD_SUFFIXES}")
        if len(rig.animated) != len(info.pose_bones) + 1:
            raise StageError("package", info.session_id, "the rig does not pose the session's bones")
        self.tmp = self.path.with_name(f"{self.path.stem}.incomplete{self.path.suffix}")
        self.info = info
        self.rig = rig
        self._sequence = FrameSequence(info)
        self._layer: Sdf.Layer | None = None
        self._stage: Usd.Stage | None = None
        self._rotations: Usd.Attribute | None = None
        self._translations: Usd.Attribute | None = None

    def _open(self) -> None:
        info, rig = self.info, self.rig
        self._layer = Sdf.Layer.CreateAnonymous(self.path.suffix)
        stage = self._stage = Usd.Stage.Open(self._layer)  # prims expire with their stage
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        stage.SetTimeCodesPerSecond(info.fps)
        stage.SetFramesPerSecond(info.fps)
        stage.SetStartTimeCode(info.first_frame)
        stage.SetEndTimeCode(info.first_frame + info.n_frames - 1)

        root = UsdSkel.Root.Define(stage, ROOT_PATH)
        stage.SetDefaultPrim(root.GetPrim())
        model = Usd.ModelAPI(root.GetPrim())
        model.SetKind(Kind.Tokens.component)
        model.SetAssetName(info.subject_id)
        root.AddRotateXOp().Set(180.0)  # OpenCV camera frame (y down, z forward) -> Y up

        paths = joint_paths(rig)
        skeleton = UsdSkel.Skeleton.Define(stage, SKELETON_PATH)
        skeleton.CreateJointsAttr(Vt.TokenArray(paths))
        skeleton.CreateJointNamesAttr(Vt.TokenArray([usd_joint_name(n) for n in rig.joint_names]))
        skeleton.CreateBindTransformsAttr(_matrices(rig.bind_world))
        skeleton.CreateRestTransformsAttr(_matrices(rig.reference_local))

        animation = UsdSkel.Animation.Define(stage, ANIMATION_PATH)
        animation.CreateJointsAttr(Vt.TokenArray([paths[j] for j in rig.animated]))
        animation.CreateScalesAttr(Vt.Vec3hArray.FromNumpy(np.ones((len(rig.animated), 3), np.float16)))
        self._rotations = animation.CreateRotationsAttr()
        self._translations = animation.CreateTranslationsAttr()
        UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets(
            [Sdf.Path(ANIMATION_PATH)]
        )

        mesh = UsdGeom.Mesh.Define(stage, MESH_PATH)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        faces = rig.faces.astype(np.int32)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        points = rig.rest_vertices.astype(np.float32)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
        mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)])))
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([Sdf.Path(SKELETON_PATH)])
        influences = rig.skin_weights.shape[1]
        binding.CreateJointIndicesPrimvar(False, influences).Set(
            Vt.IntArray.FromNumpy(rig.skin_joints.astype(np.int32).reshape(-1))
        )
        binding.CreateJointWeightsPrimvar(False, influences).Set(
            Vt.FloatArray.FromNumpy(rig.skin_weights.astype(np.float32).reshape(-1))
        )
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))

    def write(self, batch: FrameBatch) -> None:
        """Sample the animated joints' local transforms at each frame of the batch."""
        assert self._rotations is not None and self._translations is not None, "use as a context manager"
        self._sequence.admit(batch)
        local = self.rig.local_transforms(batch.global_orient, batch.transl, batch.body_pose)  # (T, A, 4, 4)
        quats = matrix_to_quat_xyzw(local[..., :3, :3]).astype(np.float32)  # (T, A, 4)
        translations = local[..., :3, 3].astype(np.float32)  # (T, A, 3) metres
        for i, frame in enumerate(batch.frame.tolist()):
            time = Usd.TimeCode(frame)
            self._rotations.Set(Vt.QuatfArray.FromNumpy(quats[i]), time)
            self._translations.Set(Vt.Vec3fArray.FromNumpy(translations[i]), time)

    def _finish(self) -> tuple[int, str]:
        assert self._layer is not None
        self._sequence.require_complete()
        if not self._layer.Export(str(self.tmp)):
            raise StageError("package", self.info.session_id, f"USD export to {self.tmp.name} failed")
        self._layer = self._stage = None
        size = self.tmp.stat().st_size
        logger.debug("wrote %s: %d frames, %d bytes", self.path.name, self.info.n_frames, size)
        return size, sha256_file(self.tmp)

    def _abort(self) -> None:
        self._layer = self._stage = None


def skinned_points(path: str | Path, frame: int) -> np.ndarray:
    """(V, 3) mesh points of a shard at ``frame`` as UsdSkel skins them, in the stage's frame.

    Computed by USD itself (``UsdSkel.SkinningQuery``), then moved to world space (Y up).
    """
    stage = Usd.Stage.Open(str(path))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(ROOT_PATH))
    cache.Populate(root, Usd.TraverseInstanceProxies())
    skel_query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON_PATH)))
    mesh_prim = stage.GetPrimAtPath(MESH_PATH)
    skinning = cache.GetSkinningQuery(mesh_prim)
    time = Usd.TimeCode(frame)
    transforms = skel_query.ComputeSkinningTransforms(time)
    points = UsdGeom.Mesh(mesh_prim).GetPointsAttr().Get(time)
    if not skinning.ComputeSkinnedPoints(transforms, points, time):
        raise StageError("package", str(path), "UsdSkel could not skin the mesh")
    to_world = np.array(UsdGeom.Xformable(root.GetPrim()).ComputeLocalToWorldTransform(time))  # row-vector
    skinned = np.array(points, dtype=np.float64)
    return skinned @ to_world[:3, :3] + to_world[3, :3]


@functools.cache
def _validation_context() -> UsdValidation.ValidationContext:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    return UsdValidation.ValidationContext(validators)


def validate_usd(path: str | Path) -> list[str]:
    """Open a USD file, run every registered ``UsdValidation`` validator and our own checks.

    Ours: ``metersPerUnit`` 1, ``upAxis`` Y, a default prim, and a skeleton whose animation and
    skinned mesh UsdSkel resolves. Returns one message per error (opening errors included);
    validator warnings are only logged.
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
    if UsdGeom.GetStageMetersPerUnit(stage) != 1.0:
        problems.append(f"{path}: metersPerUnit is {UsdGeom.GetStageMetersPerUnit(stage)}, not 1")
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        problems.append(f"{path}: upAxis is {UsdGeom.GetStageUpAxis(stage)}, not Y")
    if not stage.GetDefaultPrim():
        problems.append(f"{path}: no default prim")
    problems.extend(_skel_problems(path, stage))
    return problems


def _skel_problems(path: Path, stage: Usd.Stage) -> list[str]:
    root_prim = stage.GetPrimAtPath(ROOT_PATH)
    if not root_prim or not root_prim.IsA(UsdSkel.Root):
        return [f"{path}: no SkelRoot at {ROOT_PATH}"]
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root(root_prim), Usd.TraverseInstanceProxies())
    skeleton = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON_PATH))
    if not skeleton:
        return [f"{path}: no Skeleton at {SKELETON_PATH}"]
    skel_query = cache.GetSkelQuery(skeleton)
    problems = []
    if not skel_query:
        problems.append(f"{path}: UsdSkel cannot resolve the skeleton")
    elif not skel_query.GetAnimQuery():
        problems.append(f"{path}: the skeleton has no animation")
    mesh = stage.GetPrimAtPath(MESH_PATH)
    if not mesh or not cache.GetSkinningQuery(mesh):
        problems.append(f"{path}: no skinned mesh at {MESH_PATH}")
    return problems
