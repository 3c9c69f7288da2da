"""Builds ``anonymizer-reader`` from the repository's own modules, not copies of them.

The reader's modules live in ``../anonymizer`` beside the pipeline's, so ``packages`` cannot
find them from here; ``build_py`` copies the listed files into the wheel instead. The list is
what ``import anonymizer.release`` reaches (with the body models for ``[meshes]``); tests
import the installed reader in a venv holding numpy and pyarrow alone, and regenerate meshes in
one holding what ``[meshes]`` installs alone, so a module missing here fails them.
"""

from __future__ import annotations

import fnmatch
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

REPO = Path(__file__).resolve().parents[1]
READER_FILES = (
    "anonymizer/__init__.py",
    "anonymizer/core/__init__.py",
    "anonymizer/core/errors.py",
    "anonymizer/release/*.py",
    # [meshes]: the body models as the fit built them (registry.py), anny and, from the user's
    # own licensed files, SMPL-A
    "anonymizer/core/records.py",
    "anonymizer/body/__init__.py",
    "anonymizer/body/registry.py",
    "anonymizer/body/anny_model.py",
    "anonymizer/body/smpl.py",
    "anonymizer/body/interface.py",
    "anonymizer/body/kernels.py",
    "anonymizer/body/lbs.py",
)


class BuildReader(build_py):
    def find_package_modules(self, package, package_dir):
        # Only the listed modules of each package: anonymizer.core and .body hold pipeline code too.
        modules = super().find_package_modules(package, package_dir)
        chosen = [m for m in modules if any(fnmatch.fnmatch(Path(m[2]).resolve().relative_to(REPO).as_posix(), p) for p in READER_FILES)]
        return chosen


setup(
    packages=["anonymizer", "anonymizer.core", "anonymizer.release", "anonymizer.body"],
    package_dir={"": ".."},
    package_data={"anonymizer": ["py.typed"]},
    cmdclass={"build_py": BuildReader},
)
