"""Crash and load checks: kill the trainer and the web server with SIGKILL, load the page with 16 labellers.

    python -m benchmarks.reliability                   # all three, the figures docs/operations.md quotes (~4 min)
    python -m benchmarks.reliability --kills 4 --load-seconds 10    # shorter

1. **Trainer kills** (``kill_trainer``): four-rooms PPO in human mode (``experiments.four_rooms --resume``)
   while a labeller in this process scores every pending window straight into the queue. The trainer is
   killed with SIGKILL at random moments, and at each crash point of ``rp_callback.faults`` (inside the
   enqueue transaction, mid-fit, between a checkpoint's temp file and its rename), then resumed. After each
   kill: the stored labels equal the labels submitted, no window has two, the database passes
   ``PRAGMA integrity_check``, every window queued before is still there, and the reward model and agent
   checkpoints load. A last resumed run to its end
   must report every submitted label used.
2. **Server kills** (``kill_server``): ``python -m webui`` is killed with SIGKILL in the middle of a burst of
   POSTed labels, then restarted; every request that got no answer is retried (a retry of a stored label
   answers 200 ``repeated``). Every acknowledged label must be stored exactly once, and nothing else.
3. **Load** (``load``): 16 labellers for ``--load-seconds`` (next window -> GIF -> score or skip, a short
   pause between) while a trainer enqueues windows and writes figures into the same file: no lost or
   duplicated labels, no 5xx, no "database is locked" reaching a labeller, latency p50/p99 per request.

Each runs on a SQLite file, or with ``--db URL`` on a PostgreSQL database (an empty one, or one these checks
wrote before: each check writes runs of its own names). Writes ``benchmarks/results/reliability.json``.
``tests/test_reliability.py`` runs the same functions on both databases.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import closing
from functools import lru_cache
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import create_engine, text
from sqlalchemy.engine import Engine

from benchmarks.web_bench import save, start_server, summary
from experiments.envs import random_walk_windows
from labeller.scorer import SimulatedScorer
from rp_callback.checkpoint import latest_checkpoint
from rp_callback.db import is_url
from rp_callback.faults import ENV_VAR
from rp_callback.queue import AlreadyLabelledError, FeedbackQueue

RESULTS = Path(__file__).parent / "results" / "reliability.json"
CRASH_POINTS = ("enqueue", "fit", "rp_save", "agent_save")
Db = str | Path  # a SQLite file or a database URL


@lru_cache(maxsize=8)
def _server(url: str) -> Engine:
    return create_engine(url, pool_pre_ping=True)


def _rows(db: Db, sql: str, run: str | None = None) -> list[tuple[Any, ...]]:
    """The rows of a read-only query, from outside the processes under test (``:run``: a run's name)."""
    params = {"run": run}
    if is_url(db):
        with _server(str(db)).connect() as conn:
            return [tuple(r) for r in conn.execute(text(sql), params)]
    with closing(sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=15)) as con:
        return con.execute(sql.replace(":run", "?"), (run,) * sql.count(":run")).fetchall()


def _intact(db: Db) -> None:
    """A SQLite file passes its integrity check (a server keeps its own)."""
    if not is_url(db):
        assert _rows(db, "PRAGMA integrity_check")[0][0] == "ok", f"{db}: database integrity check failed"


def _db_exists(db: Db) -> bool:
    return is_url(db) or Path(db).exists()


def _labels(db: Db, run: str) -> dict[int, float]:
    """window id -> score of every stored label of run ``run``."""
    return dict(
        _rows(
            db,
            "SELECT l.window_id, l.score FROM labels l JOIN runs r ON r.id = l.run_id WHERE r.name = :run",
            run,
        )
    )


# --- 1. the trainer ----------------------------------------------------------------------------------------
def trainer_command(run_dir: Path, steps: int, db: Db | None = None) -> list[str]:
    """A small four-rooms run in human mode that resumes ``run_dir`` (checkpoints every 1,024 transitions);
    its queue is ``db`` (default ``run_dir/feedback.sqlite``), its run named after ``run_dir``."""
    return [
        sys.executable, "-m", "experiments.four_rooms",
        "--scorer", "human", "--resume", "--no-progress-bar",
        "--runs", str(run_dir.parent), "--name", run_dir.name,
        "--steps", str(steps), "--budget", "100000", "--n-steps", "64", "--n-epochs", "1",
        "--eval-every", "0", "--eval-episodes", "2", "--checkpoint-every", "1024",
        "--db", str(db or run_dir / "feedback.sqlite"),
    ]  # fmt: skip


