"""Height-for-age growth references, for the roster's height prior.

Sources (LMS parameters in ``data/who_height_for_age.csv``):
- 0-5 years: WHO Child Growth Standards. WHO Multicentre Growth Reference Study Group, "WHO Child
  Growth Standards: Length/height-for-age, weight-for-age, weight-for-length, weight-for-height
  and body mass index-for-age. Methods and development", Geneva: WHO, 2006.
- 5-19 years: WHO Growth Reference. de Onis M, Onyango AW, Borghi E, Siyam A, Nishida C,
  Siekmann J, "Development of a WHO growth reference for school-aged children and adolescents",
  Bulletin of the World Health Organization 85(9):660-667, 2007.
Height-for-age has L = 1 throughout, so the distribution is normal with mean M and SD M*S.
Past 19 years the 19-year values are used (adult stature).
"""

from __future__ import annotations

import csv
import functools
from importlib import resources
from typing import Literal

import numpy as np

Sex = Literal["female", "male"]


@functools.lru_cache(maxsize=1)
def _table() -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    text = resources.files("anonymizer.body").joinpath("data/who_height_for_age.csv").read_text(encoding="utf-8")
    rows = [r for r in csv.reader(line for line in text.splitlines() if not line.startswith("#"))][1:]
    out = {}
    for code, sex in (("M", "male"), ("F", "female")):
        sel = [r for r in rows if r[0] == code]
        months = np.array([float(r[1]) for r in sel])
        median = np.array([float(r[3]) for r in sel]) / 100
        spread = np.array([float(r[4]) for r in sel])
        out[sex] = (months, median, spread)
    return out


def height_for_age(age_months: float, sex: Sex | None = None) -> tuple[float, float]:
    """(median, SD) of standing height in metres at an age; both sexes averaged when unknown."""
    if age_months < 0:
        raise ValueError("age must not be negative")
    sexes = [sex] if sex is not None else ["female", "male"]
    medians, sds = [], []
    for s in sexes:
        months, median, spread = _table()[s]
        m = float(np.interp(age_months, months, median))
        medians.append(m)
        sds.append(m * float(np.interp(age_months, months, spread)))
    if len(sexes) == 1:
        return medians[0], sds[0]
    mean = float(np.mean(medians))
    # Mixture of the two sexes: within-sex variance plus the spread of the two medians.
    var = float(np.mean(np.square(sds)) + np.var(medians))
    return mean, var ** 0.5
