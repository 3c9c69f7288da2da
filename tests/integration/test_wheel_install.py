"""The built wheel works outside the checkout: the default pipeline, the card templates and the
schemas travel inside it, and the demo runs from another folder.

The wheel is built from the working tree and installed with ``--no-deps`` into a fresh venv
(no system site-packages); the venv finds the dependencies in the project venv through one
``.pth`` line (see tests/unit/install_envs.py), which neither downloads anything nor puts the
checkout on the path: the test checks that every resource comes from the installed copy.
"""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit"))
from install_envs import build_wheel, copy_sources, make_venv, pip_install  # noqa: E402

PROBE = r'''
import json
import anonymizer, anonymizer.cli as cli
from anonymizer.package import card, release
from anonymizer.pipeline.config import load_pipeline
config = load_pipeline(cli.DEFAULT_PIPELINE)
print(json.dumps({
    "package": anonymizer.__file__, "pipeline": str(cli.DEFAULT_PIPELINE), "templates": str(card.TEMPLATE_DIR),
    "schemas": str(release.DEFAULT_SCHEMA_DIR), "licence": card.licence_text("anny")[:40],
    "n_templates": len(card.template_files()), "stages": sorted(config.model_dump())[:3],
}))
'''


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("wheel")
    wheel = build_wheel(copy_sources(root / "src"), root / "wheels")
    python = make_venv(root / "venv", all_project_deps=True)
    pip_install(python, wheel)
    return wheel, python


def test_the_wheel_carries_the_pipelines_templates_and_schemas(installed):
    wheel, _ = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for required in ("anonymizer/_resources/pipelines/default.toml", "anonymizer/_resources/release/README.md.tmpl",
                     "anonymizer/_resources/release/licences/anny.md", "anonymizer/_resources/release/croissant.json",
                     "anonymizer/_resources/schemas/release-manifest-2.1.0.schema.json"):
        assert required in names, required


def test_the_installed_package_reads_its_own_copies_from_another_folder(installed, tmp_path):
    _, python = installed
    done = subprocess.run([str(python), "-c", PROBE], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    found = json.loads(done.stdout.splitlines()[-1])
    venv = str(python.parents[1])
    for key in ("package", "pipeline", "templates", "schemas"):
        assert found[key].startswith(venv), (key, found[key])
    assert found["licence"] and found["n_templates"] >= 6


@pytest.mark.slow
def test_the_installed_demo_runs_from_another_folder(installed, tmp_path):
    _, python = installed
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    done = subprocess.run(
        [str(python.parent / "anonymizer"), "demo", "--out", "demo-out", "--seconds", "2", "--width", "480", "--height", "360", "-q"],
        cwd=elsewhere, capture_output=True, text=True, timeout=1800,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (manifest,) = (elsewhere / "demo-out" / "release").glob("*/*/manifest.json")
    card = (manifest.parent / "README.md").read_text()
    assert card.startswith("---\n") and "## Loading" in card  # rendered from the packaged template
    verified = subprocess.run([str(python.parent / "anonymizer"), "verify", str(manifest.parent)], cwd=elsewhere, capture_output=True, text=True)
    assert verified.returncode == 0, verified.stdout + verified.stderr


def test_a_wheel_built_from_the_sdist_carries_them_too(tmp_path):
    """pip installs from the sdist where no wheel fits: MANIFEST.in must put the folders in it."""
    import tarfile

    source = copy_sources(tmp_path / "src")
    subprocess.run(
        [sys.executable, "-c", f"from setuptools import build_meta; build_meta.build_sdist({str(tmp_path / 'sdist')!r})"],
        cwd=source, check=True, capture_output=True, text=True,
    )
    (sdist,) = (tmp_path / "sdist").glob("*.tar.gz")
    with tarfile.open(sdist) as archive:
        archive.extractall(tmp_path / "unpacked", filter="data")
    (project,) = (tmp_path / "unpacked").iterdir()
    names = set(zipfile.ZipFile(build_wheel(project, tmp_path / "wheels")).namelist())
    tracked = subprocess.run(["git", "ls-files", "pipelines", "release", "schemas"], cwd=Path(__file__).resolve().parents[2],
                             check=True, capture_output=True, text=True).stdout.split()
    assert tracked and {f"anonymizer/_resources/{path}" for path in tracked} <= names
