"""Shape generalisation against re-identification: what the release holds instead of the fitted shape.

A shape vector is a track's shape parameters in its body model's order (:func:`shape_order`:
anny's six phenotype values, or SMPL-A's ten betas and alpha) followed by its height. Vectors of
different body models do not compare, so the generalisation takes tracks of one body model (a
run has one fit config, hence one body model) and refuses a mix.

The shapes stage (:mod:`anonymizer.shapes.mitigation`) applies :func:`generalise_shapes` once per
run, and the generalised shape is what the release holds:

- ``age_band``: anny: every phenotype is snapped to its age band's template (every parameter
  neutral, age at the band's middle) and its height parameter solved so that the template stands
  at the track's height rounded to ``height_round_cm``. SMPL-A has no age parameter, so its only
  band is the height step: every shape becomes SMPL's mean shape (betas 0) with alpha (the kid
  direction) solved so that it stands at the rounded height; no age is released;
- ``k_anonymous``: shape vectors are grouped by MDAV microaggregation into clusters of at least
  ``k`` and each shape is replaced by its cluster's mean parameters (anny's phenotype; SMPL-A's
  betas and alpha).

Either way the released height is the standing height the released shape measures
(``height_of``), never a number beside the mesh: a template whose height parameter cannot reach
the rounded height (anny's is clamped to [0, 1], SMPL-A's alpha searched in
:data:`SMPLA_ALPHA_RANGE`) releases the height it does reach.
"""

from __future__ import annotations

import logging
from typing import Callable, Protocol, Sequence

import numpy as np

from anonymizer.shapes.config import Mitigation, ReidConfig

logger = logging.getLogger(__name__)

PHENOTYPE_ORDER: tuple[str, ...] = ("gender", "age", "muscle", "weight", "height", "proportions")
# SMPLABody.shape_labels, spelt out so that this module imports neither torch nor the model.
SMPLA_SHAPE_ORDER: tuple[str, ...] = tuple(f"beta{i}" for i in range(10)) + ("alpha",)
SHAPE_ORDERS: dict[str, tuple[str, ...]] = {"anny": PHENOTYPE_ORDER, "smpl-a": SMPLA_SHAPE_ORDER}
_NEUTRAL = 0.5
# Bisection steps of the height parameter: 2**-24 of its range, far below a millimetre.
_HEIGHT_STEPS = 24
# alpha searched for SMPL-A's rounded height, as the fit searches it (anonymizer.fit.shape):
# beyond it the kid direction extrapolates far. 32 halvings of its width: well below a micrometre.
SMPLA_ALPHA_RANGE = (-1.0, 2.0)
_ALPHA_STEPS = 32

HeightOf = Callable[[dict[str, float]], float]  # shape parameters -> rest-pose standing height, metres


class ShapeSource(Protocol):
    """What generalisation reads of a track (a FitTrack or TrackFeatures)."""

    body_model: str
    phenotype: dict[str, float]
    height_m: float
    age_years: float | None


def shape_order(body_model: str) -> tuple[str, ...]:
    """The shape parameters of ``body_model``, in the order of its shape vectors."""
    try:
        return SHAPE_ORDERS[body_model]
    except KeyError:
        raise ValueError(f"no shape vector is defined for body model {body_model!r} (known: {', '.join(SHAPE_ORDERS)})") from None


def shape_vector(phenotype: dict[str, float], height_m: float, body_model: str = "anny") -> np.ndarray:
    """(len(shape_order) + 1,) the shape parameters of ``body_model`` in order, then height (metres)."""
    return np.array([phenotype[k] for k in shape_order(body_model)] + [height_m], dtype=np.float64)


def single_body_model(body_models: Sequence[str]) -> str:
    """The one body model of ``body_models``; ValueError when they mix models (their vectors do not compare)."""
    models = sorted(set(body_models))
    if len(models) > 1:
        raise ValueError(
            f"the tracks mix body models ({', '.join(models)}): their shapes cannot be compared or clustered "
            "together; a run fits one body model"
        )
    return models[0] if models else "anny"


def age_band_template(age_years: float, config: ReidConfig, years_to_age_param: Callable[[float], float]) -> dict[str, float]:
    """The neutral phenotype of the age band holding ``age_years`` (age at the band's middle)."""
    edges = list(config.age_bands_years)
    band = max(0, min(len(edges) - 2, int(np.searchsorted(edges, age_years, side="right")) - 1))
    middle = (edges[band] + edges[band + 1]) / 2
    template = {k: _NEUTRAL for k in PHENOTYPE_ORDER}
    template["age"] = float(years_to_age_param(middle))
    return template


