"""Where the repository's shipped folders are found: ``pipelines/``, ``release/``, ``schemas/``.

They live at the repository root, where people edit them. A wheel carries copies inside the
package (``anonymizer/_resources/<name>/``, put there by ``setup.py``'s ``build_py``), because an
installed package has no repository around it; a checkout or an editable install reads the
repository's own folders.
"""

from __future__ import annotations

from pathlib import Path

from anonymizer.package.errors import ReleaseError

RESOURCE_NAMES = ("pipelines", "release", "schemas")
_PACKAGE = Path(__file__).resolve().parents[1]
PACKAGED_DIR = _PACKAGE / "_resources"
CHECKOUT_DIR = _PACKAGE.parent


def resource_dir(name: str) -> Path:
    """The folder of a shipped resource: the wheel's copy when installed, else the checkout's."""
    if name not in RESOURCE_NAMES:
        raise ReleaseError(f"unknown resource folder {name!r}; known: {list(RESOURCE_NAMES)}")
    for root in (PACKAGED_DIR, CHECKOUT_DIR):
        if (root / name).is_dir():
            return root / name
    raise ReleaseError(f"neither the installed package nor a checkout holds {name}/", str(_PACKAGE))
