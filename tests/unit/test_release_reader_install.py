"""The light reader (``reader/``, ``anonymizer-reader``) installs and reads a release in a venv
that holds numpy and pyarrow and nothing else, and imports in under a second."""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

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


@pytest.fixture(scope="module")
def light_python(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("reader-install")
    wheel = build_wheel(copy_sources(root / "src") / "reader", root / "wheels")
    python = make_venv(root / "venv", link=("numpy", "pyarrow"))
    pip_install(python, wheel)
    return python


@pytest.fixture(scope="module")
def small_release(tmp_path_factory) -> Path:
    return build_signed_release(tmp_path_factory.mktemp("release"))


def _run(python: Path, release: Path, cwd: Path) -> dict:
    done = subprocess.run([str(python), "-c", SCRIPT, str(release)], cwd=cwd, capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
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
