"""Errors of packaging and of reading a release (all under :class:`AnonymizerError`).

:class:`ReleaseError` is defined with the reader (:mod:`anonymizer.release.errors`), which
installs on its own without this package's dependencies; packaging raises the same class.
"""

from __future__ import annotations

from anonymizer.release.errors import ReleaseError

__all__ = ["ReleaseError"]
