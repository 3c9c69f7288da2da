"""Code versions derived from source: a stage's key changes whenever the code its results come from does.

A hand-bumped version number goes stale the first time someone forgets it (a changed fit reused
stale fits). Instead, a module's code version hashes:

- the source of every ``anonymizer`` module it runs, found by walking its imports: every
  ``import`` statement anywhere in a module (function bodies included: heavy modules are imported
  lazily), except those under ``if TYPE_CHECKING:``, which never run; a string constant naming an
  ``anonymizer`` module (``"anonymizer.x.y"`` or ``"anonymizer.x.y:obj"``) counts too, as that is
  how modules loaded by name are written. The walk, not a hand-kept list per stage, because a list
  goes stale exactly like the number did;
- the data files of every package the walk reaches (``body/data/*.csv``);
- the installed version of every third-party distribution those modules import (torch, anny,
  mediapipe ...), from :mod:`importlib.metadata`.

Modules are named by their POSIX path relative to the folder that holds the ``anonymizer``
package, and ``__pycache__`` and hidden files are ignored, so one checkout gives one version on
every machine and in every folder. The walk reads files only; nothing is imported.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import re
import sys
from importlib import metadata
from pathlib import Path

import anonymizer
from anonymizer import __version__
from anonymizer.core.hashing import canonical_json

TOP_PACKAGE = "anonymizer"
DIGEST_CHARS = 16  # of the code digest shown in a code version; 64 bits
_NOT_INSTALLED = "not installed"
_NAMED_MODULE = re.compile(rf"^{TOP_PACKAGE}(\.[A-Za-z_]\w*)+(:[\w.]+)?$")


def package_root() -> Path:
    """The folder that holds the installed (or checked-out) ``anonymizer`` package."""
    return Path(anonymizer.__file__).resolve().parent.parent


def code_version(module: str) -> str:
    """Human-readable code version of ``module``: ``<package version>/<digest of its code>``."""
    return f"{__version__}/{code_digest(module)[:DIGEST_CHARS]}"


@functools.lru_cache(maxsize=None)
def code_digest(module: str, root: Path | None = None) -> str:
    """SHA-256 (hex) of the code ``module``'s results depend on; cached for the process.

    ``root`` is the folder holding the ``anonymizer`` package (default: the one imported).
    """
    root = package_root() if root is None else Path(root)
    files = [(path.relative_to(root).as_posix(), _file_digest(path)) for path in source_files(module, root)]
    payload = {"files": files, "distributions": sorted(distribution_versions(module, root).items())}
    return hashlib.sha256(canonical_json(payload)).hexdigest()


def source_files(module: str, root: Path | None = None) -> list[Path]:
    """Every file of ``anonymizer`` the results of ``module`` depend on, sorted by relative path."""
    root = package_root() if root is None else Path(root)
    modules, _ = _closure(module, root)
    files = {_module_file(root, name) for name in modules}
    for name in modules:
        path = _module_file(root, name)
        if path is not None and path.name == "__init__.py":
            files.update(_package_data(path.parent))
    files.discard(None)
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def distribution_versions(module: str, root: Path | None = None) -> dict[str, str]:
    """Installed version of each third-party distribution ``module``'s code imports."""
    root = package_root() if root is None else Path(root)
    _, external = _closure(module, root)
    provides = _packages_distributions()
    versions: dict[str, str] = {}
    for imported in sorted(external):
        top = imported.split(".")[0]
        names = provides.get(top)
        if not names:
            versions.setdefault(top, _NOT_INSTALLED)
            continue
        for name in _narrow(sorted(set(names)), imported):
            try:
                versions[name] = metadata.version(name)
            except metadata.PackageNotFoundError:
                versions[name] = _NOT_INSTALLED
    return versions


@functools.lru_cache(maxsize=None)
def _packages_distributions() -> dict[str, list[str]]:
    return metadata.packages_distributions()  # reads every installed RECORD: once a process


