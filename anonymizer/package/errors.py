"""Errors of packaging and of reading a release (all under :class:`AnonymizerError`)."""

from __future__ import annotations

from anonymizer.core.errors import AnonymizerError


class ReleaseError(AnonymizerError):
    """A release cannot be built or opened; ``path`` names the release or file concerned."""

    def __init__(self, problem: str, path: str | None = None):
        self.problem = problem
        self.path = path
        super().__init__(f"{path}: {problem}" if path else problem)
