"""``python -m webui --workers N``: N uvicorn processes, each accepting on a listening socket of its own.

uvicorn's own ``--workers`` binds one socket in the parent and lets every worker accept from it. The kernel
then hands a burst of new connections to whichever worker wakes first, and asyncio accepts every connection
waiting, so 16 labellers opening the page at once were all served by one worker while the other idled (each
keeps its connection). Here each worker binds its own socket to the same address with ``SO_REUSEPORT``, and
the kernel spreads new connections over the workers by a hash of each connection's addresses (Linux; where
the option is missing, uvicorn's shared socket is used as before).

The parent keeps the address bound (not listening, so it is never handed a connection) for as long as it
runs, so a program that did not set ``SO_REUSEPORT`` cannot take the port; a second ``--workers`` server of
the same user could (the option lets it join), so the parent also holds a lock file named by the port
(``claim``) and a second one fails at once. It starts the workers, starts a worker again if one dies
(stopping everything if one cannot start at all), and stops them on SIGINT or SIGTERM.
"""

from __future__ import annotations

import errno
import logging
import multiprocessing
import os
import signal
import socket
import sys
import tempfile
import time
from multiprocessing.process import BaseProcess
from typing import Any

try:
    import fcntl
except ImportError:  # not on Windows, where ``supported`` is False and uvicorn's workers run instead
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger("webui")
APP = "webui.__main__:worker_app"
STARTUP_FAILURE = 3  # uvicorn's exit status when a server cannot start (the app, or the socket)
STOP_SECONDS = 30.0  # how long each worker has to finish its requests after SIGTERM


def supported() -> bool:
    """Whether workers can each listen on the same address (``SO_REUSEPORT``, Linux)."""
    return sys.platform.startswith("linux") and hasattr(socket, "SO_REUSEPORT")


def bind(host: str, port: int) -> socket.socket:
    """A TCP socket bound to (host, port) with ``SO_REUSEPORT``, not yet listening.

    Raises:
        OSError: the address is taken by a program that did not set ``SO_REUSEPORT``, or cannot be bound.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP named, as uvicorn does: asyncio turns Nagle's algorithm off (TCP_NODELAY) only on
    # connections of a socket that says so, and with it on, a response sent in two writes (headers, then
    # the GIF) waited some 40 ms for the client's delayed acknowledgement
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


def claim(port: int) -> int:
    """Takes the lock that says this user's ``--workers`` server serves ``port`` (any address); returns its
    file descriptor, held until closed or the process ends.

    Raises:
        OSError: (``EADDRINUSE``) another ``python -m webui --workers`` of this user serves the port.
    """
    path = os.path.join(tempfile.gettempdir(), f"trajectory-feedback-webui-{os.getuid()}-{port}.lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise OSError(
            errno.EADDRINUSE,
            f"another `python -m webui --workers` already serves port {port}; stop it or pass another --port",
        ) from None
    return fd


def _worker(host: str, port: int, options: dict[str, Any]) -> None:
    """One worker process: its own listening socket, and uvicorn serving the app on it."""
    import uvicorn

    sock = bind(host, port)
    config = uvicorn.Config(APP, factory=True, host=host, port=port, **options)
    uvicorn.Server(config).run(sockets=[sock])


class Workers:
    """Runs ``n`` worker processes on (host, port) until SIGINT or SIGTERM (``run``).

    Args:
        n: how many processes.
        host, port: the address every worker listens on.
        options: further ``uvicorn.Config`` arguments (log level, access log).
    """

    def __init__(self, n: int, host: str, port: int, options: dict[str, Any]) -> None:
        self.n, self.host, self.port, self.options = n, host, port, options
        self._context = multiprocessing.get_context("spawn")  # a fresh interpreter, as uvicorn's workers
        self._stopping = False
        self.processes: list[BaseProcess] = []

    def _start(self) -> BaseProcess:
        process = self._context.Process(
            target=_worker, args=(self.host, self.port, self.options), name="webui-worker"
        )
        process.start()
        return process

    def _stop(self, *_args: Any) -> None:
        self._stopping = True

    def run(self) -> int:
        """Serves until stopped; 0, or 1 when a worker could not start (its error is in the log)."""
        reserved = bind(self.host, self.port)  # fails here, once, when the port is taken
        self.port = int(reserved.getsockname()[1])  # port 0: the one the system chose, for every worker
        try:
            claimed = claim(self.port)
        except OSError:
            reserved.close()
            raise
        previous = {s: signal.signal(s, self._stop) for s in (signal.SIGINT, signal.SIGTERM)}
        status = 0
        try:
            self.processes = [self._start() for _ in range(self.n)]
            while not self._stopping:
                time.sleep(0.2)
                for i, process in enumerate(self.processes):
                    if process.is_alive() or self._stopping:
                        continue
                    if process.exitcode == STARTUP_FAILURE:
                        log.error("a web worker could not start; stopping the server")
                        self._stopping, status = True, 1
                        break
                    log.warning("web worker %s ended (exit status %s); starting another", process.pid,
                                process.exitcode)  # fmt: skip
                    self.processes[i] = self._start()
        finally:
            for process in self.processes:
                if process.is_alive():
                    process.terminate()  # SIGTERM: uvicorn finishes the requests in flight
            deadline = time.monotonic() + STOP_SECONDS
            for process in self.processes:
                process.join(max(0.0, deadline - time.monotonic()))
                if process.is_alive():
                    process.kill()
                    process.join()
            for s, handler in previous.items():
                signal.signal(s, handler)
            reserved.close()
            os.close(claimed)
        return status