def _narrow(names: list[str], imported: str) -> list[str]:
    """Of the distributions sharing a namespace package (``google``), those holding ``imported``."""
    parts = imported.split(".")
    if len(names) < 2 or len(parts) < 2:
        return names
    prefix, single = "/".join(parts[:2]) + "/", "/".join(parts[:2]) + ".py"
    holding = [n for n in names if any(f.as_posix().startswith(prefix) or f.as_posix() == single for f in _dist_files(n))]
    return holding or names


@functools.lru_cache(maxsize=None)
def _dist_files(name: str) -> tuple:
    try:
        return tuple(metadata.files(name) or ())
    except metadata.PackageNotFoundError:
        return ()


def _file_digest(path: Path) -> str:
    data = path.read_bytes()
    if path.suffix == ".py":
        data = data.replace(b"\r\n", b"\n")  # a Windows checkout of the same commit is the same code
    return hashlib.sha256(data).hexdigest()


def _module_file(root: Path, name: str) -> Path | None:
    base = root.joinpath(*name.split("."))
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _ignored(path: Path) -> bool:
    return path.name == "__pycache__" or path.name.startswith(".") or path.suffix in (".pyc", ".pyo") or path.name.endswith("~")


def _package_data(folder: Path) -> list[Path]:
    """A package's non-Python files, leaving out sub-packages (each counts only if reached)."""
    found = []
    for path in sorted(folder.iterdir()):
        if _ignored(path):
            continue
        if path.is_dir():
            if not (path / "__init__.py").is_file():
                found.extend(_package_data(path))
        elif path.suffix != ".py":
            found.append(path)
    return found


def _closure(module: str, root: Path) -> tuple[frozenset[str], frozenset[str]]:
    return _closure_cached(module, root.resolve())


@functools.lru_cache(maxsize=None)
def _closure_cached(module: str, root: Path) -> tuple[frozenset[str], frozenset[str]]:
    """(``anonymizer`` modules ``module`` runs, third-party modules they import)."""
    seen: set[str] = set()
    external: set[str] = set()
    todo = [module]
    while todo:
        parts = todo.pop().split(".")
        # Importing a.b.c runs a/__init__.py and a/b/__init__.py first.
        for depth in range(1, len(parts) + 1):
            name = ".".join(parts[:depth])
            if name in seen:
                continue
            path = _module_file(root, name)
            if path is None:
                continue
            seen.add(name)
            internal, outside = _imports(root, name, path)
            todo.extend(internal)
            external |= outside
    return frozenset(seen), frozenset(external)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(root: Path, name: str, path: Path) -> tuple[set[str], set[str]]:
    """Modules one file imports: (``anonymizer`` modules, third-party modules), stdlib left out."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    imported, named = _parse_imports(package, path.read_bytes(), str(path))
    internal = {m for m in imported if m.split(".")[0] == TOP_PACKAGE}
    # ``from anonymizer.fit import stage`` imports the module anonymizer.fit.stage.
    internal.update(m for m in named if m.split(".")[0] == TOP_PACKAGE and _module_file(root, m))
    outside = {m for m in imported if m and m.split(".")[0] not in (TOP_PACKAGE, *sys.stdlib_module_names)}
    return internal, outside


@functools.lru_cache(maxsize=None)
def _parse_imports(package: str, source: bytes, filename: str) -> tuple[frozenset[str], frozenset[str]]:
    """(modules imported, names that may be modules: ``from X import a`` and module-naming strings).

    Cached on the source itself, so an edited file is parsed again and an unchanged one once.
    """
    imported: set[str] = set()
    named: set[str] = set()
    nodes: list[ast.AST] = [ast.parse(source, filename=filename)]
    while nodes:
        node = nodes.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            nodes.extend(node.orelse)
            continue
        nodes.extend(ast.iter_child_nodes(node))
        if isinstance(node, ast.Import):
            imported.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                source_module = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                source_module = node.module or ""
            imported.add(source_module)
            named.update(f"{source_module}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _NAMED_MODULE.match(node.value):
            imported.add(node.value.partition(":")[0])
    return frozenset(imported), frozenset(named)