class Labeller(threading.Thread):
    """Scores every pending window of the queue with the discrete simulated scorer, as a person would."""

    def __init__(self, db: Db, run: str) -> None:
        super().__init__(daemon=True)
        self.db, self.run_name = db, run
        self.submitted: dict[int, float] = {}  # window id -> score, for every label the queue acknowledged
        self.conflicts = 0  # attempts on a window already labelled (must stay 0: labelled is never pending)
        self.errors: list[str] = []
        self.halt = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        scorer = SimulatedScorer("discrete", -10, 10)
        queue: FeedbackQueue | None = None
        while not self.halt.is_set():
            try:
                if queue is None:
                    if not _db_exists(self.db):
                        time.sleep(0.1)
                        continue
                    queue = FeedbackQueue(self.db, create=False)
                run = queue.run(self.run_name)
                if run is None:
                    time.sleep(0.1)
                    continue
                for wid, window in queue.pending(run_id=run.id, limit=20):
                    score = scorer.score(window)
                    with self.lock:
                        try:
                            queue.label(wid, score, "kill-test")
                            self.submitted[wid] = float(score)  # type: ignore[arg-type]
                        except AlreadyLabelledError:
                            self.conflicts += 1
            except Exception as e:  # noqa: BLE001 - a table not created yet, a locked file: try again
                self.errors.append(repr(e))
            time.sleep(0.05)


def check_run_dir(run_dir: Path, submitted: dict[int, float], db: Db | None = None) -> dict[str, Any]:
    """The invariants after a kill (on SQLite, the file's integrity check first); raises AssertionError with
    what broke."""
    db, run = db or run_dir / "feedback.sqlite", run_dir.name
    _intact(db)
    stored = _labels(db, run)
    per_window = _rows(db, "SELECT max(c) FROM (SELECT count(*) AS c FROM labels GROUP BY window_id) AS n")
    mine = "FROM windows w JOIN runs r ON r.id = w.run_id WHERE r.name = :run"
    statuses = {s for (s,) in _rows(db, f"SELECT DISTINCT w.status {mine}", run)}
    windows = {i for (i,) in _rows(db, f"SELECT w.id {mine}", run)}
    assert stored == submitted, f"{len(stored)} labels stored, {len(submitted)} submitted"
    assert (per_window[0][0] or 0) <= 1, "a window has two labels"
    assert statuses <= {"pending", "leased", "labelled", "skipped", "expired"}, statuses
    loaded = {"rp": False, "agent": False}
    if (run_dir / "rp.pt").exists():
        from rp_callback import RewardModel

        RewardModel.load(run_dir / "rp.pt")
        loaded["rp"] = True
    ckpt = latest_checkpoint(run_dir)
    if ckpt is not None:
        from stable_baselines3 import PPO

        PPO.load(ckpt / "model.zip", device="cpu")
        loaded["agent"] = True
    assert set(stored) <= windows, "a label points at a window that is gone"
    return {"labels": len(stored), "windows": len(windows), "window_ids": windows, **loaded}


def _progress(db: Db, run: str) -> int:
    """Rows the trainer of run ``run`` has written (windows + figures): grows while it runs."""
    try:
        return int(
            _rows(
                db,
                "SELECT (SELECT count(*) FROM windows w JOIN runs r ON r.id = w.run_id WHERE r.name = :run) + "
                "(SELECT count(*) FROM metrics m JOIN runs r ON r.id = m.run_id WHERE r.name = :run)",
                run,
            )[0][0]
        )
    except Exception:  # noqa: BLE001 - no file or no tables yet
        return 0


