"""Processes a Ray test starts, found by /proc so that each test can prove it left none behind."""

from __future__ import annotations

import os
import time
from pathlib import Path


def _stat(pid: int) -> tuple[int, str] | None:
    """(parent pid, start time) of a live process, None when it is gone or a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] == "Z" else (int(fields[1]), fields[19])


def descendants(root: int) -> dict[int, str]:
    """Every live descendant of ``root``: pid -> start time (so a reused pid is not mistaken)."""
    parents = {int(e.name): s for e in Path("/proc").iterdir() if e.name.isdigit() and (s := _stat(int(e.name))) is not None}
    found: dict[int, str] = {}
    frontier = [root]
    while frontier:
        pid = frontier.pop()
        for child, (parent, started) in parents.items():
            if parent == pid and child not in found:
                found[child] = started
                frontier.append(child)
    return found


def restore_environment(saved: dict[str, str | None]) -> None:
    """Put back the environment variables a fixture changed (None: it was not set)."""
    for name, value in saved.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


def started_since(before: dict[int, str], root: int) -> dict[int, str]:
    """Live descendants of ``root`` that ``before`` (its descendants earlier) did not hold: what a
    fixture started, not what earlier tests left (a browser's crash handler, say)."""
    return {p: t for p, t in descendants(root).items() if before.get(p) != t}


def still_running(seen: dict[int, str], wait_s: float = 30.0) -> set[int]:
    """Those of ``seen`` still alive (the same process, not a reused pid) after up to ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while (left := {p for p, started in seen.items() if (s := _stat(p)) is not None and s[1] == started}) and time.monotonic() < deadline:
        time.sleep(0.5)
    return left
