"""Stage code versions are derived from source: a changed stage (or a module it runs, or a
dependency's version) reruns; an unrelated change does not; one checkout gives one version."""

from __future__ import annotations

import importlib.metadata
import shutil
import textwrap
from pathlib import Path

import pytest

from anonymizer import __version__
from anonymizer.core import codeversion
from anonymizer.core.codeversion import code_digest, distribution_versions, package_root, source_files
from anonymizer.pipeline.units import STAGE_MODULES, stage_code_version

FIT = STAGE_MODULES["fit"]
INGEST = STAGE_MODULES["ingest"]
PACKAGE = STAGE_MODULES["package"]


@pytest.fixture(autouse=True)
def _fresh_cache():
    code_digest.cache_clear()
    yield
    code_digest.cache_clear()


@pytest.fixture
def checkout(tmp_path) -> Path:
    """A copy of this checkout's ``anonymizer`` package, to edit freely."""
    root = tmp_path / "checkout"
    shutil.copytree(package_root() / "anonymizer", root / "anonymizer", ignore=shutil.ignore_patterns("__pycache__"))
    return root


def _append(path: Path, text: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + text, encoding="utf-8")


def test_a_copy_elsewhere_has_the_same_version_and_bytecode_does_not_count(checkout):
    before = code_digest(FIT, checkout)
    assert code_digest(FIT, checkout) == before
    code_digest.cache_clear()
    assert code_digest(FIT, checkout) == before
    assert code_digest(FIT) == before  # the installed checkout, in another folder
    cache = checkout / "anonymizer" / "fit" / "__pycache__"
    cache.mkdir()
    (cache / "stage.cpython-311.pyc").write_bytes(b"\0bytecode")
    (checkout / "anonymizer" / "fit" / ".stage.py.swp").write_bytes(b"editor")
    code_digest.cache_clear()
    assert code_digest(FIT, checkout) == before


def test_a_changed_module_the_fit_runs_changes_the_fit_version(checkout):
    # 876940c changed anonymizer/fit/aionhmr.py, not the stage module, and no version was bumped.
    before = {m: code_digest(m, checkout) for m in (FIT, INGEST)}
    _append(checkout / "anonymizer" / "fit" / "aionhmr.py", "\n_FLOOR_MARGIN = 0.0\n")
    code_digest.cache_clear()
    assert code_digest(FIT, checkout) != before[FIT]
    assert code_digest(INGEST, checkout) == before[INGEST]  # the ingest never runs the fit


def test_a_lower_layer_and_package_data_count(checkout):
    before = code_digest(FIT, checkout)
    _append(checkout / "anonymizer" / "body" / "lbs.py", "\n# changed\n")
    code_digest.cache_clear()
    after_body = code_digest(FIT, checkout)
    assert after_body != before
    _append(checkout / "anonymizer" / "body" / "data" / "who_height_for_age.csv", "\n")
    code_digest.cache_clear()
    assert code_digest(FIT, checkout) != after_body


def test_an_unrelated_stage_change_leaves_the_version_alone(checkout):
    before = {m: code_digest(m, checkout) for m in (FIT, INGEST, PACKAGE)}
    _append(checkout / "anonymizer" / "package" / "bvh.py", "\n# changed\n")
    _append(checkout / "anonymizer" / "cli.py", "\n# changed\n")
    code_digest.cache_clear()
    assert code_digest(FIT, checkout) == before[FIT]
    assert code_digest(INGEST, checkout) == before[INGEST]
    assert code_digest(PACKAGE, checkout) != before[PACKAGE]


def test_a_dependency_version_changes_the_versions_of_stages_that_import_it(monkeypatch):
    before = {m: code_digest(m) for m in (FIT, INGEST)}
    assert "torch" in distribution_versions(FIT) and "torch" not in distribution_versions(INGEST)
    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "9.9.9" if name == "torch" else real(name))
    code_digest.cache_clear()
    assert code_digest(FIT) != before[FIT]
    assert code_digest(INGEST) == before[INGEST]


def test_the_walk_follows_lazy_and_named_imports_and_skips_type_checking(tmp_path):
    package = tmp_path / "anonymizer"
    files = {
        "__init__.py": "",
        "core/__init__.py": "",
        "core/shared.py": "import numpy\n",
        "core/typing_only.py": "",
        "core/by_name.py": "",
        "core/unused.py": "",
        "stage/__init__.py": "",
        "stage/data/table.csv": "a,b\n",
        "stage/run.py": """
            from typing import TYPE_CHECKING

            if TYPE_CHECKING:
                from anonymizer.core import typing_only

            TARGET = "anonymizer.core.by_name:Thing"

            def run():
                from anonymizer.core import shared
        """,
    }
    for name, text in files.items():
        path = package / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
    found = [p.relative_to(tmp_path).as_posix() for p in source_files("anonymizer.stage.run", tmp_path)]
    assert found == [
        "anonymizer/__init__.py",
        "anonymizer/core/__init__.py",
        "anonymizer/core/by_name.py",
        "anonymizer/core/shared.py",
        "anonymizer/stage/__init__.py",
        "anonymizer/stage/data/table.csv",
        "anonymizer/stage/run.py",
    ]
    assert set(distribution_versions("anonymizer.stage.run", tmp_path)) == {"numpy"}


def test_stage_versions_are_readable_and_feed_the_keys(monkeypatch):
    from anonymizer.shapes import stage as mitigation
    from anonymizer.shapes.config import ReidConfig

    versions = {stage: stage_code_version(stage) for stage in STAGE_MODULES}
    assert all(v.startswith(f"{__version__}/") for v in versions.values())
    assert len(set(versions.values())) == len(versions)
    key = mitigation.shapes_key(ReidConfig(), ["fit-a"])
    monkeypatch.setattr(codeversion, "code_digest", lambda module, root=None: "0" * 64)
    assert mitigation.shapes_code_version() == f"{__version__}/{'0' * 16}"
    assert mitigation.shapes_key(ReidConfig(), ["fit-a"]) != key
