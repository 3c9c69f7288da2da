"""The one way to build a body model: by name, from the backends registered here.

Every stage that poses a body (the fit, the render, the audit, the package, the demo's synthetic
clips) builds it through :func:`load_body_model`, so a name means one backend and one set of
files everywhere, and a backend is added in one place (:data:`BODY_MODELS`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Literal

import torch

from anonymizer.body.interface import BodyModel
from anonymizer.core.errors import ConfigError

BodyModelName = Literal["anny", "smpl-a"]


def _anny(model_path: Path | None, kid_template_path: Path | None, device: str, dtype: torch.dtype) -> BodyModel:
    if model_path is not None or kid_template_path is not None:
        raise ConfigError("the anny body model is embedded: give no model_path or kid_template_path")
    from anonymizer.body.anny_model import AnnyBody  # builds or loads anny's cache: only when asked for

    return AnnyBody(device=device, dtype=dtype)


def _smpla(model_path: Path | None, kid_template_path: Path | None, device: str, dtype: torch.dtype) -> BodyModel:
    missing = [n for n, p in (("model_path", model_path), ("kid_template_path", kid_template_path)) if p is None]
    if missing:
        raise ConfigError(f"the smpl-a body model needs {' and '.join(missing)} (user-supplied SMPL files)")
    from anonymizer.body.smpl import SMPLABody

    assert model_path is not None and kid_template_path is not None
    return SMPLABody(model_path, kid_template_path, device=device, dtype=dtype)


# name -> builder(model_path, kid_template_path, device, dtype); each checks its own files.
BODY_MODELS: dict[str, Callable[[Path | None, Path | None, str, torch.dtype], BodyModel]] = {"anny": _anny, "smpl-a": _smpla}


def load_body_model(
    name: BodyModelName,
    *,
    model_path: str | Path | None = None,
    kid_template_path: str | Path | None = None,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
) -> BodyModel:
    """Build the body model called ``name``.

    Args:
        name: ``"anny"`` (embedded, needs no file) or ``"smpl-a"`` (SMPL with the AGORA kid
            shape direction; needs both files, which the user supplies under SMPL's licence).
        model_path: SMPL-format ``.pkl`` or ``.npz`` (``smpl-a`` only).
        kid_template_path: ``.npy`` kid template in SMPL topology (``smpl-a`` only).
        device: torch device string.
        dtype: ``torch.float32`` or ``torch.float64``.
    Raises:
        ConfigError: an unknown name, a missing or superfluous path, or an unsupported dtype.
        ModelFileError: a model file is missing or malformed.
    """
    if dtype not in (torch.float32, torch.float64):
        raise ConfigError(f"body models run in float32 or float64, not {dtype}")
    builder = BODY_MODELS.get(name)
    if builder is None:
        raise ConfigError(f"unknown body model {name!r}; choose {' or '.join(repr(n) for n in BODY_MODELS)}")
    return builder(
        Path(model_path) if model_path is not None else None,
        Path(kid_template_path) if kid_template_path is not None else None,
        device,
        dtype,
    )
