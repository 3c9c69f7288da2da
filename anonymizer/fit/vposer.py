"""VPoser v2, our own implementation, so that a user's official checkpoint loads into it.

VPoser (Pavlakos et al., CVPR 2019, "Expressive Body Capture: 3D Hands, Face, and Body from a
Single Image"; the "V02_05" release of human_body_prior) is a variational auto-encoder over the
axis-angle rotations of SMPL-X's 21 body joints, which are SMPL's joints 1 to 21. Its code and
weights are under the Max Planck non-commercial licence, so neither ships here: this module is
written from the architecture alone, and the user points ``[fit] vposer_path`` at the checkpoint
they obtained under that licence.

What was matched (not copied) against ``human_body_prior/models/vposer_model.py`` (class
``VPoser``) and ``tools/model_loader.py`` (``load_model``), read in public mirrors of
nghorbani/human_body_prior: the layer order and sizes of ``encoder_net`` and ``decoder_net``
(an ``nn.Sequential`` each, so their state-dict keys are ``<net>.<index>.<param>``), the two
linear heads ``mu`` and ``logvar`` of the latent distribution at ``encoder_net.8``, the
six-numbers-per-joint rotation output of the decoder, and the checkpoint layout: a PyTorch
Lightning checkpoint whose ``state_dict`` keys carry the prefix ``vp_model.`` (the loader strips
it), besides which it may hold other keys (the trainer's body-model buffers), which are ignored.

    encoder_net  0 flatten (no weights)       decoder_net  0 Linear(32, 512)
                 1 BatchNorm1d(63)                         1 LeakyReLU
                 2 Linear(63, 512)                         2 Dropout(0.1)
                 3 LeakyReLU                               3 Linear(512, 512)
                 4 BatchNorm1d(512)                        4 LeakyReLU
                 5 Dropout(0.1)                            5 Linear(512, 126)
                 6 Linear(512, 512)                        6 6D -> rotation matrix (no weights)
                 7 Linear(512, 512)
                 8 latent head: mu, logvar = Linear(512, 32) each

Files are read with ``torch.load(weights_only=True)``: tensors and plain containers only, no
pickled code runs.
"""

from __future__ import annotations

import functools
import logging
import pickle
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from anonymizer.core.errors import ModelFileError

logger = logging.getLogger(__name__)

N_JOINTS = 21
N_NEURONS = 512
LATENT_DIM = 32
CHECKPOINT_PREFIX = "vp_model."


