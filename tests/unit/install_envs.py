"""Wheels built from the working tree and installed into fresh venvs, for the install tests.

Nothing is downloaded: wheels are built with ``--no-build-isolation`` (the project venv's
setuptools) and installed with ``--no-deps --no-index``. A venv's dependencies come from the
project venv either as a ``.pth`` line naming its site-packages (every dependency, none of the
checkout: the project's own editable finder is a ``.pth`` of that folder, and lines of a ``.pth``
are not themselves scanned for ``.pth`` files) or as links to chosen packages alone.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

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
    ``link`` links only the named top-level folders and their ``*.dist-info`` / ``*.libs``.
    """
    base = getattr(sys, "_base_executable", sys.executable)
    subprocess.run([base, "-m", "venv", "--without-pip", str(path)], check=True, capture_output=True)
    python = path / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    if all_project_deps:
        (site / "project-deps.pth").write_text(f"{PROJECT_SITE}\n", encoding="utf-8")
    for name in link:
        matches = [PROJECT_SITE / name, *PROJECT_SITE.glob(f"{name}-*.dist-info"), *PROJECT_SITE.glob(f"{name}.libs")]
        found = [m for m in matches if m.exists()]
        if not found:
            raise FileNotFoundError(f"{name} is not installed in {PROJECT_SITE}")
        for item in found:
            os.symlink(item, site / item.name)
    return python


def pip_install(python: Path, wheel: Path) -> None:
    """Install one wheel into the venv of ``python`` with the project venv's pip, nothing else."""
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index", "-q", str(wheel)],
        check=True, capture_output=True, text=True, env=_quiet_env(),
    )


def _quiet_env() -> dict[str, str]:
    return {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PYTHONWARNINGS": "ignore"}
