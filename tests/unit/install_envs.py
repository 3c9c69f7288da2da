"""Wheels built from the working tree and installed into fresh venvs, for the install tests.

Nothing is downloaded: wheels are built with ``--no-build-isolation`` (the project venv's
setuptools) and installed with ``--no-deps --no-index``. A venv's dependencies come from the
project venv either as a ``.pth`` line naming its site-packages (every dependency, none of the
checkout: the project's own editable finder is a ``.pth`` of that folder, and lines of a ``.pth``
are not themselves scanned for ``.pth`` files) or as links to chosen distributions and what they
require, nothing else.
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[2]
PROJECT_SITE = Path(sysconfig.get_paths()["purelib"])
# What a wheel is built from: the tracked and new files of these paths (never build outputs).
SOURCE_PATHS = ("anonymizer", "pipelines", "release", "schemas", "reader", "pyproject.toml", "setup.py", "MANIFEST.in", "README.md")


def copy_sources(dest: Path) -> Path:
    """The working tree's sources of a build, copied to ``dest`` (so no build output lands in the checkout)."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "--", *SOURCE_PATHS],
        cwd=REPO, check=True, capture_output=True, text=True,
    ).stdout.splitlines()
    for rel in listed:
        source = REPO / rel
        if source.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / rel)
    return dest


def build_wheel(project: Path, out: Path) -> Path:
    """The wheel of the project folder ``project`` (holding its pyproject.toml)."""
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", str(out), str(project)],
        check=True, capture_output=True, text=True, env=_quiet_env(),
    )
    (wheel,) = out.glob("*.whl")
    return wheel


def make_venv(path: Path, *, all_project_deps: bool = False, link: tuple[str, ...] = ()) -> Path:
    """A fresh venv without system site-packages; returns its python.

    ``all_project_deps`` puts the project venv's site-packages on its path (a ``.pth`` line);
    ``link`` links the named distributions of the project venv and, recursively, the ones they
    require (:func:`requirement_closure`): a venv that holds what installing them would, alone.
    """
    base = getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base, "-m", "venv", "--without-pip", str(path)], check=True, capture_output=True)
    python = path / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    if all_project_deps:
        (site / "project-deps.pth").write_text(f"{PROJECT_SITE}\n", encoding="utf-8")
    for top in sorted({top for dist in requirement_closure(link) for top in _top_level_entries(dist)}):
        os.symlink(PROJECT_SITE / top, site / top)
    return python


def requirement_closure(names: tuple[str, ...]) -> list[importlib.metadata.Distribution]:
    """The project venv's distributions ``names`` and every one they require (no extras;
    environment markers evaluated here)."""
    found: dict[str, importlib.metadata.Distribution] = {}
    todo = list(names)
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in found:
            continue
        try:
            found[key] = dist = importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            raise FileNotFoundError(f"{name} is not installed in {PROJECT_SITE}") from None
        for line in dist.requires or ():
            requirement = Requirement(line)
            if requirement.marker is None or requirement.marker.evaluate({"extra": ""}):
                todo.append(requirement.name)
    return list(found.values())


def _top_level_entries(dist: importlib.metadata.Distribution) -> set[str]:
    """The site-packages entries a distribution installed (packages, modules, its dist-info);
    scripts outside site-packages and ``.pth`` hooks are left out."""
    entries = {f.parts[0] for f in dist.files or () if f.parts[0] != ".."}
    return {e for e in entries if e != "__pycache__" and not e.endswith(".pth") and (PROJECT_SITE / e).exists()}


def pip_install(python: Path, wheel: Path) -> None:
    """Install one wheel into the venv of ``python`` with the project venv's pip, nothing else."""
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q", str(wheel)],
        check=True, capture_output=True, text=True, env=_quiet_env(),
    )


def _quiet_env() -> dict[str, str]:
    return {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PYTHONWARNINGS": "ignore"}