class _LatentHead(nn.Module):
    """Mean and log-variance of the latent Gaussian (the attribute names fix the state-dict keys)."""

    def __init__(self, n_in: int, latent: int):
        super().__init__()
        self.mu = nn.Linear(n_in, latent)
        self.logvar = nn.Linear(n_in, latent)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, n_in) -> ((B, latent) mean, (B, latent) scale = softplus(logvar), as VPoser v2)."""
        return self.mu(features), F.softplus(self.logvar(features))


class _SixDToMatrix(nn.Module):
    """(B, 6 * J) continuous rotation representation (Zhou et al. 2019) -> (B * J, 3, 3):
    Gram-Schmidt on the two stored columns, the third their cross product."""

    def forward(self, six: torch.Tensor) -> torch.Tensor:
        pairs = six.reshape(-1, 3, 2)
        first = F.normalize(pairs[..., 0], dim=-1)
        second = F.normalize(pairs[..., 1] - (first * pairs[..., 1]).sum(-1, keepdim=True) * first, dim=-1)
        return torch.stack([first, second, torch.linalg.cross(first, second, dim=-1)], dim=-1)


class VPoser(nn.Module):
    """VPoser v2's encoder and decoder; :meth:`latent_mean` is what the fit's prior uses."""

    n_joints = N_JOINTS
    latent_dim = LATENT_DIM

    def __init__(self, n_neurons: int = N_NEURONS, latent_dim: int = LATENT_DIM):
        super().__init__()
        n_features = N_JOINTS * 3
        self.latent_dim = latent_dim
        self.encoder_net = nn.Sequential(
            nn.Flatten(),
            nn.BatchNorm1d(n_features),
            nn.Linear(n_features, n_neurons),
            nn.LeakyReLU(),
            nn.BatchNorm1d(n_neurons),
            nn.Dropout(0.1),
            nn.Linear(n_neurons, n_neurons),
            nn.Linear(n_neurons, n_neurons),
            _LatentHead(n_neurons, latent_dim),
        )
        self.decoder_net = nn.Sequential(
            nn.Linear(latent_dim, n_neurons),
            nn.LeakyReLU(),
            nn.Dropout(0.1),
            nn.Linear(n_neurons, n_neurons),
            nn.LeakyReLU(),
            nn.Linear(n_neurons, N_JOINTS * 6),
            _SixDToMatrix(),
        )

    def encode(self, body_pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 21, 3) or (B, 63) axis-angle -> ((B, latent) mean, (B, latent) scale)."""
        return self.encoder_net(body_pose)

    def latent_mean(self, body_pose: torch.Tensor) -> torch.Tensor:
        """(B, latent) encoder mean of (B, 21, 3) axis-angle rotations (radians)."""
        return self.encode(body_pose)[0]

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, latent) -> (B, 21, 3, 3) rotation matrices."""
        return self.decoder_net(latent).reshape(latent.shape[0], N_JOINTS, 3, 3)


def _state_dict_of(content: object, path: Path) -> dict[str, torch.Tensor]:
    """The VPoser weights of a loaded file: a Lightning checkpoint (``state_dict`` with keys
    prefixed ``vp_model.``) or a plain state dict, prefixed or not."""
    if isinstance(content, Mapping) and isinstance(content.get("state_dict"), Mapping):
        content = content["state_dict"]
    if not isinstance(content, Mapping):
        raise ModelFileError(path, f"holds a {type(content).__name__}, not a VPoser checkpoint or state dict")
    keys = [k for k in content if isinstance(k, str)]
    if any(k.startswith(CHECKPOINT_PREFIX) for k in keys):
        return {k[len(CHECKPOINT_PREFIX):]: content[k] for k in keys if k.startswith(CHECKPOINT_PREFIX)}
    return {k: content[k] for k in keys}


def vposer_from_state_dict(state: Mapping[str, object], path: str | Path) -> VPoser:
    """A VPoser in eval mode, frozen, with ``state``'s weights; every problem reported at once.

    Raises:
        ModelFileError: weights missing, not tensors, or of the wrong shape.
    """
    path = Path(path)
    model = VPoser()
    expected = model.state_dict()
    problems = []
    # BatchNorm's update counter only matters in training; files written without it still load.
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    if missing:
        problems.append(f"missing weight(s) {', '.join(missing)}")
    for key, want in expected.items():
        if key not in state:
            continue
        got = state[key]
        if not isinstance(got, torch.Tensor):
            problems.append(f"{key} is a {type(got).__name__}, not a tensor")
        elif tuple(got.shape) != tuple(want.shape):
            problems.append(f"{key} has shape {tuple(got.shape)}, expected {tuple(want.shape)}")
        elif want.is_floating_point() and not bool(torch.isfinite(got).all()):
            problems.append(f"{key} holds non-finite values")
    if problems:
        raise ModelFileError(path, "is not a VPoser v2 (V02_05) model: " + "; ".join(problems))
    extra = sorted(set(state) - set(expected))
    if extra:
        logger.debug("VPoser file %s: ignoring %d key(s) outside the model", path.name, len(extra))
    model.load_state_dict({k: v for k, v in state.items() if k in expected}, strict=False)
    model.eval()
    for parameter in model.parameters():
        parameter.requires_grad_(False)
    return model


def read_vposer(path: str | Path) -> VPoser:
    """A VPoser (float32, CPU, eval mode, frozen) from a checkpoint or state-dict file.

    Raises:
        ModelFileError: the file is missing, not loadable with ``weights_only=True``, or not a
            VPoser v2 model.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "does not exist" if not path.exists() else "is not a file")
    try:
        content = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ModelFileError(
            path,
            f"holds objects other than tensors and plain containers, which are not loaded ({exc}); "
            "save its state_dict alone with torch.save and point vposer_path at that",
        ) from exc
    except Exception as exc:  # noqa: BLE001 - torch.load reports a damaged file through many types
        raise ModelFileError(path, f"is not a readable PyTorch file ({type(exc).__name__}: {exc})") from exc
    return vposer_from_state_dict(_state_dict_of(content, path), path)


@functools.lru_cache(maxsize=4)
def _cached_vposer(path: Path, size: int, mtime_ns: int, device: str, dtype: torch.dtype) -> VPoser:
    return read_vposer(path).to(device=device, dtype=dtype)


def load_vposer(path: str | Path, *, device: str = "cpu", dtype: torch.dtype = torch.float32) -> VPoser:
    """:func:`read_vposer`, moved to ``device``/``dtype``, once per process and file version."""
    path = Path(path).resolve()
    try:
        stat = path.stat()
    except OSError:
        return read_vposer(path)  # reports the missing file
    return _cached_vposer(path, stat.st_size, stat.st_mtime_ns, str(device), dtype)
