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

Files are read with ``torch.load(weights_only=True)`` first: tensors and plain containers only.
The official checkpoints hold more than that (Lightning pickles its hyper-parameters, often an
omegaconf ``DictConfig``, ``dotmap.DotMap`` or ``argparse.Namespace``, its callbacks' state and
the optimizer's), which ``weights_only`` refuses; such a file is read again by a restricted
unpickler (:class:`_CheckpointUnpickler`) that resolves only what tensors are rebuilt from and
turns every other global the file names into an inert :class:`_Unloaded` stand-in, without
importing its module or calling anything from it. Only ``state_dict`` is used, so the stand-ins
are dropped. No pickled code runs either way.
"""

from __future__ import annotations

import _compat_pickle
import collections
import functools
import io
import logging
import pickle
import types
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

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


# ---------------------------------------------------------------------------------------------
# Reading a Lightning checkpoint without running what it pickled


class _Unloaded:
    """Inert stand-in for a global that a checkpoint names outside :func:`_tensor_globals`.

    The unpickler may construct it (``REDUCE``, ``NEWOBJ``), call an instance of it, hand it
    state (``BUILD``) or items (``SETITEMS``, ``APPENDS``): it keeps what it is given and does
    nothing else. It defines no attribute lookup hook, so code that expects the real object
    (a rebuild function given one in place of a storage) fails instead of acting on it.
    """

    pickled_as = "?"  # "module.name" as the file spells it; set on each per-global subclass

    # NEWOBJ calls __new__ alone, REDUCE __new__ and __init__: each keeps its arguments.
    def __new__(cls, *args: Any, **kwargs: Any) -> _Unloaded:
        self = object.__new__(cls)
        self._made_with = (args, kwargs)
        self._state = None
        self._items = []
        return self

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        """Takes what REDUCE passes; ``__new__`` has kept it."""

    def __call__(self, *args: Any, **kwargs: Any) -> _Unloaded:
        return type(self)(*args, **kwargs)

    def __setstate__(self, state: Any) -> None:
        self._state = state

    def __setitem__(self, key: Any, value: Any) -> None:
        self._items.append((key, value))

    def append(self, value: Any) -> None:
        self._items.append(value)

    def extend(self, values: Any) -> None:
        self._items.extend(values)

    def __repr__(self) -> str:
        return f"<{self.pickled_as}, not loaded>"


def _encode_latin1(text: str, encoding: str = "utf-8") -> bytes:
    """``_codecs.encode`` as protocol 2 pickles ``bytes``, for that use only."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError("refers to _codecs.encode with arguments a checkpoint does not need")
    return text.encode("latin1")


@functools.lru_cache(maxsize=1)
def _tensor_globals() -> dict[tuple[str, str], object]:
    """Every global that tensors, parameters and plain containers are rebuilt from, by
    (module, name): torch's rebuild functions, storage classes and constants (dtypes, layouts,
    memory formats), ``torch.Size``/``device``, ``OrderedDict`` and the builtins pickle uses for
    sets, bytes and complex numbers. Legacy typed storages (``torch.FloatStorage``) never get
    here: torch's own wrapper of the unpickler resolves names containing "Storage" first."""
    allowed: dict[tuple[str, str], object] = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("builtins", "set"): set,
        ("builtins", "frozenset"): frozenset,
        ("builtins", "bytearray"): bytearray,
        ("builtins", "complex"): complex,
        ("_codecs", "encode"): _encode_latin1,
        ("torch", "Size"): torch.Size,
        ("torch", "device"): torch.device,
        ("torch", "Tensor"): torch.Tensor,
        ("torch._tensor", "Tensor"): torch.Tensor,
        ("torch.nn.parameter", "Parameter"): nn.Parameter,
        ("torch", "UntypedStorage"): torch.UntypedStorage,
        ("torch.storage", "UntypedStorage"): torch.UntypedStorage,
        ("torch", "TypedStorage"): torch.TypedStorage,
        ("torch.storage", "TypedStorage"): torch.TypedStorage,
    }
    # getattr with a default: the set of rebuild functions differs between torch versions.
    for name in ("_rebuild_tensor", "_rebuild_tensor_v2", "_rebuild_tensor_v3", "_rebuild_parameter", "_rebuild_parameter_with_state"):
        function = getattr(torch._utils, name, None)
        if function is not None:
            allowed[("torch._utils", name)] = function
    # Tensor subclasses and tensors with attributes; it calls back into the functions above.
    allowed[("torch._tensor", "_rebuild_from_type_v2")] = torch._tensor._rebuild_from_type_v2
    allowed[("torch.serialization", "_get_layout")] = torch.serialization._get_layout
    constants = (torch.dtype, torch.layout, torch.memory_format, torch.qscheme)
    # vars(), not getattr: torch's module __getattr__ would import submodules on a miss.
    allowed.update({("torch", name): value for name, value in vars(torch).items() if isinstance(value, constants)})
    return allowed


