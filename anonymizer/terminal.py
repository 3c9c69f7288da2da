"""What the steward's terminal shows: logging, progress and the quieting of third-party output.

The edge of the library (the CLI uses it; no stage imports it). Two kinds of progress:

* on a terminal, :class:`RichProgress`: one bar per stage that counts what the stage counts
  (frames for most, see ``anonymizer.pipeline.runner.PROGRESS_UNITS``; the full audit's own
  steps, ``anonymizer.pipeline.audit.PROGRESS_UNITS``) with a clock that runs until the stage
  ends (:class:`StageClock`), not until its count is full;
* anywhere else (``nohup``, CI, cron, a pipe), :class:`PlainProgress`: a plain log line when a
  stage starts, one every ``interval_s`` while it runs (even when no unit has reported, so a long
  fit is visibly alive), and one when it ends with its real wall time.

Nothing here wraps a line: paths are printed whole so a steward can grep and copy them.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeRemainingColumn
from rich.text import Text

# soft_wrap: Rich would otherwise fold every line at the terminal's width (80 columns when the
# output is not a terminal), cutting paths in two.
console = Console(stderr=True, soft_wrap=True)

# Seconds between two plain progress lines; ANONYMIZER_PROGRESS_INTERVAL_S changes it.
DEFAULT_PROGRESS_INTERVAL_S = 30.0
# No "working" line before this many seconds without a stage: the short gaps between stages say nothing.
_MIN_IDLE_S = 1.0
# Third-party loggers that speak at INFO or WARNING about things a steward cannot act on
# (absl: mlcroissant's warning on every verify; datasets: "JAX version ... available").
_QUIET_LOGGERS = {"absl": logging.ERROR, "anny": logging.WARNING, "matplotlib": logging.WARNING, "PIL": logging.WARNING,
                  "OpenGL": logging.WARNING, "trimesh": logging.WARNING, "datasets": logging.WARNING, "jax": logging.WARNING}


def stage_units(stage: str) -> str:
    """What a stage's count counts: the pipeline stages' units, the full audit's steps' (labels,
    model calls, tracks), else frames (the previews)."""
    from anonymizer.pipeline.audit import PROGRESS_UNITS as AUDIT_UNITS
    from anonymizer.pipeline.runner import PROGRESS_UNITS

    return PROGRESS_UNITS.get(stage) or AUDIT_UNITS.get(stage, "frames")


def format_seconds(seconds: float) -> str:
    """``m:ss`` (``h:mm:ss`` from an hour), as the progress clock shows it."""
    whole = int(round(seconds))
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


class _ConsoleHandler(logging.Handler):
    """Log records printed through the console (above any live bars), never wrapped, no markup."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            style = "red" if record.levelno >= logging.ERROR else ("yellow" if record.levelno >= logging.WARNING else None)
            console.print(text, markup=False, highlight=False, style=style)
        except Exception:  # noqa: BLE001 - logging must never raise
            self.handleError(record)


def setup_logging(quiet: bool = False) -> None:
    """Our own messages at INFO (WARNING when quiet), everyone else's at WARNING or above."""
    handler = _ConsoleHandler()
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(logging.WARNING)
    logging.getLogger("anonymizer").setLevel(logging.WARNING if quiet else logging.INFO)
    for name, level in _QUIET_LOGGERS.items():
        logging.getLogger(name).setLevel(level)
    # Native libraries and progress bars of libraries, silenced before any of them is imported
    # (the worker processes inherit the environment).
    os.environ.setdefault("GLOG_minloglevel", "2")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    os.environ.setdefault("TQDM_DISABLE", "1")
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")


@contextlib.contextmanager
def native_stderr_to(log_file: Path) -> Iterator[None]:
    """Inside the block, what native code (MediaPipe's C++ core, TFLite, in this process or in
    any worker it starts) writes to file descriptor 2 goes to ``log_file``; the console keeps
    writing to the terminal. Does nothing when descriptor 2 is not the process's stderr (a test
    runner capturing it)."""
    try:
        real = sys.stderr.fileno() == 2
    except (AttributeError, OSError, ValueError):
        real = False
    if not real:
        yield
        return
    log_file.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    terminal = os.fdopen(os.dup(saved), "w", buffering=1, encoding="utf-8", errors="replace")
    previous_file = console.file
    with open(log_file, "ab") as sink:
        os.dup2(sink.fileno(), 2)
        console.file = terminal
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            console.file = previous_file
            terminal.close()


class StageClock(ProgressColumn):
    """A stage's wall time, from :meth:`RichProgress.start` to :meth:`RichProgress.finish`.

    Rich's own elapsed column stops when the count reaches its total, and a unit still works
    after its last item (writing and sealing its output, the worker shutting down): that clock
    would show less than the stage took. This one runs until the stage is finished, so the bar
    and the run's summary line read the same time.
    """

    def __init__(self, clock=time.monotonic):
        super().__init__()
        self._clock = clock

    def render(self, task) -> Text:
        started = task.fields.get("started")
        if started is None:
            return Text("-:--", style="progress.elapsed")
        ended = task.fields.get("ended")
        return Text(format_seconds((ended if ended is not None else self._clock()) - started), style="progress.elapsed")


