"""One error root for the whole library, with subclasses that carry their context.

The CLI turns any :class:`AnonymizerError` into one clear line; anything else is a bug.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pydantic import ValidationError


class AnonymizerError(Exception):
    """Root of every error the library raises on purpose.

    Errors cross process boundaries (a unit fails in a worker, the driver reports it), so each
    one pickles with the arguments it was made with, whatever its subclass's ``__init__`` takes.
    """

    def __new__(cls, *args, **kwargs):
        self = super().__new__(cls, *args)
        self._made_with = (args, kwargs)
        return self

    def __reduce__(self):
        args, kwargs = self._made_with
        return (_rebuild_error, (type(self), args, kwargs))


class ConfigError(AnonymizerError):
    """A pipeline or stage configuration is invalid."""

    def __init__(self, problem: str, source: str | Path | None = None):
        self.problem = problem
        self.source = str(source) if source is not None else None
        super().__init__(f"{self.source}: {problem}" if self.source else problem)


class InputError(AnonymizerError):
    """An input file cannot be used. ``file`` is the path the user gave, ``problem`` says why.

    The message names the file because it goes to the steward's terminal; it is never written
    into an output folder.
    """

    def __init__(self, file: str | Path, problem: str):
        self.file = str(file)
        self.problem = problem
        super().__init__(f"{self.file}: {problem}")


class ModelFileError(AnonymizerError):
    """A body-model or detector file is missing or malformed."""

    def __init__(self, file: str | Path, problem: str):
        self.file = str(file)
        self.problem = problem
        super().__init__(f"{self.file}: {problem}")


class StageError(AnonymizerError):
    """A stage failed on one unit of work (a clip)."""

    def __init__(self, stage: str, unit: str, problem: str):
        self.stage = stage
        self.unit = unit
        self.problem = problem
        super().__init__(f"stage {stage}, {unit}: {problem}")


class VerificationError(AnonymizerError):
    """A release or stage output failed verification; ``problems`` lists every finding."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__(f"{len(self.problems)} problem(s): " + "; ".join(self.problems[:5]))


class PrivacyError(AnonymizerError):
    """Something that identifies a source was about to reach, or was found in, an output."""


def _rebuild_error(cls, args, kwargs):
    return cls(*args, **kwargs)


def format_validation_error(exc: "ValidationError") -> str:
    """Every issue of a validation error, each with its path, on one line."""
    parts = []
    for issue in exc.errors():
        if issue["type"] == "default_factory_not_called":
            continue  # a default computed from another field that failed: that field's issue says it
        where = ".".join(str(p) for p in issue["loc"]) or "(top level)"
        parts.append(f"{where}: {issue['msg']}")
    return "; ".join(parts)
