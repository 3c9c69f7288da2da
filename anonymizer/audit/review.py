"""What the full audit measures across clips: the steward's labels, re-identification with the
kinematic cost of the released shapes, and the model adapters behind their caches and limits.
:func:`anonymizer.pipeline.audit.run_audit` runs the pipeline and calls these.

Labels are the steward's: a CSV file with a header ``source,action,person`` (optionally
``track``) naming each source file (relative to the CSV's folder or absolute), the action it
shows, and who the child is (any code, such as ``P07``: it is the ground truth of the linkage
attack and never reaches an output). Without ``track``, a clip's longest fitted track is used.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from anonymizer.audit.adapters.calls import CallPolicy, ReliableDescriber, ReliableJudge, ResponseCache
from anonymizer.audit.adapters.registry import load_describer, load_judge
from anonymizer.audit.records import ReidAudit
from anonymizer.audit.reid import TrackFeatures, linkage_attack, reidentified
from anonymizer.core.errors import ConfigError
from anonymizer.shapes.generalise import shape_vector, single_body_model
from anonymizer.shapes.mitigation import released_frames
from anonymizer.shapes.records import ReleasedShape


@dataclass(frozen=True)
class Label:
    source: Path
    action: str
    person: str
    track: int | None = None


def read_labels(path: Path) -> list[Label]:
    """Labels from a CSV file; every problem is reported with its line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ConfigError(f"cannot read the labels file ({exc.strerror})", path) from exc
    reader = csv.DictReader(text.splitlines())
    required = {"source", "action", "person"}
    if reader.fieldnames is None or not required <= {f.strip() for f in reader.fieldnames}:
        raise ConfigError("the labels file needs a header with source,action,person (and optionally track)", path)
    labels, problems = [], []
    for line, row in enumerate(reader, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k}
        if not row.get("source") or not row.get("action") or not row.get("person"):
            problems.append(f"line {line}: source, action and person are required")
            continue
        track = None
        if row.get("track"):
            try:
                track = int(row["track"])
            except ValueError:
                problems.append(f"line {line}: track must be a whole number")
                continue
        source = Path(row["source"])
        labels.append(Label(source if source.is_absolute() else path.parent / source, row["action"], row["person"], track))
    if problems:
        raise ConfigError("; ".join(problems), path)
    if not labels:
        raise ConfigError("the labels file lists no clip", path)
    return labels


def _project(joints: np.ndarray, camera) -> np.ndarray:
    """(T, K, 3) camera-frame metres -> (T, K, 2) pixels."""
    z = np.maximum(joints[..., 2], 1e-6)
    return np.stack([camera.fx * joints[..., 0] / z + camera.cx, camera.fy * joints[..., 1] / z + camera.cy], axis=-1)


def kinematic_cost(
    entries, released: Sequence[ReleasedShape], body, min_confidence: float, progress: Callable[[int], None] | None = None
) -> tuple[float | None, float | None]:
    """(mean joint displacement in mm, change of PCK@0.1) of the released joints against the fitted ones.

    The released joints are posed exactly as the package stage releases them
    (:func:`~anonymizer.shapes.mitigation.released_frames`: released shape, feet kept in place);
    the fitted ones are the fit's ``joints3d``. PCK counts the body joints' projections against
    the original detections.

    Args:
        entries: per track (FitTrack, its FitFrame records, {frame: Person2D} of the original, camera).
        released: per track, the shape the release holds.
        body: the run's body model (:func:`~anonymizer.fit.body.build_body` of its fit config).
        progress: called with 1 as each track is done (its released frames posed: the slow part).
    """
    from anonymizer.metrics.pose import BODY_JOINTS, pck

    displacement, pck_before, pck_after = [], [], []
    for (_track, frames, originals, camera), shape in zip(entries, released):
        if not frames:
            if progress is not None:
                progress(1)
            continue
        fitted = np.array([f.joints3d for f in frames], dtype=np.float64)  # (T, K, 3) metres
        mitigated = np.array([f.joints3d for f in released_frames(body, shape, frames)], dtype=np.float64)
        if progress is not None:
            progress(1)
        idx = list(BODY_JOINTS)
        displacement.append(float(np.linalg.norm(fitted[:, idx] - mitigated[:, idx], axis=-1).mean() * 1000))
        seen = [i for i, f in enumerate(frames) if f.frame in originals]
        if not seen:
            continue
        truth = np.array([originals[frames[i].frame].keypoints for i in seen])  # (T, K, 3)
        boxes = np.array([originals[frames[i].frame].box for i in seen])
        valid = np.zeros(truth.shape[:2], dtype=bool)
        valid[:, idx] = truth[:, idx, 2] >= min_confidence
        if not valid.any():
            continue
        pck_before.append(pck(_project(fitted[seen], camera), truth[..., :2], boxes, 0.1, valid))
        pck_after.append(pck(_project(mitigated[seen], camera), truth[..., :2], boxes, 0.1, valid))
    mpjpe = float(np.mean(displacement)) if displacement else None
    delta = float(np.mean(pck_after) - np.mean(pck_before)) if pck_before else None
    return mpjpe, delta