def kill_trainer(
    run_dir: Path,
    random_kills: int = 10,
    seed: int = 0,
    db: Db | None = None,
    crash_points: tuple[str, ...] = CRASH_POINTS,
) -> dict[str, Any]:
    """SIGKILLs the trainer ``random_kills`` times at random moments and once at each of ``crash_points``."""
    unknown = set(crash_points) - set(CRASH_POINTS)
    if unknown:
        raise ValueError(f"unknown crash point(s) {sorted(unknown)}; the trainer has {CRASH_POINTS}")
    rng = random.Random(seed)
    db = db or run_dir / "feedback.sqlite"
    labeller = Labeller(db, run_dir.name)
    labeller.start()
    plan: list[str | None] = [None] * random_kills + [f"{p}:{rng.randint(1, 2)}" for p in crash_points]
    rng.shuffle(plan)
    kills: list[dict[str, Any]] = []
    known: set[int] = set()
    try:
        for crash_at in plan:
            env = {k: v for k, v in os.environ.items() if k != ENV_VAR}
            if crash_at:
                env[ENV_VAR] = crash_at
            before = _progress(db, run_dir.name)
            t0 = time.monotonic()
            proc = subprocess.Popen(
                trainer_command(run_dir, 10_000_000, db),
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
            )
            if crash_at is None:  # let it get going, then kill it at a random moment
                while (
                    _progress(db, run_dir.name) <= before
                    and proc.poll() is None
                    and time.monotonic() - t0 < 120
                ):
                    time.sleep(0.05)
                time.sleep(rng.uniform(0.0, 2.0))
                proc.send_signal(signal.SIGKILL)
            try:
                _, err = proc.communicate(timeout=180)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate()
                raise AssertionError(f"the trainer never reached crash point {crash_at}") from None
            assert proc.returncode == -signal.SIGKILL, (
                f"trainer exited {proc.returncode}: {err.decode()[-2000:]}"
            )
            with labeller.lock:  # no label in flight while the invariants are read
                state = check_run_dir(run_dir, dict(labeller.submitted), db)
            # Nothing queued before is ever lost: pending windows stay pending (or get labelled) across kills.
            assert state["window_ids"] >= known, f"{len(known - state['window_ids'])} queued windows vanished"
            known = state.pop("window_ids")
            kills.append(
                {"crash_point": crash_at or "random", "seconds": round(time.monotonic() - t0, 2), **state}
            )
        # A last resumed run to a short end: it must read back every label submitted so far.
        labeller.halt.set()
        labeller.join(10)
        ckpt = latest_checkpoint(run_dir)
        done_steps = json.loads((run_dir / "agent.json").read_text())["num_timesteps"] if ckpt else 0
        final = subprocess.run(
            trainer_command(run_dir, done_steps + 1024, db), capture_output=True, timeout=300
        )
        assert final.returncode == 0, final.stderr.decode()[-2000:]
        summary_ = json.loads((run_dir / "summary.json").read_text())
        state = check_run_dir(run_dir, dict(labeller.submitted), db)
        assert state.pop("window_ids") >= known
    finally:
        labeller.halt.set()
    assert summary_["labels_used"] == len(labeller.submitted), (
        summary_["labels_used"],
        len(labeller.submitted),
    )
    assert labeller.conflicts == 0, f"{labeller.conflicts} labelled windows were offered again"
    return {
        "kills": len(kills),
        "crash_points": sorted({k["crash_point"] for k in kills}),
        "labels_submitted": len(labeller.submitted),
        "labels_lost": len(labeller.submitted) - state["labels"],
        "labels_used_after_resume": summary_["labels_used"],
        "labelled_windows_offered_again": labeller.conflicts,
        "checkpoints_loaded": sum(k["rp"] + k["agent"] for k in kills),
        "final_checkpoints_loaded": bool(state["rp"] and state["agent"]),
        "per_kill": kills,
    }


# --- 2. the web server -------------------------------------------------------------------------------------
def _seed_queue(db: Db, n: int, seed: int = 0) -> list[int]:
    queue = FeedbackQueue(db)
    run = queue.create_run("reliability", env_id="FourRooms-v0", label_budget=n)
    return queue.enqueue(run, random_walk_windows(n, seed=seed), list(np.linspace(1, 0, n)))


