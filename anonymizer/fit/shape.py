"""How the fit treats each body model's shape: one small strategy object per backend.

The optimiser in :mod:`anonymizer.fit.aionhmr` is the same for every body model; what differs is
kept here, behind :class:`ShapeSpace`:

- the free parameters L-BFGS moves (anny: the logit of its six phenotype values, which live in
  [0, 1]; SMPL-A: the ten betas and alpha themselves, unconstrained);
- where the shape starts (anny: a child of ``init_age_years`` or the roster's age and sex, its
  height parameter matched to an expected height; SMPL-A: zero betas and alpha at
  ``init_alpha``, 1 as the paper initialises it, or the alpha whose height is the expected one);
- the age the shape implies, for the roster's age prior (anny has an age parameter; SMPL-A does
  not, so it gets no age prior and reports no age);
- how the shape restarts at another size when the floor says the body is larger or smaller
  (anny: through its age-stature curve; SMPL-A: alpha, along which height is monotone);
- the two prone start orientations, which depend on the body's own axes.

The shape prior (L2 of the free parameters towards their start) and the height prior (through
the differentiable ``body.height``) are the same for both.
"""

from __future__ import annotations

import functools
from typing import Protocol

import numpy as np
import torch

from anonymizer.body.anny_model import PHENOTYPE_LABELS, age_param_to_years, years_to_age_param
from anonymizer.body.growth import height_for_age
from anonymizer.fit.config import FitConfig
from anonymizer.fit.cues import ScaleCue, SubjectPrior

_PHENO_EPS = 1e-3
_AGE = PHENOTYPE_LABELS.index("age")
_GENDER = PHENOTYPE_LABELS.index("gender")
_HEIGHT = PHENOTYPE_LABELS.index("height")

# Prone start orientations (lying face down, head towards image +x or -x) in anny's body axes
# (x left, y back, z up) -> camera axes (x right, y down, z forward).
_PRONE_RIGHT_ANNY = ((0.0, 0.0, 1.0), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0))
_PRONE_LEFT_ANNY = ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0), (-1.0, 0.0, 0.0))
# SMPL's body axes (x left, y up, z forward) -> anny's: x -> x, y -> z, z -> -y.
_SMPL_TO_ANNY = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
_ALPHA_RANGE = (-1.0, 2.0)  # alpha searched for a height; beyond it the kid direction extrapolates far


def height_target(prior: SubjectPrior | None, config: FitConfig) -> tuple[float, float, ScaleCue] | None:
    """(expected height m, its SD m, the cue it comes from) of a subject, or None."""
    if prior is None:
        return None
    if prior.height_m is not None:
        return prior.height_m, config.measured_height_sd_m, ScaleCue.MEASURED_HEIGHT
    if prior.age_months is not None:
        median, sd = height_for_age(prior.age_months, prior.sex)
        return median, sd, ScaleCue.ROSTER_AGE
    return None


