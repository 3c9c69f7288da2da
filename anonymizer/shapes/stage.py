"""The shapes stage: one run-level unit between the fit and the render.

``k_anonymous`` clusters the tracks of every clip together, so this stage has one unit per run,
not per clip. Its key hashes its name, code version, ``[audit.reid]`` and the key of every fit
it reads (sorted, so the order inputs were given in does not matter); a rerun whose fits and
mitigation did not change reuses it. Each clip's render and package keys hash a digest of that
clip's own released shapes (:func:`~anonymizer.shapes.mitigation.clip_shapes_digest`), not this
key, so a clip whose shapes did not change is not rendered again when another clip is added.

A clip whose tracks have no generalisation under the mitigation fails here, as a unit of a
per-clip stage would (:func:`check`); the others go on.

A run-level stage's unit reads one output of each clip: :func:`check` and :func:`run` take the
clip id -> :class:`~anonymizer.fit.stage.FitOutput` of every live clip.
"""

from __future__ import annotations

import logging
from functools import cached_property
from pathlib import Path
from typing import Callable, Iterable, Mapping, Sequence

from anonymizer.core.artifacts import write_json_atomic
from anonymizer.core.codeversion import code_version
from anonymizer.core.errors import StageError
from anonymizer.core.hashing import stage_key
from anonymizer.core.records import FitTrack
from anonymizer.core.stage import Stage, StageOutput, Unit
from anonymizer.fit.stage import FitOutput
from anonymizer.shapes.config import Mitigation, ReidConfig
from anonymizer.shapes.mitigation import STAGE as NAME, check_generalisable, clip_shapes_digest, compute_released_shapes, height_body
from anonymizer.shapes.records import ReleasedShape, ReleasedShapes

logger = logging.getLogger(__name__)

SHAPES_FILE = "shapes.json"


def shapes_code_version() -> str:
    return code_version(__name__)


def shapes_key(config: ReidConfig, fit_keys: Iterable[str]) -> str:
    """Key of the run's ``shapes`` output: the mitigation config and every fit key, sorted."""
    return stage_key(NAME, shapes_code_version(), config, sorted(fit_keys))


class ShapesOutput(StageOutput):
    """``shapes.json``: the :class:`ReleasedShapes` of the run, read by the render, the package and the audit."""

    stage = NAME

    @staticmethod
    def write(folder: str | Path, shapes: ReleasedShapes) -> None:
        """Write ``shapes`` into a unit's (incomplete) folder."""
        write_json_atomic(Path(folder) / SHAPES_FILE, shapes)

    def shapes(self) -> ReleasedShapes:
        return self._shapes

    @cached_property
    def _shapes(self) -> ReleasedShapes:  # read once: every clip's part of a run comes from one file
        return ReleasedShapes.model_validate_json((self.folder / SHAPES_FILE).read_text(encoding="utf-8"))

    def for_tracks(self, stage: str, clip_id: str, tracks: Sequence[FitTrack]) -> dict[int, ReleasedShape]:
        """Track id -> released shape of one clip; StageError (of ``stage``) when a track has none."""
        shapes = self.shapes().for_clip(clip_id)
        for track in tracks:
            shape = shapes.get(track.track_id)
            if shape is None or shape.subject_id != track.subject_id:
                raise StageError(stage, clip_id, f"track {track.track_id} has no released shape from this fit")
        return shapes


def check(fits: Mapping[str, FitOutput], config: ReidConfig) -> dict[str, str]:
    """Clip id -> the problem of each clip whose tracks the mitigation cannot generalise."""
    problems = {}
    for clip_id, fit in fits.items():
        try:
            check_generalisable(clip_id, fit.tracks(), config)
        except StageError as exc:
            problems[clip_id] = exc.problem
    return problems


def run(spec: Unit, fits: Mapping[str, FitOutput], folder: Path, progress: Callable[[int], None]) -> dict:
    """Compute every track's released shape into ``folder``; return the manifest's summary.

    ``fits`` holds the fit of every clip that passed :func:`check`. Progress counts tracks.
    """
    config: ReidConfig = spec.config  # type: ignore[assignment]
    # Sorted by clip id, then track id: k-anonymous clusters do not depend on the order inputs were given in.
    pairs = [(c, t) for c in sorted(fits) for t in sorted(fits[c].tracks(), key=lambda t: t.track_id)]
    body = None
    if config.mitigation is not Mitigation.NONE and pairs:
        body = height_body(spec.pipeline.fit)  # the fit's body model: heights solved once, exactly
    fit_keys = sorted(fit.folder.name for fit in fits.values())
    released = ReleasedShapes(mitigation=config, fit_keys=fit_keys, shapes=compute_released_shapes(pairs, config, body))
    ShapesOutput.write(folder, released)
    progress(len(pairs))
    logger.info("released shapes (%s): %d tracks", config.mitigation.value, len(released.shapes))
    return {"tracks": len(released.shapes), "generalised": sum(s.generalised for s in released.shapes)}


def _clip_part(output: ShapesOutput, clip_id: str) -> str:
    return clip_shapes_digest(output.shapes(), clip_id)


def _tracks(inputs) -> int:
    return len(inputs(FitOutput).tracks())


# One unit per run, over every live clip's fit; the render and package of a clip hash its part.
STAGE = Stage(
    name=NAME, output=ShapesOutput, reads=(FitOutput,), progress_unit="tracks", progress_total=_tracks,
    per_run=True, clip_part=_clip_part,
)
