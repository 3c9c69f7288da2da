"""Native start-up chatter goes to the log, not the terminal."""

from __future__ import annotations

import logging
import os

from anonymizer.detect.native_output import native_stderr_to_log


def test_native_writes_to_descriptor_2_are_logged_not_shown(capfd, caplog):
    logger = logging.getLogger("anonymizer.test.native")
    with caplog.at_level(logging.DEBUG, logger=logger.name):
        with native_stderr_to_log(logger):
            os.write(2, b"I0000 00:00:1 task_runner.cc:85] GPU support is not available\n")
            os.write(2, b"E0000 00:00:2 graph.cc:1] something failed\n")
        os.write(2, b"after the block\n")
    err = capfd.readouterr().err
    assert "GPU support" not in err and "something failed" not in err
    assert "after the block" in err  # descriptor 2 is restored
    levels = {r.getMessage(): r.levelno for r in caplog.records}
    assert levels["native: I0000 00:00:1 task_runner.cc:85] GPU support is not available"] == logging.DEBUG
    assert levels["native: E0000 00:00:2 graph.cc:1] something failed"] == logging.WARNING