class ShapeSpace(Protocol):
    """The backend-specific part of a fit's shape (see the module docstring)."""

    def start(self, body, prior: SubjectPrior | None, config: FitConfig) -> torch.Tensor:
        """(1, K) shape a fit starts from."""
        ...

    def start_at(self, body, age_years: float, height_m: float, phenotype: dict[str, float] | None = None) -> torch.Tensor:
        """(1, K) shape of a subject ``age_years`` old and ``height_m`` tall (the estimator's
        reading, or one of the fit's age starts); anny also takes the other phenotype values."""
        ...

    def to_free(self, shape: torch.Tensor) -> torch.Tensor:
        """(1, K) free parameters of a (1, K) shape."""
        ...

    def to_shape(self, free: torch.Tensor) -> torch.Tensor:
        """(1, K) shape of (1, K) free parameters, differentiably."""
        ...

    def age_years(self, shape: torch.Tensor) -> torch.Tensor | None:
        """Scalar apparent age in years of a (1, K) shape, differentiably; None without an age."""
        ...

    def resized(self, body, shape: torch.Tensor, factor: float) -> torch.Tensor:
        """(1, K) restart shape about ``factor`` times as tall as ``shape``."""
        ...

    def prone_rotations(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """(3, 3) body-to-camera rotations lying face down, head towards image +x, then -x."""
        ...


def _logit(p: torch.Tensor) -> torch.Tensor:
    p = p.clamp(_PHENO_EPS, 1 - _PHENO_EPS)
    return torch.log(p / (1 - p))


def initial_phenotype(body, prior: SubjectPrior | None, config: FitConfig) -> torch.Tensor:
    """(1, 6) anny start phenotype: the roster's age and sex when known, else a child of
    ``init_age_years``; the height parameter matched to the expected height when one is known."""
    pheno = torch.full((1, len(PHENOTYPE_LABELS)), 0.5, dtype=body.dtype, device=body.device)
    years = prior.age_months / 12 if prior is not None and prior.age_months is not None else config.init_age_years
    pheno[0, _AGE] = float(years_to_age_param(torch.tensor(years, dtype=torch.float64)))
    if prior is not None and prior.sex is not None:
        pheno[0, _GENDER] = 1.0 if prior.sex == "female" else 0.0  # anny: 0 male, 1 female
    target = height_target(prior, config)
    if target is not None:
        _match_height(body, pheno, target[0])
    return pheno.clamp(_PHENO_EPS, 1 - _PHENO_EPS)


def _match_height(body, pheno: torch.Tensor, target_m: float) -> None:
    """Set (1, 6) ``pheno``'s height parameter, in place, so the body stands ``target_m`` tall
    (bisection; the nearer end of [0, 1] when the target lies beyond anny's range at that age)."""
    lo, hi = 0.0, 1.0
    with torch.no_grad():
        for _ in range(14):
            mid = (lo + hi) / 2
            trial = pheno.clone()
            trial[0, _HEIGHT] = mid
            if float(body.height(trial)[0]) < target_m:
                lo = mid
            else:
                hi = mid
    pheno[0, _HEIGHT] = (lo + hi) / 2


@functools.lru_cache(maxsize=8)
def _stature_table(body) -> tuple[np.ndarray, np.ndarray]:
    """(age parameters, standing heights m) of anny at average phenotype, for reading an age off
    a height."""
    ages = np.linspace(0.0, 0.8, 33)
    heights = []
    with torch.no_grad():
        for a in ages:
            pheno = torch.full((1, len(PHENOTYPE_LABELS)), 0.5, dtype=body.dtype)
            pheno[0, _AGE] = float(a)
            heights.append(float(body.height(pheno)[0]))
    # Stature stops growing in adulthood; keep the table increasing for interpolation.
    return ages, np.maximum.accumulate(np.array(heights))


class AnnyShape:
    """anny's phenotype: six values in [0, 1], optimised through a logit."""

    def start(self, body, prior: SubjectPrior | None, config: FitConfig) -> torch.Tensor:
        return initial_phenotype(body, prior, config)

    def start_at(self, body, age_years: float, height_m: float, phenotype: dict[str, float] | None = None) -> torch.Tensor:
        pheno = torch.full((1, len(PHENOTYPE_LABELS)), 0.5, dtype=body.dtype, device=body.device)
        for name, value in (phenotype or {}).items():
            pheno[0, PHENOTYPE_LABELS.index(name)] = float(value)
        pheno[0, _AGE] = float(years_to_age_param(torch.tensor(float(age_years), dtype=torch.float64)))
        _match_height(body, pheno, height_m)
        return pheno.clamp(_PHENO_EPS, 1 - _PHENO_EPS)

    def to_free(self, shape: torch.Tensor) -> torch.Tensor:
        return _logit(shape)

    def to_shape(self, free: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(free)

    def age_years(self, shape: torch.Tensor) -> torch.Tensor:
        return age_param_to_years(shape[0, _AGE])

    def resized(self, body, shape: torch.Tensor, factor: float) -> torch.Tensor:
        ages, heights = _stature_table(body)
        target_height = float(body.height(shape)[0]) * factor
        restart = shape.clone()
        restart[0, _AGE] = float(np.interp(target_height, heights, ages))
        restart[0, _HEIGHT] = 0.5
        return restart

    def prone_rotations(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.tensor(_PRONE_RIGHT_ANNY, dtype=dtype), torch.tensor(_PRONE_LEFT_ANNY, dtype=dtype)


def alpha_for_height(body, shape: torch.Tensor, target_m: float, iterations: int = 30) -> float:
    """The alpha (kid-direction weight) at which ``shape``'s betas stand ``target_m`` tall.

    Height is linear in the rest mesh and so monotone in alpha between the adult (0) and the
    kid template (1), decreasing for a kid template shorter than the adult; the search stays in
    ``_ALPHA_RANGE`` and returns its nearer end when the target lies outside.
    """
    lo, hi = _ALPHA_RANGE
    trial = shape.detach().clone()

    def height_at(alpha: float) -> float:
        trial[0, -1] = alpha
        return float(body.height(trial)[0])

    with torch.no_grad():
        taller_at_lo = height_at(lo) > height_at(hi)
        for _ in range(iterations):
            mid = (lo + hi) / 2
            if (height_at(mid) > target_m) == taller_at_lo:
                lo = mid
            else:
                hi = mid
    return (lo + hi) / 2


class SMPLAShape:
    """SMPL-A's ten betas and alpha (the last column), optimised directly."""

    def start(self, body, prior: SubjectPrior | None, config: FitConfig) -> torch.Tensor:
        shape = body.initial_shape(alpha=config.init_alpha)
        target = height_target(prior, config)
        if target is not None:
            shape[0, -1] = alpha_for_height(body, shape, target[0])
        return shape

    def start_at(self, body, age_years: float, height_m: float, phenotype: dict[str, float] | None = None) -> torch.Tensor:
        shape = body.initial_shape(alpha=1.0)
        shape[0, -1] = alpha_for_height(body, shape, height_m)
        return shape

    def to_free(self, shape: torch.Tensor) -> torch.Tensor:
        return shape.clone()

    def to_shape(self, free: torch.Tensor) -> torch.Tensor:
        return free

    def age_years(self, shape: torch.Tensor) -> None:
        return None

    def resized(self, body, shape: torch.Tensor, factor: float) -> torch.Tensor:
        restart = shape.clone()
        restart[0, -1] = alpha_for_height(body, shape, float(body.height(shape)[0]) * factor)
        return restart

    def prone_rotations(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        to_anny = torch.tensor(_SMPL_TO_ANNY, dtype=dtype)
        return torch.tensor(_PRONE_RIGHT_ANNY, dtype=dtype) @ to_anny, torch.tensor(_PRONE_LEFT_ANNY, dtype=dtype) @ to_anny


SHAPE_SPACES: dict[str, type] = {"anny": AnnyShape, "smpl-a": SMPLAShape}


def shape_space(body) -> ShapeSpace:
    """The shape strategy of a body model, by its ``name``."""
    try:
        return SHAPE_SPACES[body.name]()
    except KeyError:
        raise ValueError(f"no shape space for body model {body.name!r}; known: {', '.join(SHAPE_SPACES)}") from None