def kill_server(db: Db, kills: int = 5, per_burst: int = 40, seed: int = 0) -> dict[str, Any]:
    """SIGKILLs ``python -m webui`` mid-burst ``kills`` times; every unanswered label is retried."""
    rng = random.Random(seed)
    ids = _seed_queue(db, kills * per_burst)
    acked: dict[int, int] = {}
    unanswered_total, repeated_total, statuses = 0, 0, set()
    for k in range(kills):
        burst = ids[k * per_burst : (k + 1) * per_burst]
        server, url = start_server(db)
        results: dict[int, int | None] = {}

        def post(wid: int, url: str = url, results: dict[int, int | None] = results) -> None:
            try:
                r = httpx.post(
                    f"{url}/api/windows/{wid}/label",
                    json={"score": 1 + wid % 10, "labeller": "burst"},
                    timeout=10,
                )
                results[wid] = r.status_code
            except httpx.TransportError:
                results[wid] = None  # no answer: the client does not know, and must retry

        threads = [threading.Thread(target=post, args=(w,)) for w in burst]
        for t in threads:
            t.start()
            time.sleep(0.002)
        time.sleep(rng.uniform(0.0, 0.05))
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        for t in threads:
            t.join(15)
        statuses |= {s for s in results.values() if s is not None}
        acked.update({w: 1 + w % 10 for w, s in results.items() if s in (200, 201)})
        _intact(db)
        stored = _labels(db, "reliability")
        assert all(stored.get(w) == s for w, s in acked.items()), "an acknowledged label is missing"
        retry = [w for w, s in results.items() if s is None]
        unanswered_total += len(retry)
        server, url = start_server(db)
        try:
            for w in retry:
                r = httpx.post(
                    f"{url}/api/windows/{w}/label",
                    json={"score": 1 + w % 10, "labeller": "burst"},
                    timeout=10,
                )
                assert r.status_code in (200, 201), r.text
                repeated_total += bool(r.json().get("repeated"))
                acked[w] = 1 + w % 10
        finally:
            server.terminate()
            server.wait(15)
    stored = _labels(db, "reliability")
    dup = _rows(db, "SELECT count(*) FROM labels GROUP BY window_id HAVING count(*) > 1")
    assert stored == acked, f"stored {len(stored)} labels, acknowledged {len(acked)}"
    assert not dup and not any(s >= 500 for s in statuses), statuses
    return {
        "kills": kills,
        "labels_posted": kills * per_burst,
        "unanswered_then_retried": unanswered_total,
        "retries_already_stored": repeated_total,
        "labels_stored": len(stored),
        "labels_lost": len(acked) - len(stored),
        "statuses": sorted(statuses),
    }


# --- 3. load -----------------------------------------------------------------------------------------------
async def _send(
    http: httpx.AsyncClient, method: str, path: str, resent: list[int], **kw: Any
) -> httpx.Response:
    """One request, sent again once if its kept-alive connection was closed under it (the server drops an idle
    one just as the client reuses it; a browser resends too). Every call here is safe to repeat: a lease comes
    back to its labeller, a label or skip given twice is stored once."""
    try:
        return await http.request(method, path, **kw)
    except (httpx.ReadError, httpx.RemoteProtocolError, httpx.WriteError):
        resent[0] += 1
        return await http.request(method, path, **kw)


async def _client(
    http: httpx.AsyncClient,
    name: str,
    stop_at: float,
    rng: random.Random,
    log: Callable[[str, float, httpx.Response], None],
    resent: list[int],
) -> list[int]:
    mine: list[int] = []
    while time.monotonic() < stop_at:
        await asyncio.sleep(rng.uniform(0.2, 0.8))  # still several times faster than a person
        t0 = time.perf_counter()
        res = await _send(http, "POST", "/api/next", resent, json={"labeller": name})
        log("next", t0, res)
        window = res.json().get("window") if res.status_code == 200 else None
        if window is None:
            continue
        t0 = time.perf_counter()
        log("gif", t0, await _send(http, "GET", window["gif_url"], resent))
        t0 = time.perf_counter()
        if rng.random() < 0.1:
            skip = f"/api/windows/{window['id']}/skip"
            log("skip", t0, await _send(http, "POST", skip, resent, json={"labeller": name}))
            continue
        res = await _send(
            http,
            "POST",
            f"/api/windows/{window['id']}/label",
            resent,
            json={"score": rng.randint(1, 10), "labeller": name},
        )
        log("label", t0, res)
        if res.status_code in (200, 201):
            mine.append(window["id"])
    return mine


