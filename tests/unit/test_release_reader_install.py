"""The light reader (``reader/``, ``anonymizer-reader``) installs and reads a release in a venv
that holds numpy and pyarrow and nothing else, and imports in under a second; with what its
``[meshes]`` extra declares (and nothing else) it regenerates the meshes and gives the PyTorch
datasets the full package does."""

from __future__ import annotations

import json
import os
import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest
from packaging.requirements import Requirement

import anonymizer
import anonymizer.release
from install_envs import REPO, build_wheel, copy_sources, make_venv, pip_install
from release_sessions import build_signed_release

IMPORT_BUDGET_S = 1.0

SCRIPT = r'''
import json, sys, time
start = time.perf_counter()
import anonymizer.release
seconds = time.perf_counter() - start
heavy = sorted(m for m in ("torch", "pydantic", "pandas", "anonymizer.package", "anonymizer.body") if m in sys.modules)
release = anonymizer.release.open(sys.argv[1])
session = release.sessions[0]
arrays = session.arrays()
motion = session.motion()
frame = next(session.frames())
errors = {}
for name, call in (("vertices", lambda: session.vertices(slice(0, 1))), ("torch", lambda: release.torch_dataset())):
    try:
        call()
        errors[name] = None
    except anonymizer.release.ReleaseError as exc:
        errors[name] = "ReleaseError: " + str(exc)
    except ImportError as exc:
        errors[name] = "ImportError: " + str(exc)
print(json.dumps({
    "seconds": seconds, "heavy": heavy, "file": anonymizer.release.__file__,
    "sessions": [s.session_id for s in release.sessions], "body_pose": arrays["body_pose"].tolist(),
    "npz_transl": motion["transl"].tolist(), "phenotype": frame.phenotype.tolist(),
    "info": release.info(), "errors": errors,
}))
'''


MESHES_SCRIPT = r'''
import json, sys
import anonymizer.release
release = anonymizer.release.open(sys.argv[1])
session = release.sessions[0]
item = release.torch_dataset(window=4)[1]
print(json.dumps({
    "file": anonymizer.release.__file__, "vertices": session.vertices([0, 5]).tolist(), "n_faces": len(session.faces),
    "item": {k: v.tolist() for k, v in item.items() if hasattr(v, "tolist")},
}))
'''


def _reader_requirements(extra: str | None = None) -> tuple[str, ...]:
    """The distribution names ``anonymizer-reader`` (with ``extra``) declares."""
    project = tomllib.loads((REPO / "reader" / "pyproject.toml").read_text())["project"]
    lines = project["dependencies"] + (project["optional-dependencies"][extra] if extra else [])
    return tuple(dict.fromkeys(Requirement(line).name for line in lines))


@pytest.fixture(scope="module")
def reader_wheel(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("reader-wheel")
    return build_wheel(copy_sources(root / "src") / "reader", root / "wheels")


@pytest.fixture(scope="module")
def light_python(reader_wheel, tmp_path_factory) -> Path:
    assert _reader_requirements() == ("numpy", "pyarrow")
    python = make_venv(tmp_path_factory.mktemp("reader-install") / "venv", link=_reader_requirements())
    pip_install(python, reader_wheel)
    return python


@pytest.fixture(scope="module")
def meshes_python(reader_wheel, tmp_path_factory) -> Path:
    python = make_venv(tmp_path_factory.mktemp("reader-meshes") / "venv", link=_reader_requirements("meshes"))
    pip_install(python, reader_wheel)
    return python


@pytest.fixture(scope="module")
def small_release(tmp_path_factory) -> Path:
    return build_signed_release(tmp_path_factory.mktemp("release"))


def _run(python: Path, release: Path, cwd: Path, script: str = SCRIPT) -> dict:
    # anny's build cache is kept (building it takes a minute and ~800 MB); nothing else of ours is passed on.
    env = {"PATH": "/usr/bin:/bin", **{k: os.environ[k] for k in ("HOME", "ANNY_CACHE_DIR") if k in os.environ}}
    done = subprocess.run([str(python), "-c", script, str(release)], cwd=cwd, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_the_light_venv_holds_numpy_and_pyarrow_alone(light_python):
    found = subprocess.run(
        [str(light_python), "-c", "import importlib.util as u; print([m for m in ('numpy','pyarrow','torch','pydantic','pandas','mediapipe','anny') if u.find_spec(m)])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()
    assert found == "['numpy', 'pyarrow']"


def test_the_light_reader_reads_a_release_as_the_full_one_does(light_python, small_release, tmp_path):
    out = _run(light_python, small_release, tmp_path)
    assert str(light_python.parents[1]) in out["file"], "the installed reader, not the checkout, was imported"
    assert out["heavy"] == []
    full = anonymizer.release.open(small_release)
    session = full.sessions[0]
    assert out["sessions"] == [s.session_id for s in full.sessions]
    np.testing.assert_array_equal(np.array(out["body_pose"], np.float32), session.arrays()["body_pose"])
    np.testing.assert_array_equal(np.array(out["npz_transl"], np.float32), session.motion()["transl"])
    np.testing.assert_allclose(out["phenotype"], list(session.phenotype.values()), rtol=1e-6)
    assert out["info"] == json.loads(json.dumps(full.info()))
    # What needs more than the light install says what to install, in one line.
    assert out["errors"]["vertices"].startswith("ReleaseError") and "anonymizer-reader[meshes]" in out["errors"]["vertices"]
    assert out["errors"]["torch"].startswith("ReleaseError") and "anonymizer-reader[torch]" in out["errors"]["torch"]


def test_the_meshes_extra_alone_regenerates_meshes_and_gives_torch_datasets(meshes_python, small_release, tmp_path):
    out = _run(meshes_python, small_release, tmp_path, MESHES_SCRIPT)
    assert str(meshes_python.parents[1]) in out["file"]
    full = anonymizer.release.open(small_release)
    session = full.sessions[0]
    np.testing.assert_allclose(np.array(out["vertices"]), session.vertices([0, 5]), atol=1e-6)
    assert out["n_faces"] == len(session.faces) > 1000
    item = full.torch_dataset(window=4)[1]
    assert sorted(out["item"]) == sorted(k for k, v in item.items() if hasattr(v, "tolist"))
    for key, value in out["item"].items():
        np.testing.assert_array_equal(np.array(value, dtype=float), item[key].numpy().astype(float), err_msg=key)


def test_the_light_reader_imports_in_under_a_second(light_python, tmp_path):
    # The best of three fresh interpreters: the machine is shared, and one slow start is not the reader's.
    code = "import time; t = time.perf_counter(); import anonymizer.release; print(time.perf_counter() - t)"
    times = [float(subprocess.run([str(light_python), "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True).stdout) for _ in range(3)]
    assert min(times) < IMPORT_BUDGET_S, times


def test_the_reader_version_is_the_package_version():
    project = tomllib.loads((REPO / "reader" / "pyproject.toml").read_text())["project"]
    assert project["version"] == anonymizer.__version__
    listed = re.findall(r'"(anonymizer/[^"]+)"', (REPO / "reader" / "setup.py").read_text())
    assert all(list(REPO.glob(p)) for p in listed), listed