def measure_reidentification(
    features: Sequence[TrackFeatures],
    entries,
    released: Sequence[ReleasedShape],
    mitigation: str,
    body,
    min_confidence: float,
    progress: Callable[[int], None] | None = None,
) -> ReidAudit:
    """Linkage attack on shape, motion and both, on the fitted shapes and on the released ones,
    with the kinematic cost of releasing the latter.

    Args:
        features: per labelled track, what the fit shows of it.
        entries: per track, as :func:`kinematic_cost` takes them.
        released: per track, the shape the release holds (the run's released-shapes output).
        mitigation: the mitigation those shapes underwent.
        body: the body model for the kinematic cost (None: not measured).
        progress: called with 1 as each entry's kinematic cost is measured (see :func:`kinematic_cost`).
    """
    # Shape vectors are in the body model's own parameters; a mix of models would not compare.
    single_body_model([f.body_model for f in features] + [s.body_model for s in released])
    persons = [f.person for f in features]
    clips = [f.clip_id for f in features]
    shape_before = [f.shape_vector() for f in features]
    motion = [f.motion_vector() for f in features]
    shape_after = [shape_vector(s.phenotype, s.height_m, s.body_model) for s in released]

    def attacks(shape_vecs):
        both = [np.concatenate([s, m]) for s, m in zip(shape_vecs, motion)]
        return [
            linkage_attack(shape_vecs, persons, clips, "shape"),
            linkage_attack(motion, persons, clips, "motion"),
            linkage_attack(both, persons, clips, "shape+motion"),
        ]

    linked = [False] * len(features)
    if len(features) >= 2:
        for vecs in (shape_after, motion, [np.concatenate([s, m]) for s, m in zip(shape_after, motion)]):
            linked = [a or b for a, b in zip(linked, reidentified(vecs, persons, clips))]
    mpjpe, pck_delta = kinematic_cost(entries, released, body, min_confidence, progress) if body is not None else (None, None)
    return ReidAudit(
        mitigation=mitigation,
        before=attacks(shape_before),
        after=attacks(shape_after),
        kinematic_cost_mpjpe_mm=mpjpe,
        kinematic_cost_pck_010=pck_delta,
        reidentified_subjects=sorted(f.subject_id for f, hit in zip(features, linked) if hit),
    )


def reliable_adapters(
    config, cache_dir: Path | None, describer=None, judge=None, private_cache_dir: Path | None = None
) -> tuple[ReliableDescriber, ReliableJudge]:
    """The configured (or given) describer and judge behind the response caches, retries and limits.

    ``cache_dir`` keeps what may lie beside the outputs (descriptions of mesh videos);
    ``private_cache_dir`` what was said about the originals (None: no cache for it).
    """
    action = config.audit.action

    def cache(folder: Path | None) -> ResponseCache:
        return ResponseCache(folder, max_entries=action.cache_max_entries, max_bytes=action.cache_max_bytes)

    public, private = cache(cache_dir), cache(private_cache_dir)
    describer = describer if describer is not None else load_describer(action.describer)
    judge = judge if judge is not None else load_judge(action.judge)
    if not isinstance(describer, ReliableDescriber):
        describer = ReliableDescriber(
            describer,
            CallPolicy.from_config(action.describer),
            public,
            settings={"frames": action.frames_per_clip, "max_side": action.frame_max_side_px, "temperature": action.describer.temperature},
            private_cache=private,
        )
    if not isinstance(judge, ReliableJudge):
        judge = ReliableJudge(
            judge, CallPolicy.from_config(action.judge), public, settings={"temperature": action.judge.temperature}, private_cache=private
        )
    return describer, judge
