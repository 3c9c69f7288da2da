"""The reader's error: the one :class:`ReleaseError`, also raised by packaging."""

from __future__ import annotations

from anonymizer.core.errors import AnonymizerError


class ReleaseError(AnonymizerError):
    """A release cannot be built or opened; ``path`` names the release or file concerned."""

    def __init__(self, problem: str, path: str | None = None):
        self.problem = problem
        self.path = path
        super().__init__(f"{path}: {problem}" if path else problem)
