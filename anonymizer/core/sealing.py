"""Finished outputs that are whole or absent: written beside their place, then renamed into it.

Every writer of a finished output (a stage unit's folder, a shard, a release, a report, a cache
entry, the private map) writes ``<name>.incomplete`` next to the final path and, only when it is
whole, puts it there in one rename (:func:`seal`). A reader of the final path therefore sees the
previous finished output or the new one, never half of either; a writer that fails removes its
staging (:func:`sealed`), and one that is killed leaves only the ``.incomplete`` name, which the
next writer of that path clears.

The staging lies in the same folder as the final path, so the rename never crosses filesystems
(where it would be a copy). A file replaces a file atomically (``rename(2)``). A folder cannot be
renamed onto a non-empty folder, so an existing one is exchanged with its replacement in one
step (Linux ``renameat2(RENAME_EXCHANGE)``) and removed afterwards; where the kernel or
filesystem has no exchange, the old folder is first moved aside to ``<name>.old``, which leaves a
moment in which the final path is absent (never half).
"""

from __future__ import annotations

import ctypes
import errno
import functools
import logging
import os
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

logger = logging.getLogger(__name__)

INCOMPLETE = ".incomplete"
_SET_ASIDE = ".old"
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2  # linux/fs.h
_NO_EXCHANGE = {errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV}


def staging_path(final: str | Path, *, unique: bool = False, keep_suffix: bool = False) -> Path:
    """Where ``final`` is written before it is sealed: ``<name>.incomplete`` beside it.

    ``unique`` adds this process and thread to the name, for a path several writers may fill at
    once (a shared cache: each writes its own staging, the last rename wins and each is whole).
    ``keep_suffix`` keeps the extension last (``<stem>.incomplete<suffix>``), for writers that
    pick a format by it (USD).
    """
    final = Path(final)
    tag = INCOMPLETE + (f".{os.getpid()}.{threading.get_ident()}" if unique else "")
    if keep_suffix:
        return final.with_name(final.stem + tag + final.suffix)
    return final.with_name(final.name + tag)


def discard(path: str | Path) -> None:
    """Remove a staging file or folder, if any (a link is removed, never followed)."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


@functools.lru_cache(maxsize=1)
def _renameat2() -> Callable[..., int] | None:
    try:
        function = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # not Linux, or a libc older than glibc 2.28
        return None
    function.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    function.restype = ctypes.c_int
    return function


def _exchange(a: Path, b: Path) -> bool:
    """Swap the names ``a`` and ``b`` in one step; False where the system cannot."""
    function = _renameat2()
    if function is None:
        return False
    if function(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in _NO_EXCHANGE:
        return False
    raise OSError(code, os.strerror(code), str(a), None, str(b))


def seal(staging: str | Path, final: str | Path) -> None:
    """Put the finished ``staging`` (a file or a folder) at ``final``, replacing what is there."""
    staging, final = Path(staging), Path(final)
    if not (staging.is_dir() and not staging.is_symlink()) or not (final.exists() or final.is_symlink()):
        os.replace(staging, final)
        return
    if final.is_dir() and not final.is_symlink() and _exchange(staging, final):
        discard(staging)  # now the previous output
        return
    aside = final.with_name(final.name + _SET_ASIDE)
    discard(aside)
    os.replace(final, aside)
    os.replace(staging, final)
    discard(aside)


@contextmanager
def sealed(
    final: str | Path,
    *,
    folder: bool = False,
    unique: bool = False,
    keep_suffix: bool = False,
    keep_on_error: bool = False,
) -> Iterator[Path]:
    """Yield the staging path of ``final``; seal it there when the block ends without an error.

    With ``folder`` the staging is an empty folder to fill, else a path for one file (its parent
    exists). A leftover staging of a killed writer is cleared first. On an error the staging is
    removed (``keep_on_error`` leaves it for inspection, to be cleared by the next writer) and
    ``final`` is untouched.
    """
    final = Path(final)
    staging = staging_path(final, unique=unique, keep_suffix=keep_suffix)
    discard(staging)
    final.parent.mkdir(parents=True, exist_ok=True)
    if folder:
        staging.mkdir()
    try:
        yield staging
    except BaseException:
        if not keep_on_error:
            discard(staging)
        raise
    seal(staging, final)


def write_bytes_sealed(path: str | Path, data: bytes, *, unique: bool = False) -> None:
    """Write ``data`` to ``path`` whole or not at all."""
    with sealed(path, unique=unique) as staging:
        staging.write_bytes(data)


def write_text_sealed(path: str | Path, text: str, *, unique: bool = False) -> None:
    """Write ``text`` (UTF-8) to ``path`` whole or not at all."""
    write_bytes_sealed(path, text.encode("utf-8"), unique=unique)
