"""``make demo``: four-rooms PPO learning from window scores; with ``--scorer human``, people score in the browser.

    python -m experiments.demo                          # trainer + labelling page at http://127.0.0.1:8000
    python -m experiments.demo --scorer discrete        # headless: a simulated scorer labels in-process

Human mode starts two processes over one queue file, ``runs/<name>/feedback.sqlite``: the web server
(``python -m webui``) and the trainer (``python -m experiments.four_rooms --scorer human``). Ctrl-C (or SIGTERM)
stops both, says what the run directory keeps and exits 0; run again to continue the same run, or pass
``--fresh`` to start over.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

from labeller.people import SCORERS as PEOPLE

SCORERS = ("human", *PEOPLE)  # PEOPLE: the simulated scorers, "panel" (three people) among them
RENDERERS = "experiments.renderers:register"


@dataclass(frozen=True)
class DemoArgs:
    scorer: str = "human"  # "human": the labelling page; else a simulated scorer, headless
    steps: int = 0  # environment transitions; 0: 2M with people (about 15 minutes), 300K headless
    budget: int = 100  # label budget
    seed: int = 0
    port: int = 8000  # labelling page port (human mode)
    host: str = "127.0.0.1"  # labelling page address; anything but loopback needs WEBUI_TOKEN
    name: str = "demo"  # run directory under --runs
    runs: str = "runs"
    fresh: bool = False  # delete runs/<name> first


def parse_args(argv: list[str] | None = None) -> DemoArgs:
    """The command line as ``DemoArgs``."""
    p = argparse.ArgumentParser(
        prog="python -m experiments.demo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scorer", choices=SCORERS, default=DemoArgs.scorer)
    for name in ("steps", "budget", "seed", "port"):
        p.add_argument(f"--{name}", type=int, default=getattr(DemoArgs, name))
    for name in ("host", "name", "runs"):
        p.add_argument(f"--{name}", default=getattr(DemoArgs, name))
    p.add_argument("--fresh", action="store_true", help="delete the run directory first")
    return DemoArgs(**vars(p.parse_args(argv)))


def trainer_command(a: DemoArgs) -> list[str]:
    """The trainer process: writes ``runs/<name>/`` (queue, reward model, metrics)."""
    steps = a.steps or (2_000_000 if a.scorer == "human" else 300_000)
    return [
        sys.executable, "-m", "experiments.four_rooms", "--scorer", a.scorer, "--name", a.name,
        "--runs", a.runs, "--steps", str(steps), "--budget", str(a.budget), "--seed", str(a.seed),
        "--resume",  # a rerun continues the same run: its agent, labels and reward model
    ]  # fmt: skip


def web_command(a: DemoArgs, db: Path) -> list[str]:
    """The web server process over the trainer's queue file."""
    return [
        sys.executable, "-m", "webui", "--db", str(db), "--host", a.host, "--port", str(a.port),
        "--renderer", RENDERERS,  # the study envs' renderers, registered the way a user's are
    ]  # fmt: skip


def _raise_interrupt(_signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextmanager
def _own_ctrl_c() -> Iterator[None]:
    """While the demo runs, the terminal's Ctrl-C reaches this process alone: a ``make`` above it would
    otherwise get it too and report the demo as failed ("make: *** [demo] Interrupt"). The demo takes a
    process group of its own as the terminal's foreground, as a shell does for a job, and gives it back."""
    try:
        tty = sys.stdin.fileno()
        before = os.tcgetpgrp(tty)
    except (OSError, ValueError):  # no terminal: nothing to share
        yield
        return
    if before != os.getpgrp() or os.getpid() == os.getsid(0):  # in the background, or leads its session
        yield
        return
    ttou = signal.signal(signal.SIGTTOU, signal.SIG_IGN)  # a background group may then take the terminal
    # Ctrl-Z would stop the demo alone (make would wait on it, the shell on make) and neither child, which
    # run in sessions of their own: it is ignored.
    tstp = signal.signal(signal.SIGTSTP, signal.SIG_IGN)
    with suppress(OSError):  # where the system refuses, Ctrl-C reaches make too, as before
        os.setpgid(0, 0)
        os.tcsetpgrp(tty, os.getpgrp())
    try:
        yield
    finally:
        with suppress(OSError):  # the group it came from has gone
            os.tcsetpgrp(tty, before)
        signal.signal(signal.SIGTTOU, ttou)
        signal.signal(signal.SIGTSTP, tstp)


def _kept(run_dir: Path) -> str:
    """What the run directory keeps, in a line."""
    db = run_dir / "feedback.sqlite"
    if not db.exists():
        return f"nothing was saved yet in {run_dir}/"
    from rp_callback.queue import FeedbackQueue

    queue = FeedbackQueue(db, create=False)
    labels = queue.counts()["labels"]
    queue.dispose()
    parts = [f"{labels} labels in {db}"]
    if (run_dir / "rp.pt").exists():
        parts.append(f"the reward model {run_dir / 'rp.pt'}")
    if any(run_dir.glob("agent-*")):
        parts.append("the agent's latest checkpoint")
    return (
        "kept: "
        + ", ".join(parts)
        + "; run the demo again to continue this run, or with --fresh to start over"
    )


def _start(cmd: list[str]) -> subprocess.Popen[bytes]:
    # A session of its own: Ctrl-C reaches only this process, which then stops the children in order.
    return subprocess.Popen(cmd, start_new_session=True)


def _stop(proc: subprocess.Popen[bytes] | None, grace: float = 15.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _wait_for_page(url: str, web: subprocess.Popen[bytes], timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and web.poll() is None:
        try:
            with urllib.request.urlopen(url + "api/stats", timeout=2) as res:
                if res.status == 200:
                    return True
        except OSError:
            time.sleep(0.2)
    return False


def main(a: DemoArgs) -> int:
    """Runs the demo until training ends or it is interrupted; returns the exit status."""
    run_dir = Path(a.runs) / a.name
    if a.fresh and run_dir.exists():
        shutil.rmtree(run_dir)
    db = run_dir / "feedback.sqlite"
    for sig in (signal.SIGINT, signal.SIGTERM):  # SIGINT too: a shell may start us with it ignored
        signal.signal(sig, _raise_interrupt)
    with _own_ctrl_c():
        return _run(a, run_dir, db)


def _run(a: DemoArgs, run_dir: Path, db: Path) -> int:
    web = trainer = None
    interrupted = False
    try:
        if a.scorer == "human":
            web = _start(web_command(a, db))
            url = f"http://{a.host}:{a.port}/"
            if not _wait_for_page(url, web):
                print(
                    f"the labelling page did not start (see above; is port {a.port} in use? try PORT=8001)",
                    file=sys.stderr,
                )
                return 1
            print(
                f"\nScore windows at {url}  (the trainer queues them as it learns; Ctrl-C stops both)\n",
                flush=True,
            )
        trainer = _start(trainer_command(a))
        rc = trainer.wait()
        print(f"training finished (exit {rc}); the run is in {run_dir}/", flush=True)
        if web is not None and rc == 0:
            print("the page stays up so the last windows can still be seen; Ctrl-C stops it", flush=True)
            web.wait()
        return rc
    except KeyboardInterrupt:
        interrupted = True
        print("\nstopping the trainer and the page ...", flush=True)
        return 0  # stopping the demo is how it is used, not a failure
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not leave a child running
        _stop(trainer)
        _stop(web)
        if interrupted:
            print(f"stopped; {_kept(run_dir)}", flush=True)


if __name__ == "__main__":
    sys.exit(main(parse_args()))