class _CheckpointUnpickler(pickle.Unpickler):
    """Resolves :func:`_tensor_globals` and nothing else: every other global becomes a subclass
    of :class:`_Unloaded`, one per name, without its module being imported. ``unloaded`` maps
    each name it stood in for to that subclass (one dict per load, see
    :func:`_checkpoint_pickle_module`)."""

    unloaded: dict[str, type[_Unloaded]]  # set by the subclass of each load

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 names, as pickle's own find_class maps them (its fix_imports).
        module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        target = _tensor_globals().get((module, name))
        if target is not None:
            return target
        qualified = f"{module}.{name}"
        if qualified not in self.unloaded:
            self.unloaded[qualified] = type("_Unloaded", (_Unloaded,), {"pickled_as": qualified})
        return self.unloaded[qualified]


def _checkpoint_pickle_module() -> types.SimpleNamespace:
    """A ``pickle_module`` for ``torch.load``: what it uses of one is ``Unpickler`` (which it
    subclasses, in both its zip and its legacy format, calling our ``find_class`` through
    ``super()``), ``load`` (the legacy format's headers) and ``__name__``. Fresh per load, so
    that its ``unloaded`` record belongs to one file."""

    class Unpickler(_CheckpointUnpickler):
        unloaded: dict[str, type[_Unloaded]] = {}

    def load(file: Any, **kwargs: Any) -> Any:
        return Unpickler(file, **kwargs).load()

    return types.SimpleNamespace(__name__=f"{__name__}.checkpoint_pickle", Unpickler=Unpickler, load=load)


def _is_torchscript(data: bytes) -> bool:
    """Whether ``data`` is a TorchScript archive, which ``torch.load`` without ``weights_only``
    would hand to ``torch.jit.load`` (torch's own test: a ``constants.pkl`` record)."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            return any(record.partition("/")[2] == "constants.pkl" for record in archive.namelist())
    except (zipfile.BadZipFile, EOFError, ValueError):  # not a zip: the legacy format or garbage
        return False


def _load_checkpoint_inertly(data: bytes, path: Path) -> object:
    """``data`` (a whole ``torch.save`` file, not TorchScript) loaded with
    :class:`_CheckpointUnpickler`."""
    module = _checkpoint_pickle_module()
    try:
        content = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False, pickle_module=module)
    except Exception as exc:  # noqa: BLE001 - torch.load reports a damaged file through many types
        raise ModelFileError(path, f"is not a readable PyTorch file ({type(exc).__name__}: {exc})") from exc
    if module.Unpickler.unloaded:
        logger.debug(
            "VPoser file %s: left %d pickled type(s) unloaded: %s",
            path.name, len(module.Unpickler.unloaded), ", ".join(sorted(module.Unpickler.unloaded)),
        )
    return content


def _describe(value: object) -> str:
    """What a loaded value is, for messages: a stand-in by the name the file gave it."""
    if isinstance(value, _Unloaded) or (isinstance(value, type) and issubclass(value, _Unloaded)):
        return f"{value.pickled_as} (a pickled object, not loaded)"
    return type(value).__name__


def _state_dict_of(content: object, path: Path) -> dict[str, torch.Tensor]:
    """The VPoser weights of a loaded file: a Lightning checkpoint (``state_dict`` with keys
    prefixed ``vp_model.``) or a plain state dict, prefixed or not."""
    if isinstance(content, Mapping) and isinstance(content.get("state_dict"), Mapping):
        content = content["state_dict"]
    if not isinstance(content, Mapping):
        raise ModelFileError(path, f"holds a {_describe(content)}, not a VPoser checkpoint or state dict")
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
            problems.append(f"{key} is a {_describe(got)}, not a tensor")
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

    The official Lightning ``.ckpt`` loads as it is: what it pickled besides tensors is left
    unloaded (see the module's docstring), never run.

    Raises:
        ModelFileError: the file is missing, not a readable PyTorch file, or not a VPoser v2 model.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(path, "does not exist" if not path.exists() else "is not a file")
    try:
        # Read once, so that both attempts below see the same bytes (a few MB).
        data = path.read_bytes()
    except OSError as exc:
        raise ModelFileError(path, f"cannot be read ({exc.strerror or exc})") from exc
    if _is_torchscript(data):
        raise ModelFileError(path, "is a TorchScript archive (compiled code), not a checkpoint or state dict")
    try:
        content = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # weights_only refuses any global outside torch's list, which a Lightning checkpoint's
        # hyper-parameters and callbacks always name; read it again with those left unloaded.
        content = _load_checkpoint_inertly(data, path)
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
