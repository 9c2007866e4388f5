"""The lock the app's writes to the queue take: one writer at a time in the process and, on a SQLite file,
across every process that serves it."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from types import TracebackType

try:
    import fcntl
except ImportError:  # not on Windows: there, the processes queue in SQLite's busy handler
    fcntl = None  # type: ignore[assignment]

LOCK_SUFFIX = ".writers.lock"  # beside the queue file, as SQLite's own -wal and -shm files are


class WriteLock:
    """Queues the app's writes to the queue: a thread lock in the process and, for a SQLite file, an exclusive
    ``flock`` on a lock file beside it, shared by every web worker that serves the file.

    SQLite admits one writer. A writer that finds the file locked by another process waits in SQLite's busy
    handler, which sleeps 1, 2, 5, 10, 15, 20, 25 ... up to 100 ms between tries, so with several web workers a
    lease queued behind another worker's label commits slept tens of milliseconds past the moment the lock was
    free. Waiting on the file lock, the kernel wakes the next writer as the lock is released. Processes that do
    not take it (a trainer) are still serialised by SQLite itself, as before.

    Args:
        sqlite_file: the queue's SQLite file; None for a database server (its rows are locked one by one,
            so only the thread lock is taken).
    """

    def __init__(self, sqlite_file: Path | None = None) -> None:
        self._thread = threading.Lock()
        self.path = None if sqlite_file is None or fcntl is None else Path(f"{sqlite_file}{LOCK_SUFFIX}")
        self._fd: int | None = None

    def _file(self) -> int:
        if self._fd is None:  # opened on first use: the command's own process builds an app it never serves
            assert self.path is not None
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        return self._fd

    def __enter__(self) -> WriteLock:
        self._thread.acquire()
        if self.path is not None:
            try:
                fcntl.flock(self._file(), fcntl.LOCK_EX)  # releases the GIL while it waits
            except BaseException:
                self._thread.release()
                raise
        return self

    def __exit__(
        self, _type: type[BaseException] | None, _value: BaseException | None, _tb: TracebackType | None
    ) -> None:
        try:
            if self.path is not None and self._fd is not None:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            self._thread.release()

    def close(self) -> None:
        """Closes the lock file (the lock is not held after ``__exit__``)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
