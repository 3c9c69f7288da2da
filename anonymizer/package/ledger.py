"""Writers that hash what they write, and the ledger their files are entered into.

Every shard writer of this package writes ``<name>.incomplete`` through a :class:`HashingFile`
(or hashes the file its library exported), seals it into place only when whole
(:mod:`anonymizer.core.sealing`), and enters
``(path, size, sha256)`` into a :class:`FileLedger` on close. A release manifest is the ledger
of its folder, checked against what is on disk.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path, PurePosixPath
from types import TracebackType
from typing import IO

from anonymizer.core.artifacts import FileEntry
from anonymizer.core.errors import VerificationError
from anonymizer.core.hashing import sha256_file
from anonymizer.core.sealing import discard, seal, staging_path


class HashingFile:
    """A binary file open for writing that counts and SHA-256-hashes every byte written."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._handle: IO[bytes] = open(self.path, "wb")
        self._digest = hashlib.sha256()
        self.size = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        self._handle.write(view)
        self._digest.update(view)
        self.size += view.nbytes
        return view.nbytes

    def tell(self) -> int:
        return self.size

    def flush(self) -> None:
        self._handle.flush()

    def fileno(self) -> int:
        return self._handle.fileno()

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return False

    def readable(self) -> bool:
        return False

    @property
    def closed(self) -> bool:
        return self._handle.closed

    def close(self) -> None:
        if not self._handle.closed:
            self._handle.flush()
            os.fsync(self._handle.fileno())
            self._handle.close()

    @property
    def sha256(self) -> str:
        return self._digest.hexdigest()


class FileLedger:
    """The files written under ``root``: POSIX path relative to it -> :class:`FileEntry`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self._entries: dict[str, FileEntry] = {}

    def add(self, path: str | Path, size: int, sha256: str) -> FileEntry:
        rel = Path(path).resolve().relative_to(self.root.resolve()).as_posix()
        entry = FileEntry(path=rel, size=size, sha256=sha256)
        self._entries[rel] = entry
        return entry

    def add_file(self, path: str | Path) -> FileEntry:
        """Enter a file some other code wrote, hashing it now."""
        path = Path(path)
        return self.add(path, path.stat().st_size, sha256_file(path))

    def entries(self) -> list[FileEntry]:
        """Every entry, in the order :func:`~anonymizer.core.artifacts.list_files` gives."""
        return [self._entries[k] for k in sorted(self._entries, key=lambda p: PurePosixPath(p).parts)]

    def check_against_disk(self, exclude: tuple[str, ...] = ()) -> None:
        """Raise :class:`VerificationError` unless the ledger and the folder's files agree.

        Sizes and names are compared, not digests: every writer hashed as it wrote.
        """
        problems = []
        on_disk = {
            p.relative_to(self.root).as_posix(): p.stat().st_size
            for p in self.root.rglob("*")
            if p.is_file()
        }
        for rel, size in sorted(on_disk.items()):
            if rel in exclude:
                continue
            entry = self._entries.get(rel)
            if entry is None:
                problems.append(f"{rel}: written but not entered in the ledger")
            elif entry.size != size:
                problems.append(f"{rel}: {size} bytes on disk, {entry.size} entered")
        problems.extend(f"{rel}: entered but missing" for rel in self._entries if rel not in on_disk)
        if problems:
            raise VerificationError(problems)


class SealedOutput:
    """Base of the shard writers: ``<name>.incomplete`` while writing, renamed when whole.

    Subclasses implement :meth:`_open` (returning nothing), :meth:`_finish` (complete the
    temporary file, return ``(size, sha256)``) and :meth:`_abort`. On a clean exit the file is
    renamed into place, :attr:`entry` is set and, with a ledger, entered into it; on an
    exception the partial file is removed.
    """

    def __init__(self, path: str | Path, ledger: FileLedger | None = None):
        self.path = Path(path)
        self.ledger = ledger
        self.tmp = staging_path(self.path)
        self.entry: FileEntry | None = None
        self.size = 0
        self.sha256 = ""

    def __enter__(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        discard(self.tmp)  # a killed writer's leftover
        self._open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is not None:
            try:
                self._abort()
            finally:
                discard(self.tmp)
            return
        try:
            self.size, self.sha256 = self._finish()
        except BaseException:
            discard(self.tmp)
            raise
        seal(self.tmp, self.path)
        if self.ledger is not None:
            self.entry = self.ledger.add(self.path, self.size, self.sha256)
        else:
            self.entry = FileEntry(path=self.path.name, size=self.size, sha256=self.sha256)

    def _open(self) -> None:
        raise NotImplementedError

    def _finish(self) -> tuple[int, str]:
        raise NotImplementedError

    def _abort(self) -> None:
        """Release whatever :meth:`_open` holds; the temporary file is then removed."""
