"""Copies the repository's ``pipelines/``, ``release/`` and ``schemas/`` into the wheel.

Everything else is declared in ``pyproject.toml``. These folders sit at the repository root, where
people edit them and tests read them, so ``package-data`` (which only takes files inside a
package) cannot name them; a wheel built without them loses the default pipeline, the card
templates and the schemas (:mod:`anonymizer.package.resources` finds the copies).
"""

from __future__ import annotations

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
RESOURCES = ("pipelines", "release", "schemas")


class BuildPyWithResources(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads the checkout's folders themselves
        for name in RESOURCES:
            for source in sorted(p for p in (ROOT / name).rglob("*") if p.is_file() and "__pycache__" not in p.parts):
                target = Path(self.build_lib) / "anonymizer" / "_resources" / name / source.relative_to(ROOT / name)
                self.mkpath(str(target.parent))
                self.copy_file(str(source), str(target))


setup(cmdclass={"build_py": BuildPyWithResources})
