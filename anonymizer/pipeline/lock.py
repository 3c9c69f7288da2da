"""One run at a time per output folder: an advisory lock on ``<out>/run.lock``.

Two runs on one ``--out`` would write the same stage outputs at once (one clears the other's
``.incomplete`` folder mid-write). The first run takes an exclusive ``flock`` on the lock file and
writes who it is into it; a second run fails at once with an :class:`OutputInUse` naming that
holder. The kernel drops a ``flock`` when its process ends, however it ends (a crash, SIGKILL), so
a stale lock file never blocks a later run.

The file holds the process id, the host name and the start time as Unix seconds, never as a
date: every file under ``--out`` is scanned for the sources' dates (their modification times),
and a run started on the day a source was recorded must not look like a leak.
"""

from __future__ import annotations

import datetime as dt
import fcntl
import json
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from anonymizer.core.errors import AnonymizerError, InputError

LOCK_FILE = "run.lock"
# A holder writes its details just after taking the lock; a run that finds the lock held reads
# them, and may look in the moment between the two.
_READ_TRIES = 5
_READ_PAUSE_S = 0.05


class OutputInUse(AnonymizerError):
    """Another run holds the lock of an output folder."""

    def __init__(self, out_dir: str | Path, holder: str):
        self.out_dir = str(out_dir)
        self.holder = holder
        super().__init__(
            f"{self.out_dir} is in use by another run ({holder}); wait for it to finish or give another --out"
        )


def _describe(raw: str) -> str:
    try:
        info = json.loads(raw)
        started = dt.datetime.fromtimestamp(float(info["started_unix"])).strftime("%Y-%m-%d %H:%M:%S")
        return f"pid {int(info['pid'])} on {info['host']}, started {started}"
    except (ValueError, KeyError, TypeError, OverflowError):
        return "holder unknown"


@contextmanager
def output_lock(out_dir: str | Path) -> Iterator[Path]:
    """Hold the run lock of ``out_dir`` (created when missing) for the block; yields the lock file.

    Raises:
        OutputInUse: another process holds it.
    """
    out_dir = Path(out_dir)
    path = out_dir / LOCK_FILE
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise InputError(out_dir, f"cannot be used as the output folder ({exc.strerror or exc})") from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raw = ""
            for _ in range(_READ_TRIES):
                raw = path.read_text(encoding="utf-8", errors="replace")
                if raw.strip():
                    break
                time.sleep(_READ_PAUSE_S)
            raise OutputInUse(out_dir, _describe(raw)) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started_unix": int(time.time())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode("utf-8"), 0)
        try:
            yield path
        finally:
            # Cleared before it is released: a later reader finds a holder only while one runs.
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
