"""A process pool's workers log through the driver: their ``anonymizer`` records reach the
driver's handlers at the driver's level (a worker's stderr is the run's native-output log, so
otherwise a steward saw none of them)."""

from __future__ import annotations

import logging

import pytest

from anonymizer.pipeline.executor import ProcessExecutor


def _logging_unit(unit: int, progress) -> int:
    log = logging.getLogger("anonymizer.fit.stage")
    log.debug("unit %d: a debug line", unit)
    log.info("unit %d: fitted %d frames", unit, 10 * unit)
    log.warning("unit %d: a warning", unit)
    progress(1)
    return unit


def _failing_unit(unit: int, progress) -> int:
    logging.getLogger("anonymizer.fit.stage").warning("unit %d: giving up", unit)
    raise ValueError(f"unit {unit} failed")


@pytest.mark.parametrize("level", [logging.INFO, logging.WARNING])
def test_worker_log_records_reach_the_driver_at_its_level(level, caplog):
    caplog.set_level(level, logger="anonymizer")
    done = []
    results = {i: (r, e) for i, r, e in ProcessExecutor(workers=2).run(_logging_unit, [1, 2, 3], lambda i, n: done.append((i, n)))}
    assert results == {0: (1, None), 1: (2, None), 2: (3, None)}
    assert sorted(done) == [(0, 1), (1, 1), (2, 1)]  # progress still arrives beside the records
    lines = {(r.name, r.levelno, r.getMessage()) for r in caplog.records if r.name.startswith("anonymizer.fit")}
    warnings = {("anonymizer.fit.stage", logging.WARNING, f"unit {u}: a warning") for u in (1, 2, 3)}
    infos = {("anonymizer.fit.stage", logging.INFO, f"unit {u}: fitted {10 * u} frames") for u in (1, 2, 3)}
    assert lines == (warnings | infos if level == logging.INFO else warnings)


def test_a_failing_units_last_words_reach_the_driver(caplog):
    caplog.set_level(logging.INFO, logger="anonymizer")
    results = {i: (r, e) for i, r, e in ProcessExecutor(workers=1).run(_failing_unit, [7], lambda i, n: None)}
    assert isinstance(results[0][1], ValueError)
    assert [r.getMessage() for r in caplog.records if r.name == "anonymizer.fit.stage"] == ["unit 7: giving up"]
