"""A child process that fits the reward model beside the agent, so the fit runs on another core.

The callback hands it the model, the labelled windows and the random generator; it fits and hands all three
back. The fit is the same code on the same inputs with the same torch thread count, so the result is the one
an inline fit would give, bit for bit. The child is a fresh interpreter that imports this module (never the
user's script, as multiprocessing's spawn would), and it exits when its parent closes the pipe or dies.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import queue
import subprocess
import sys
import threading
import traceback
import warnings
from typing import IO, Any

import numpy as np
import torch

from rp_callback.reward_net import RewardModel
from rp_callback.trainer import fit_reward_model

READY = b"ready"
_CHILD = "import sys; from rp_callback.fit_worker import main; main(sys.argv[1:])"
Job = tuple[
    RewardModel, dict[str, np.ndarray], np.ndarray, np.random.Generator, np.ndarray | None, list[str] | None
]
Result = tuple[RewardModel, dict[str, float], np.random.Generator]


class FitWorker:
    """One fit at a time in a child process; ``submit`` returns at once, ``result`` waits for the fit.

    The child needs a few seconds to import torch. Until it says it is ready (or while it fits for another
    caller), ``submit`` declines (returns False) and the caller fits inline, which gives the same result. If
    the child fails (it died, or the fit raised there), ``result`` warns and fits in this process on the
    same inputs, so a run never loses a fit or changes its numbers because of the worker.
    """

    _shared: FitWorker | None = None

    @classmethod
    def shared(cls) -> FitWorker:
        """The process's worker, started on first use and kept for later runs (its start costs seconds)."""
        if cls._shared is None or cls._shared._closed or cls._shared._proc.poll() is not None:
            cls._shared = cls()
        return cls._shared

    def __init__(self) -> None:
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _CHILD, str(torch.get_num_threads())],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        self._replies: queue.Queue[bytes | None] = queue.Queue()
        self._ready = threading.Event()
        self._job: bytes | None = None
        self._closed = False
        threading.Thread(target=self._read, name="reward-fit-reader", daemon=True).start()

    def _read(self) -> None:
        """Reader thread: the ready signal, then one reply per fit; None once the child is gone."""
        assert self._proc.stdout is not None
        try:
            if _receive(self._proc.stdout) == READY:
                self._ready.set()
            while True:
                self._replies.put(_receive(self._proc.stdout))
        except (EOFError, OSError, ValueError):
            self._replies.put(None)

    @property
    def ready(self) -> bool:
        """True once the child has started and is alive."""
        return self._ready.is_set() and not self._closed and self._proc.poll() is None

    def wait_ready(self, timeout: float) -> bool:
        """Waits up to ``timeout`` seconds for the child to start; returns ``ready``."""
        self._ready.wait(timeout)
        return self.ready

    def submit(
        self,
        model: RewardModel,
        batch: dict[str, np.ndarray],
        targets: np.ndarray,
        rng: np.random.Generator,
        held_out: np.ndarray | None = None,
        labellers: list[str] | None = None,
    ) -> bool:
        """Starts fitting a copy of ``model`` in the child (``fit_reward_model``'s arguments); False (nothing
        started) while it is not ready or still busy with another caller's fit."""
        if self._job is not None or not self.ready:
            return False
        self._job = job = pickle.dumps(
            (model, batch, targets, rng, held_out, labellers), protocol=pickle.HIGHEST_PROTOCOL
        )
        # A writer thread, so a job bigger than the pipe's buffer never holds up training.
        threading.Thread(target=self._write, args=(job,), name="reward-fit-writer", daemon=True).start()
        return True

    def _write(self, job: bytes) -> None:
        try:
            assert self._proc.stdin is not None
            _send(self._proc.stdin, job)
        except (OSError, ValueError):
            pass  # the child is gone: the reader reports it, and result() fits here

    def result(self) -> Result:
        """The fitted model, the fit's figures and the generator as the fit left it."""
        if self._job is None:
            raise RuntimeError("FitWorker.result() without a submitted fit")
        job, self._job = self._job, None
        reply = self._replies.get()
        if reply is not None:
            status, *payload = pickle.loads(reply)
            if status == "ok":
                model, figures, rng = payload
                return model, figures, rng
            why = payload[0]
        else:
            why = f"the fit process ended (exit code {self._proc.poll()})"
        warnings.warn(f"background fit failed, fitting in this process instead: {why}", stacklevel=2)
        self.close()
        return fit_job(pickle.loads(job))

    def close(self) -> None:
        """Closes the child's input; it exits on its own (nothing here waits for its interpreter to end)."""
        self._closed = True
        if self._proc.stdin is not None:
            with contextlib.suppress(OSError):
                self._proc.stdin.close()


def fit_job(job: Job) -> Result:
    """Fits a job's model in this process: the model (fitted in place), its figures and the generator."""
    model, batch, targets, rng, held_out, labellers = job
    figures = fit_reward_model(model, batch, targets, rng, held_out=held_out, labellers=labellers)
    return model, figures, rng


def _send(pipe: IO[bytes], data: bytes) -> None:
    pipe.write(len(data).to_bytes(8, "little"))
    pipe.write(data)
    pipe.flush()


def _receive(pipe: IO[bytes]) -> bytes:
    head = pipe.read(8)
    if len(head) < 8:
        raise EOFError("no reply")
    n = int.from_bytes(head, "little")
    data = pipe.read(n)
    if len(data) < n:
        raise EOFError("truncated reply")
    return data


def main(argv: list[str]) -> None:
    torch.set_num_threads(int(argv[0]) if argv else 1)
    inp, out = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # anything printed goes to stderr: stdout carries replies only
    _send(out, READY)
    while True:
        try:
            job = pickle.loads(_receive(inp))
        except EOFError:
            return
        reply: tuple[Any, ...]
        try:
            reply = ("ok", *fit_job(job))
        except Exception:
            reply = ("error", traceback.format_exc())
        _send(out, pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
