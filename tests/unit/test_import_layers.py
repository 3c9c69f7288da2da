"""The stages import only the stages below them, and no two modules import each other: the
contracts in pyproject.toml (``[tool.importlinter]``), run with import-linter over the real
package, cover every subpackage, and break on an upward import or a cycle wherever it is written
(in a function body too).

The contracts' own mechanism is shown on a tiny package made here, with the same layer names:
it passes clean, and fails for an upward import inside a function, for a subpackage the list
does not name, and for two modules of one package that import each other.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

import anonymizer

PYPROJECT = Path(anonymizer.__file__).resolve().parents[1] / "pyproject.toml"
LINT = Path(sys.executable).with_name("lint-imports")


def _contracts() -> list[dict]:
    return tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["tool"]["importlinter"]["contracts"]


def _contract() -> dict:
    (contract,) = [c for c in _contracts() if c["type"] == "layers"]
    return contract


def _layer_names(contract: dict) -> list[str]:
    """Every module the layers name, optional ones (in parentheses) included, highest first."""
    names = []
    for layer in contract["layers"]:
        for part in layer.replace("|", ":").split(":"):
            names.append(part.strip().strip("()"))
    return names


def _lint(config: Path, cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run(
        [str(LINT), "--config", str(config), "--no-cache"], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )


def test_the_contract_names_every_subpackage_once():
    contract = _contract()
    assert contract["containers"] == ["anonymizer"] and contract["exhaustive"] is True
    names = _layer_names(contract)
    assert len(names) == len(set(names)) >= 15
    package = Path(anonymizer.__file__).parent
    children = {p.name for p in package.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    children |= {p.stem for p in package.glob("*.py") if p.stem != "__init__"}
    # A subpackage missing from the list would fail the lint (exhaustive); a name listed that
    # is not there must be marked optional, so that a typo cannot pass for a layer.
    assert children <= set(names)
    required = {n for layer in contract["layers"] for n in (p.strip() for p in layer.replace("|", ":").split(":")) if not n.startswith("(")}
    assert required <= children, required - children
    assert names[0] == "cli" and names[-2:] == ["body", "core"]


def test_the_package_keeps_its_layers():
    result = _lint(PYPROJECT, PYPROJECT.parent)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def test_every_package_is_checked_for_cycles():
    (acyclic,) = [c for c in _contracts() if c["type"] == "acyclic_siblings"]
    assert acyclic["ancestors"] == ["anonymizer"] and "ignore_imports" not in acyclic


def _tiny_package(root: Path, contract: dict) -> Path:
    """A package ``layered`` with one empty subpackage per layer name, linted by the same layers."""
    package = root / "layered"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name in _layer_names(contract):
        (package / name).mkdir()
        (package / name / "__init__.py").write_text("")
    layers = ",\n".join(f"    {layer!r}" for layer in contract["layers"])
    config = root / "layers.toml"
    config.write_text(
        '[tool.importlinter]\nroot_package = "layered"\n\n[[tool.importlinter.contracts]]\n'
        f'name = "layers"\ntype = "layers"\ncontainers = ["layered"]\nexhaustive = true\nlayers = [\n{layers}\n]\n\n'
        '[[tool.importlinter.contracts]]\nname = "acyclic"\ntype = "acyclic_siblings"\nancestors = ["layered"]\n'
    )
    return config


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tmp_path_factory.mktemp("layers"), _contract()


def test_a_tiny_package_with_the_same_layers_passes_clean(tiny):
    root, contract = tiny
    clean = root / "clean"
    clean.mkdir()
    config = _tiny_package(clean, contract)
    (clean / "layered" / "fit" / "__init__.py").write_text("from layered.core import x\nfrom layered import body\n")
    (clean / "layered" / "core" / "__init__.py").write_text("x = 1\n")
    result = _lint(config, clean, pythonpath=clean)
    assert result.returncode == 0, result.stdout + result.stderr


def test_an_upward_import_inside_a_function_breaks_the_layers(tiny):
    root, contract = tiny
    upward = root / "upward"
    upward.mkdir()
    config = _tiny_package(upward, contract)
    # Lazily imported, as a cycle is often hidden: still an upward dependency.
    (upward / "layered" / "detect" / "__init__.py").write_text(
        textwrap.dedent(
            """
            def detector():
                from layered.keypoints import config

                return config
            """
        )
    )
    (upward / "layered" / "keypoints" / "__init__.py").write_text("config = 1\n")
    result = _lint(config, upward, pythonpath=upward)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "layered.detect is not allowed to import layered.keypoints" in result.stdout, result.stdout


def test_a_subpackage_the_layers_do_not_name_breaks_them(tiny):
    root, contract = tiny
    unlisted = root / "unlisted"
    unlisted.mkdir()
    config = _tiny_package(unlisted, contract)
    (unlisted / "layered" / "helpers").mkdir()
    (unlisted / "layered" / "helpers" / "__init__.py").write_text("")
    result = _lint(config, unlisted, pythonpath=unlisted)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "layered.helpers" in result.stdout, result.stdout


def test_two_modules_that_import_each_other_break_the_package(tiny):
    root, contract = tiny
    cyclic = root / "cyclic"
    cyclic.mkdir()
    config = _tiny_package(cyclic, contract)
    (cyclic / "layered" / "fit" / "a.py").write_text("from layered.fit import b\n")
    (cyclic / "layered" / "fit" / "b.py").write_text("def f():\n    from layered.fit import a\n\n    return a\n")
    result = _lint(config, cyclic, pythonpath=cyclic)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "No cycles are allowed in layered.fit" in result.stdout and "1 kept, 1 broken" in result.stdout, result.stdout
