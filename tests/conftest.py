"""Test hygiene: every cache the library writes goes to a temporary folder, and no test may
reach the network. anny's own build cache ($ANNY_CACHE_DIR) is kept: building it takes a
minute and ~800 MB, like a model download, and it holds no data of ours."""

from __future__ import annotations

import socket

import pytest


@pytest.fixture(autouse=True)
def _isolated_caches(tmp_path_factory, monkeypatch):
    cache = tmp_path_factory.mktemp("cache")
    monkeypatch.setenv("ANONYMIZER_CACHE_DIR", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("ANONYMIZER_SECRET", raising=False)


@pytest.fixture(autouse=True)
def _no_network(monkeypatch):
    real_connect = socket.socket.connect

    def guarded(self, address):
        host = address[0] if isinstance(address, tuple) else address
        if isinstance(host, str) and not (host.startswith("127.") or host in ("localhost", "::1")) and self.family != socket.AF_UNIX:
            raise RuntimeError(f"tests may not reach the network ({address!r})")
        return real_connect(self, address)

    monkeypatch.setattr(socket.socket, "connect", guarded)


@pytest.fixture(autouse=True)
def _restored_logging():
    """A CLI call in a test installs the console handler on the root logger (as a real run
    does); left there, it prints every later test's log records to stderr."""
    import logging

    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    ours = logging.getLogger("anonymizer").level
    yield
    for handler in list(root.handlers):
        if handler not in handlers:
            root.removeHandler(handler)
    root.setLevel(level)
    logging.getLogger("anonymizer").setLevel(ours)
