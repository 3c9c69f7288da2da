"""The headless Chromium the report tests look at pages with."""

from __future__ import annotations

import os
import shutil

import pytest


def chromium() -> str:
    """Path of the chromium binary; without one a CI run fails and a local run skips."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (apt-get install chromium)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return found