class _Remaining(TimeRemainingColumn):
    """Rich's estimate of the time left, blank once the stage has ended (short of its total)."""

    def render(self, task) -> Text:
        if task.fields.get("ended") is not None:
            return Text("")
        return super().render(task)


class RichProgress:
    """Progress bars on a terminal, one per stage, counting the stage's own items."""

    def __init__(self, enabled: bool = True, clock=time.monotonic):
        self.enabled = enabled
        self._clock = clock
        self._bars = Progress(
            TextColumn("[bold]{task.description:<10}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[units]}"),
            StageClock(clock),
            _Remaining(),
            console=console,
            disable=not enabled,
        )
        self._tasks: dict[str, int] = {}

    def __enter__(self):
        self._bars.__enter__()
        return self

    def __exit__(self, *exc):
        self._bars.__exit__(*exc)

    def start(self, stage: str, total: int) -> None:
        self._tasks[stage] = self._bars.add_task(
            stage, total=total, completed=0, units=stage_units(stage), started=self._clock(), ended=None,  # nothing to do: 0/0
        )  # fmt: skip

    def advance(self, stage: str, n: int) -> None:
        self._bars.advance(self._tasks[stage], n)

    def finish(self, stage: str) -> None:
        """Stop the stage's clock. The count stays what the units reported: a stage whose units
        failed ends short of its total, as the plain lines and the summary say."""
        self._bars.update(self._tasks[stage], ended=self._clock())

    def counted(self, stage: str) -> tuple[int, int]:
        """(items counted, total) of the stage's bar."""
        task = self._bars.tasks[self._tasks[stage]]
        return int(task.completed), int(task.total)

    def elapsed(self, stage: str) -> str:
        """What the stage's clock shows now (``m:ss``)."""
        task = self._bars.tasks[self._tasks[stage]]
        return StageClock(self._clock).render(task).plain


class PlainProgress:
    """Plain, periodic log lines for output that is not a terminal.

    ``stage: 120/480 frames (25 %), 1:02 elapsed`` every ``interval_s`` while a stage runs, a
    line when it starts and one with its wall time when it ends; between stages (or after the
    last, while a full audit rebuilds its release), ``working: 1:00 since the reid stage ended`` once
    no stage has run for ``interval_s``. Thread-safe: units in a process pool report from the
    executor's drain thread.
    """

    def __init__(self, enabled: bool = True, interval_s: float | None = None, write=None):
        self.enabled = enabled
        if interval_s is None:
            interval_s = float(os.environ.get("ANONYMIZER_PROGRESS_INTERVAL_S", DEFAULT_PROGRESS_INTERVAL_S))
        self.interval_s = max(interval_s, 0.05)
        self._write = write or (lambda line: console.print(line, markup=False, highlight=False))
        self._lock = threading.Lock()
        self._stage: str | None = None
        self._done = 0
        self._total = 0
        self._started = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ended: tuple[str, float] | None = None  # the last stage finished, and when

    def __enter__(self):
        if self.enabled:
            self._thread = threading.Thread(target=self._beat, name="plain-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _line(self) -> str:
        elapsed = format_seconds(time.monotonic() - self._started)
        share = f" ({100 * self._done / self._total:.0f} %)" if self._total else ""
        return f"{self._stage}: {self._done}/{self._total} {stage_units(self._stage)}{share}, {elapsed} elapsed"

    def _beat(self) -> None:
        while not self._stop.wait(self.interval_s):
            with self._lock:
                if self._stage is not None:
                    self._write(self._line())
                elif self._ended is not None:
                    # Between stages, or after the last (the full audit's measurements): still alive.
                    last, at = self._ended
                    idle = time.monotonic() - at
                    if idle >= max(self.interval_s, _MIN_IDLE_S) and not self._stop.is_set():
                        self._write(f"working: {format_seconds(idle)} since the {last} stage ended")

    def start(self, stage: str, total: int) -> None:
        with self._lock:
            self._stage, self._done, self._total, self._started = stage, 0, total, time.monotonic()
            if self.enabled:
                # A stage with nothing to count (all reused, or no input left) says so once.
                self._write(f"{stage}: started, {total} {stage_units(stage)}" if total else f"{stage}: nothing to run (reused, or no input left)")

    def advance(self, stage: str, n: int) -> None:
        with self._lock:
            if stage == self._stage:
                self._done += n

    def finish(self, stage: str) -> None:
        with self._lock:
            if self.enabled and stage == self._stage and self._total:
                elapsed = format_seconds(time.monotonic() - self._started)
                # "ended" where the units did not count their total (one failed): not "done".
                word = "done" if self._done >= self._total else "ended"
                self._write(f"{stage}: {word}, {self._done}/{self._total} {stage_units(stage)} in {elapsed}")
            self._stage = None
            self._ended = (stage, time.monotonic())


def make_progress(quiet: bool = False):
    """Bars on a terminal, plain periodic lines anywhere else; nothing when quiet."""
    if quiet:
        return RichProgress(enabled=False)
    return RichProgress() if console.is_terminal else PlainProgress()


__all__ = ["console", "escape", "format_seconds", "make_progress", "native_stderr_to", "PlainProgress", "RichProgress", "setup_logging"]
