"""The shape the release holds: the re-identification mitigation, applied once per run.

``[audit.reid]`` (:class:`~anonymizer.shapes.config.ReidConfig`) names a generalisation of shape
(:func:`~anonymizer.shapes.generalise.generalise_shapes`). It is applied here, not only measured:

1. After every clip's fit, the shapes stage (:mod:`anonymizer.shapes.stage`) computes every
   fitted track's :class:`ReleasedShape` in one call (``k_anonymous`` clusters across all tracks
   of the run, so one clip's released shape depends on every clip's fit). They are sealed as the
   run-level ``shapes`` output (``work/shapes/<key>/shapes.json``, a :class:`ReleasedShapes`),
   whose key hashes the mitigation config and the keys of every fit it was computed from.
2. The render and package units of a clip read that output (``spec.inputs["shapes"]``); their
   keys hash a digest of the clip's own released shapes (:func:`clip_shapes_digest`), so a
   changed mitigation re-renders and re-packages, and a run whose clip's shapes did not change
   reuses both.
3. Both pose the released phenotype with the fitted pose (:func:`released_frames`): the mesh
   video, every shard format, the released height and the released ``joints3d`` all show the
   same, generalised body. The audit's linkage attack "after mitigation" reads the same output.

Where the body stands: a taller or shorter template posed at the fitted root would float above
or sink into the floor. Each frame's translation is shifted so that the centroid of the eight
foot keypoints (ankles, big and small toes, heels) stays where the fit put it; the rest of the
body moves with the changed proportions. Ground contact is what a viewer (and a motion model
trained on the release) reads most readily; the audit's kinematic cost measures what the shift
costs in 2D.

``none`` releases every fitted value unchanged: the records the render and package units use are
the fit's own, so the mesh videos and shards are bit-identical to those made before this module
existed; only the manifest (``shape_mitigation``) and the card add a statement of the mitigation.

A generalisation is defined for both body models (:data:`GENERALISABLE_BODY_MODELS`). anny's
``age_band`` is its age band's neutral template; SMPL-A has no age parameter, so its ``age_band``
generalises by height alone: SMPL's mean shape (betas 0) with alpha solved to the rounded height,
and no age released. ``k_anonymous`` averages anny phenotypes or SMPL-A betas and alpha. Heights
are measured on the run's own body model (:func:`height_body`), so the tracks of a run must all be
fits of that model; a track of a body model without a generalisation fails its clip with a
:class:`StageError` rather than releasing its fitted shape.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Iterable, Iterator, Sequence

import numpy as np

from anonymizer.core.errors import StageError
from anonymizer.core.hashing import canonical_json, sha256_bytes
from anonymizer.core.records import KEYPOINT_NAMES, FitFrame, FitTrack
from anonymizer.shapes.config import Mitigation, ReidConfig
from anonymizer.shapes.generalise import generalise_shapes
from anonymizer.shapes.records import ReleasedShape, ReleasedShapes

if TYPE_CHECKING:
    from anonymizer.body.interface import BodyModel
    from anonymizer.fit.config import FitConfig

STAGE = "shapes"  # the stage whose failures this module raises
GENERALISABLE_BODY_MODELS = frozenset({"anny", "smpl-a"})
FOOT_KEYPOINTS: tuple[int, ...] = tuple(
    KEYPOINT_NAMES.index(f"{side}_{part}") for side in ("left", "right") for part in ("ankle", "big_toe", "small_toe", "heel")
)
_CHUNK = 256  # frames posed at once by released_frames


def check_generalisable(clip_id: str, tracks: Sequence[FitTrack], config: ReidConfig) -> None:
    """Raise :class:`StageError` when a track's body model has no generalisation under ``config``."""
    if config.mitigation is Mitigation.NONE:
        return
    for track in tracks:
        if track.body_model not in GENERALISABLE_BODY_MODELS:
            raise StageError(
                STAGE, clip_id, f"track {track.track_id} is a {track.body_model!r} fit: the {config.mitigation.value!r} "
                f"shape mitigation is defined for {' and '.join(sorted(GENERALISABLE_BODY_MODELS))} shapes only; "
                "fit with one of them or set mitigation = \"none\" under [audit.reid] (the fitted shape is then released)",
            )


def height_body(config: "FitConfig") -> "BodyModel":
    """The body model of a run's fit, on the CPU in float64, for solving released heights exactly."""
    import torch

    from anonymizer.fit.body import build_body

    return build_body(config.model_copy(update={"device": "cpu"}), dtype=torch.float64)


def height_function(body: "BodyModel"):
    """shape-parameter dict (``body.shape_labels``) -> rest-pose standing height (metres) of ``body``."""
    import torch

    def height_of(phenotype: dict[str, float]) -> float:
        with torch.no_grad():
            pheno = torch.tensor([[phenotype[k] for k in body.shape_labels]], dtype=body.dtype, device=body.device)
            return float(body.height(pheno)[0])

    return height_of


def _years_of(age_param: float) -> float:
    import torch

    from anonymizer.body.anny_model import age_param_to_years

    return float(age_param_to_years(torch.tensor([age_param], dtype=torch.float64))[0])


