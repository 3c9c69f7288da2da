"""Native libraries' start-up chatter moved from the terminal into the log.

MediaPipe's C++ core (absl logging, TFLite) writes lines such as "Created TensorFlow Lite
XNNPACK delegate for CPU" and "GPU support is not available" straight to file descriptor 2 while
a graph is built, before Python can configure anything. A steward cannot act on them and they
break the progress display. :func:`native_stderr_to_log` points descriptor 2 at a temporary file
for the duration of a block (graph construction: a fraction of a second) and hands what was
written to :mod:`logging` at DEBUG, so ``--verbose`` runs still show it. Lines that look like
errors are logged at WARNING.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import tempfile
from collections.abc import Iterator

_ERROR_MARKS = ("E0000", "F0000", "ERROR", "FATAL")


@contextlib.contextmanager
def native_stderr_to_log(logger: logging.Logger) -> Iterator[None]:
    """Capture what native code writes to descriptor 2 inside the block and log it.

    Python's own ``sys.stderr`` writes inside the block are flushed first and land in the
    capture too; the block should be short and do no user-facing output.
    """
    fd = 2  # native code writes to the descriptor, whatever Python's sys.stderr is
    try:
        saved = os.dup(fd)
    except OSError:  # no descriptor 2 at all (a daemon): nothing reaches a terminal anyway
        yield
        return
    sys.stderr.flush()
    with tempfile.TemporaryFile(mode="w+b") as capture:
        os.dup2(capture.fileno(), fd)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            text = capture.read().decode("utf-8", "replace")
    for line in text.splitlines():
        if line.strip():
            level = logging.WARNING if any(line.startswith(m) or f" {m}" in line[:20] for m in _ERROR_MARKS) else logging.DEBUG
            logger.log(level, "native: %s", line.rstrip())