def load(
    work: Path, seconds: float = 60.0, clients: int = 16, seed: int = 0, db: Db | None = None
) -> dict[str, Any]:
    """``clients`` labellers for ``seconds`` against a real server while a real trainer writes the same queue
    (``db``, default a file in ``work``)."""
    run_dir = work / "load-trainer"
    trainer_db = db or run_dir / "feedback.sqlite"
    trainer = subprocess.Popen(
        trainer_command(run_dir, 10_000_000, trainer_db), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 120
    while _progress(trainer_db, run_dir.name) < 20 and time.monotonic() < deadline:  # windows, figures
        time.sleep(0.2)
    server, url = start_server(trainer_db)
    lat: dict[str, list[float]] = {}
    codes: dict[str, int] = {}
    locked = 0
    resent = [0]  # requests sent again after their connection was closed under them

    def log(kind: str, t0: float, res: httpx.Response) -> None:
        nonlocal locked
        lat.setdefault(kind, []).append(1000 * (time.perf_counter() - t0))
        codes[str(res.status_code)] = codes.get(str(res.status_code), 0) + 1
        locked += (
            "locked" in res.text.lower()
            if res.headers.get("content-type", "").startswith("application/json")
            else 0
        )

    async def run_all() -> list[list[int]]:
        limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
        async with httpx.AsyncClient(base_url=url, limits=limits, timeout=30) as http:
            stop_at = time.monotonic() + seconds
            return await asyncio.gather(
                *(
                    _client(http, f"load-{i}", stop_at, random.Random(seed * 100 + i), log, resent)
                    for i in range(clients)
                )
            )

    try:
        t0 = time.monotonic()
        per_client = asyncio.run(run_all())
        elapsed = time.monotonic() - t0
        trainer_alive = trainer.poll() is None
    finally:
        server.terminate()
        trainer.send_signal(signal.SIGINT)
        for p in (server, trainer):
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
    acked = [w for ids in per_client for w in ids]
    stored = [w for (w,) in _rows(trainer_db, "SELECT window_id FROM labels WHERE labeller LIKE 'load-%'")]
    windows = _rows(trainer_db, "SELECT count(*) FROM windows")[0][0]
    assert sorted(acked) == sorted(stored), f"acknowledged {len(acked)} labels, stored {len(stored)}"
    assert len(set(stored)) == len(stored), "a window was labelled twice"
    assert not any(c.startswith("5") for c in codes), codes
    assert locked == 0, f"{locked} responses mention a locked database"
    return {
        "clients": clients,
        "seconds": round(elapsed, 1),
        "trainer_running_throughout": trainer_alive,
        "windows_in_queue_at_end": windows,
        "labels_acknowledged": len(acked),
        "labels_stored": len(stored),
        "labels_lost": len(acked) - len(set(stored) & set(acked)),
        "labels_duplicated": len(stored) - len(set(stored)),
        "status_codes": codes,
        "locked_errors": locked,
        "connections_closed_then_resent": resent[0],
        "latency_ms": {k: summary(v) for k, v in lat.items()},
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reliability", description=__doc__)
    p.add_argument("--kills", type=int, default=10, help="random trainer kills (plus one per crash point)")
    p.add_argument("--server-kills", type=int, default=5)
    p.add_argument("--load-seconds", type=float, default=60.0)
    p.add_argument("--clients", type=int, default=16)
    p.add_argument(
        "--db", help="a PostgreSQL database URL to run on instead of SQLite files (empty at first)"
    )
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        result = {
            "database": "sqlite" if a.db is None else "postgresql",
            "trainer_kills": kill_trainer(Path(tmp) / "killed" / "run", a.kills, db=a.db),
            "server_kills": kill_server(a.db or Path(tmp) / "server.sqlite", a.server_kills),
            "load": load(Path(tmp) / "load", a.load_seconds, a.clients, db=a.db),
            "machine": {"cpus": os.cpu_count()},
            "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
    return save(a.out, result)


if __name__ == "__main__":
    main()