def _age_param_of(years: float) -> float:
    import torch

    from anonymizer.body.anny_model import years_to_age_param

    return float(years_to_age_param(torch.tensor([years], dtype=torch.float64))[0])


def compute_released_shapes(
    tracks: Sequence[tuple[str, FitTrack]], config: ReidConfig, body: "BodyModel | None"
) -> list[ReleasedShape]:
    """The released shape of every (clip id, fitted track) of a run, in the order given.

    ``body`` (the run's body model, :func:`height_body`, for standing heights) may be None only
    under ``none``; every track must be a fit of that model (StageError names the first that
    is not).
    """
    if config.mitigation is Mitigation.NONE:
        return [
            ReleasedShape(
                clip_id=clip_id, track_id=t.track_id, subject_id=t.subject_id, body_model=t.body_model, generalised=False,
                phenotype=dict(t.phenotype), height_m=t.height_m, height_sd_m=t.height_sd_m, age_years=t.age_years,
            )
            for clip_id, t in tracks
        ]
    if not tracks:
        return []  # a run in which nobody was fitted releases no shape, and needs no body model
    if body is None:
        raise ValueError("a shape mitigation needs the body model for standing heights")
    for clip_id, t in tracks:
        check_generalisable(clip_id, [t], config)
        if t.body_model != body.name:
            raise StageError(
                STAGE, clip_id, f"track {t.track_id} is a {t.body_model!r} fit, but the run's shapes are generalised "
                f"with the {body.name!r} body model: one run releases fits of one body model",
            )
    shapes = generalise_shapes([t for _, t in tracks], config, _age_param_of, height_function(body)) if tracks else []
    return [
        ReleasedShape(
            clip_id=clip_id, track_id=t.track_id, subject_id=t.subject_id, body_model=t.body_model, generalised=True,
            phenotype=phenotype, height_m=height, height_sd_m=None,
            age_years=_years_of(phenotype["age"]) if t.body_model == "anny" else None,  # SMPL-A has no age
        )
        for (clip_id, t), (phenotype, height) in zip(tracks, shapes)
    ]


def clip_shapes_digest(shapes: ReleasedShapes, clip_id: str) -> str:
    """Digest of what one clip's release depends on: the mitigation and its tracks' shapes."""
    mine = sorted(shapes.for_clip(clip_id).values(), key=lambda s: s.track_id)
    return sha256_bytes(canonical_json({"mitigation": shapes.mitigation, "shapes": mine}))


def released_track(track: FitTrack, shape: ReleasedShape) -> FitTrack:
    """``track`` as released: the fitted track itself when not generalised."""
    if not shape.generalised:
        return track
    return track.model_copy(update={
        "phenotype": dict(shape.phenotype), "height_m": shape.height_m, "age_years": shape.age_years,
    })


def released_frames(body: "BodyModel", shape: ReleasedShape, records: Iterable[FitFrame]) -> Iterator[FitFrame]:
    """A track's fit records posed with its released shape (the records themselves when not generalised).

    Pose and orientation are the fit's; each frame's ``transl`` is shifted so the centroid of
    the foot keypoints stays where the fitted ``joints3d`` had it, and ``joints3d`` is the
    forward pass of the released phenotype at that translation. Streams ``_CHUNK`` frames at a
    time.
    """
    if not shape.generalised:
        yield from records
        return
    chunk: list[FitFrame] = []
    for record in records:
        chunk.append(record)
        if len(chunk) == _CHUNK:
            yield from _pose_chunk(body, shape, chunk)
            chunk = []
    if chunk:
        yield from _pose_chunk(body, shape, chunk)


def _pose_chunk(body: "BodyModel", shape: ReleasedShape, records: list[FitFrame]) -> list[FitFrame]:
    import torch

    n = len(records)
    pheno = torch.tensor([[shape.phenotype[k] for k in body.shape_labels]], dtype=body.dtype, device=body.device)
    orient = torch.tensor([r.global_orient for r in records], dtype=body.dtype, device=body.device)
    pose = torch.tensor([r.body_pose for r in records], dtype=body.dtype, device=body.device).reshape(n, -1, 3)
    transl = np.array([r.transl for r in records], dtype=np.float64)  # (n, 3) metres
    fitted = np.array([r.joints3d for r in records], dtype=np.float64)  # (n, K, 3) metres
    with torch.no_grad():
        at_fit = body.pose(pheno, orient, torch.as_tensor(transl, dtype=body.dtype, device=body.device), pose).keypoints
        feet = at_fit.double().cpu().numpy()[:, FOOT_KEYPOINTS].mean(axis=1)  # (n, 3)
        moved = transl + fitted[:, FOOT_KEYPOINTS].mean(axis=1) - feet  # (n, 3)
        joints = body.pose(pheno, orient, torch.as_tensor(moved, dtype=body.dtype, device=body.device), pose).keypoints
    joints_np = joints.double().cpu().numpy()  # (n, K, 3) metres
    return [
        r.model_copy(update={"transl": tuple(float(v) for v in moved[i]), "joints3d": [tuple(float(v) for v in p) for p in joints_np[i]]})
        for i, r in enumerate(records)
    ]