def mdav_clusters(x: np.ndarray, k: int) -> list[list[int]]:
    """MDAV microaggregation: groups of at least ``k`` rows of ``x`` (all in one group when fewer than 2k)."""
    remaining = list(range(len(x)))
    groups: list[list[int]] = []

    def farthest_from(point: np.ndarray) -> int:
        return max(remaining, key=lambda j: (float(np.linalg.norm(x[j] - point)), -j))

    def take_around(row: int) -> None:
        """Group ``row`` with its k - 1 nearest remaining rows, and take the group out."""
        nonlocal remaining
        group = sorted(remaining, key=lambda j: (float(np.linalg.norm(x[j] - x[row])), j))[:k]
        groups.append(group)
        remaining = [j for j in remaining if j not in group]

    while len(remaining) >= 3 * k:
        far = farthest_from(x[remaining].mean(axis=0))
        take_around(far)
        take_around(farthest_from(x[far]))
    if len(remaining) >= 2 * k:
        take_around(farthest_from(x[remaining].mean(axis=0)))
    if remaining:
        groups.append(remaining)
    return groups


def solve_height_param(phenotype: dict[str, float], target_m: float, height_of: HeightOf) -> dict[str, float]:
    """``phenotype`` with its ``height`` parameter set (in [0, 1]) so it stands ``target_m`` tall.

    Standing height grows with the parameter, so bisection finds it; a target outside what the
    other parameters allow ends at the nearer bound.
    """
    lo, hi = 0.0, 1.0
    for _ in range(_HEIGHT_STEPS):
        mid = (lo + hi) / 2
        if height_of({**phenotype, "height": mid}) < target_m:
            lo = mid
        else:
            hi = mid
    return {**phenotype, "height": (lo + hi) / 2}


def solve_alpha(betas: dict[str, float], target_m: float, height_of: HeightOf) -> dict[str, float]:
    """SMPL-A ``betas`` with ``alpha`` set so the shape stands ``target_m`` tall.

    Height is linear in the rest mesh, so it is monotone in alpha across
    :data:`SMPLA_ALPHA_RANGE` (decreasing for a kid template shorter than the adult); bisection
    finds it, and a target outside the range ends at its nearer end.
    """
    lo, hi = SMPLA_ALPHA_RANGE
    taller_at_lo = height_of({**betas, "alpha": lo}) > height_of({**betas, "alpha": hi})
    for _ in range(_ALPHA_STEPS):
        mid = (lo + hi) / 2
        if (height_of({**betas, "alpha": mid}) > target_m) == taller_at_lo:
            lo = mid
        else:
            hi = mid
    return {**betas, "alpha": (lo + hi) / 2}


def height_band_template(target_m: float, height_of: HeightOf) -> dict[str, float]:
    """SMPL-A's ``age_band`` shape: SMPL's mean shape (betas 0) with the alpha of ``target_m``."""
    return solve_alpha({k: 0.0 for k in SMPLA_SHAPE_ORDER if k != "alpha"}, target_m, height_of)


def generalise_shapes(
    tracks: Sequence[ShapeSource], config: ReidConfig, years_to_age_param: Callable[[float], float], height_of: HeightOf
) -> list[tuple[dict[str, float], float]]:
    """(shape parameters, height_m) to release for each track under ``config.mitigation``.

    ``none`` returns every fitted shape unchanged. Otherwise each height is ``height_of`` the
    released shape. ``k_anonymous`` clusters every track given, so the result for one track
    depends on all of them: call it once over every track of the run.

    Args:
        tracks: tracks of one body model (anny or smpl-a; ValueError for a mix or another model).
        years_to_age_param: anny's age conversion (unused for SMPL-A, which has no age).
        height_of: the body model's rest-pose standing height of a shape-parameter dict.
    """
    step = config.height_round_cm / 100.0
    if config.mitigation is Mitigation.NONE:
        return [(dict(t.phenotype), t.height_m) for t in tracks]
    body_model = single_body_model([t.body_model for t in tracks])
    order = shape_order(body_model)
    if config.mitigation is Mitigation.AGE_BAND:
        out = []
        for t in tracks:
            target = float(np.round(t.height_m / step) * step)
            if body_model == "smpl-a":
                pheno = height_band_template(target, height_of)
            else:
                age = t.age_years if t.age_years is not None else 0.0
                pheno = solve_height_param(age_band_template(age, config, years_to_age_param), target, height_of)
            height = float(height_of(pheno))
            if abs(height - target) > 0.005:
                logger.warning(
                    "the %s template reaches %.3f m, not the rounded %.2f m (its height parameter is "
                    "at a bound); the release states the %.3f m its mesh stands",
                    "age-band" if body_model == "anny" else "mean-shape", height, target, height,
                )
            out.append((pheno, height))
        return out
    x = np.array([shape_vector(t.phenotype, t.height_m, body_model) for t in tracks])
    std = x.std(axis=0)
    z = (x - x.mean(axis=0)) / np.where(std > 1e-12, std, 1.0)
    result: list[tuple[dict[str, float], float] | None] = [None] * len(tracks)
    for group in mdav_clusters(z, config.k):
        mean = x[group].mean(axis=0)
        pheno = {k: float(v) for k, v in zip(order, mean[:-1])}
        height = float(height_of(pheno))
        for j in group:
            result[j] = (pheno, height)
    return [r for r in result if r is not None]


def shape_vectors(shapes: Sequence[tuple[dict[str, float], float]], body_model: str = "anny") -> list[np.ndarray]:
    """Shape vectors of (shape parameters, height) pairs of ``body_model``."""
    return [shape_vector(p, h, body_model) for p, h in shapes]
