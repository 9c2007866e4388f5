"""Web labeller benchmarks: GIF build time per four-rooms window, and request latency under 16 labellers.

    python -m benchmarks.web_bench [--windows 100] [--clients 16] [--rounds 40] [--max-seconds 30]
    python -m benchmarks.web_bench --runs paced --workers 2 --db postgresql+psycopg://.../bench --out x.json
    python -m benchmarks.web_bench --runs paced --workers 2 --cold --prefetch 0 --out x.json
    python -m benchmarks.web_bench --matrix --db postgresql+psycopg://.../bench   # -> results/web_matrix.json

1. GIF build: render + encode of a 10-step four-rooms window (goal <= 20 ms), and a first request through the
   GIF store (database read, build, cache write).
2. Latency: a real uvicorn (``python -m webui``) on loopback over a temporary queue; ``--clients`` labellers
   at once, each looping next window -> cached GIF -> score; p50/p99 per request kind (goal: cached GIF and
   next window p99 <= 50 ms). Three runs: "burst", each client asking again the moment it has scored (the
   server saturated: latency is mostly queueing); "paced", each pausing exactly ``--think-ms`` first, which
   keeps all clients in lockstep (16 requests arrive together every round); and "paced_jittered", each
   pause drawn uniformly from 0.5x-1.5x ``--think-ms`` (the same mean; people do not score in lockstep).
   All are several times faster than a person. Bounded by ``--rounds`` per client and ``--max-seconds``.

``--workers N`` serves with N processes; ``--db URL`` puts each latency run's queue on that PostgreSQL database
(emptied first: give it one of its own) instead of a SQLite file; ``--runs`` picks the latency runs. Each run
asks for every window's GIF once before its labellers start, so all are built; with ``--cold`` none is, as
when windows come straight from a trainer, and the server builds each ahead of demand (its prefetcher,
``--prefetch N``: passed to the server; default the server's) or, with ``--prefetch 0``, when leased.
``gifs_ready_when_leased`` says what share of the scored windows had their GIF stored before their lease.

``--matrix`` runs the deployment table instead (``benchmarks/results/web_matrix.json``, the table in
``docs/postgres.md``): the paced and jittered runs on a SQLite file and on ``--db`` (when given), with 1 and 2
workers, and with 2 workers the lockstep run cold, with the prefetcher and without it.

The load generator shares the machine with the server; ``machine.loadavg`` says how busy it was.

Prints the figures and writes them to ``benchmarks/results/web.json``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from sqlalchemy import create_engine, text
from sqlmodel import SQLModel

from experiments.envs import random_walk_windows
from experiments.renderers import FourRooms, register
from labeller.render import RenderRequest, real_states
from labeller.renderers import RendererRegistry
from rp_callback.db import SCHEMA_TABLE, is_url
from rp_callback.queue import FeedbackQueue
from rp_callback.window import Window
from webui.gifs import GifStore
from webui.settings import Settings

RESULTS = Path(__file__).parent / "results" / "web.json"
RENDERERS = "experiments.renderers:register"  # the four-rooms renderer, as `make demo` passes it
GOALS_MS = {"gif_build_median": 20.0, "gif_p99": 50.0, "next_p99": 50.0}


def four_rooms_windows(n: int, window_len: int = 10, seed: int = 0) -> list[Window]:
    """``n`` random-walk windows from random free cells of the four-rooms map, with render states."""
    return random_walk_windows(n, window_len, seed)


def summary(ms: list[float]) -> dict[str, float]:
    """Median, p99, mean and max of a list of milliseconds."""
    a = np.asarray(ms)
    return {
        "n": len(a),
        "median": round(float(np.median(a)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "mean": round(float(a.mean()), 3),
        "max": round(float(a.max()), 3),
    }


def by_round(ms: list[float], rounds: list[int]) -> dict[str, Any]:
    """The next window's latency round by round (each labeller's n-th request is in round n): the slowest of
    each round, and the p99 of the first round and of the rest apart (in lockstep, every labeller's first
    request arrives at once, at a server that has served none)."""
    a, r = np.asarray(ms), np.asarray(rounds)
    if not len(a):
        return {}
    later = a[r > 0]
    return {
        "max_ms": [round(float(a[r == k].max()), 1) for k in range(int(r.max()) + 1) if (r == k).any()],
        "first_round_p99": round(float(np.percentile(a[r == 0], 99)), 3),
        "later_rounds_p99": round(float(np.percentile(later, 99)), 3) if len(later) else None,
    }


def bench_gif_build(windows: list[Window], db: Path) -> dict[str, Any]:
    """Render + encode per window (warm), and a first request through the GIF store (with the database)."""
    registry = RendererRegistry()
    register(registry)
    renderer = FourRooms()

    def gif(w: Window) -> bytes:
        request = RenderRequest(real_states(w.render_states, w.mask), w.mask, "FourRooms-v0")
        return renderer(request).to_gif(300, 1200)

    gif(windows[0])  # warm imageio's plugin
    build = []
    for w in windows:
        t0 = time.perf_counter()
        gif(w)
        build.append(1000 * (time.perf_counter() - t0))
    queue = FeedbackQueue(db)
    ids = queue.enqueue(queue.ensure_run("gif-bench", env_id="FourRooms-v0"), windows, [0.0] * len(windows))
    store = GifStore(queue, registry)
    first = []
    for i in ids:
        t0 = time.perf_counter()
        store.gif(i)
        first.append(1000 * (time.perf_counter() - t0))
    return {"render_encode_ms": summary(build), "first_request_ms": summary(first)}


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc; 0 elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    """A process's children (its workers), from Linux /proc; [] elsewhere."""
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(
    db: str | Path,
    port: int | None = None,
    timeout: float = 60.0,
    workers: int = 1,
    prefetch: int | None = None,
) -> tuple[subprocess.Popen[bytes], str]:
    """Starts ``python -m webui`` on loopback over ``db`` (a file or a database URL) with ``workers``
    processes (and ``--prefetch``, where given), and waits until it answers; returns it and its URL."""
    port = port or _free_port()
    url = f"http://127.0.0.1:{port}"
    command = [sys.executable, "-m", "webui", "--db", str(db), "--port", str(port), "--renderer", RENDERERS]
    if prefetch is not None:
        command += ["--prefetch", str(prefetch)]
    server = subprocess.Popen(
        [*command, "--workers", str(workers)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + timeout
    with httpx.Client(base_url=url, timeout=10) as c:
        while True:
            try:
                if c.get("/api/stats").status_code == 200:
                    return server, url
            except httpx.TransportError:
                if time.monotonic() > deadline or server.poll() is not None:
                    server.kill()
                    raise
                time.sleep(0.1)


class Connection:
    """One labeller's keep-alive HTTP/1.1 connection, spoken over asyncio streams.

    The load generator shares the two cores with the server, and every request's latency includes the time
    the generator's one event loop spends on the other labellers' requests. ``httpx.AsyncClient`` spent about
    8 ms of CPU a request here (a one-off measurement; 16 labellers in lockstep: some three quarters of a core, so that requests
    queued in the generator itself for tens of milliseconds); this client spends 0.4-0.7 ms
    (``client_cpu_ms_per_request``), so the figures are the server's. JSON bodies in, any body out (read by
    its ``Content-Length``, which the server always sends). A response that takes longer than ``TIMEOUT_S``
    raises ``TimeoutError``, as httpx's timeout did.
    """

    TIMEOUT_S = 30.0

    def __init__(self, url: str) -> None:
        host, port = url.removeprefix("http://").rsplit(":", 1)
        self.host, self.port = host, int(port)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def request(self, method: str, path: str, body: Any = None) -> tuple[int, dict[str, str], bytes]:
        """Sends one request and reads its response: status, headers (lower-case names) and body."""
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        assert self._reader is not None
        data = b"" if body is None else json.dumps(body).encode()
        head = f"{method} {path} HTTP/1.1\r\nHost: {self.host}\r\nContent-Length: {len(data)}\r\n"
        if body is not None:
            head += "Content-Type: application/json\r\n"
        self._writer.write(head.encode() + b"\r\n" + data)
        return await asyncio.wait_for(self._response(self._reader), self.TIMEOUT_S)

    @staticmethod
    async def _response(reader: asyncio.StreamReader) -> tuple[int, dict[str, str], bytes]:
        status_line, *lines = (await reader.readuntil(b"\r\n\r\n")).decode("latin-1").split("\r\n")
        headers = {k.lower(): v.strip() for k, _, v in (line.partition(":") for line in lines if line)}
        content = await reader.readexactly(int(headers["content-length"]))
        return int(status_line.split()[1]), headers, content

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            await self._writer.wait_closed()


async def _labeller(
    client: Connection,
    name: str,
    rounds: int,
    stop_at: float,
    lat: dict[str, list[float]],
    think_s: float,
    jitter: np.random.Generator | None = None,
) -> None:
    for r in range(rounds):
        # A fixed pause keeps the labellers in lockstep (all 16 ask at once, every round); people are not.
        await asyncio.sleep(think_s * (jitter.uniform(0.5, 1.5) if jitter is not None else 1.0))
        if time.monotonic() > stop_at:
            return
        t0 = time.perf_counter()
        status, _, body = await client.request("POST", "/api/next", {"labeller": name})
        lat["next"].append(1000 * (time.perf_counter() - t0))
        lat["next_round"].append(r)
        assert status == 200, body
        window = json.loads(body)["window"]
        if window is None:
            return
        t0 = time.perf_counter()
        status, headers, _ = await client.request("GET", window["gif_url"])
        lat["gif"].append(1000 * (time.perf_counter() - t0))
        assert status == 200 and headers["content-type"] == "image/gif"
        t0 = time.perf_counter()
        status, _, body = await client.request(
            "POST",
            f"/api/windows/{window['id']}/label",
            {"score": 1 + r % 10, "labeller": name, "seconds": 1.0},
        )
        lat["label"].append(1000 * (time.perf_counter() - t0))
        assert status == 201, body


async def _load(
    url: str, clients: int, rounds: int, max_seconds: float, think_s: float, jitter: bool = False
) -> dict[str, list[float]]:
    lat: dict[str, list[float]] = {"next": [], "gif": [], "label": [], "next_round": []}
    connections = [Connection(url) for _ in range(clients)]  # one each, as each person has a browser
    try:
        stop_at = time.monotonic() + max_seconds
        await asyncio.gather(
            *(
                _labeller(
                    connection,
                    f"bench-{i}",
                    rounds,
                    stop_at,
                    lat,
                    think_s,
                    np.random.default_rng(i) if jitter else None,
                )
                for i, connection in enumerate(connections)
            )
        )
    finally:
        await asyncio.gather(*(c.close() for c in connections))
    return lat


def empty_queue(db: str | Path) -> FeedbackQueue:
    """A queue with nothing in it: a new SQLite file, or the server database with its queue tables dropped."""
    if isinstance(db, str) and is_url(db):
        engine = create_engine(db)
        with engine.begin() as conn:
            SQLModel.metadata.drop_all(conn)
            conn.execute(text(f"DROP TABLE IF EXISTS {SCHEMA_TABLE}"))
        engine.dispose()
    return FeedbackQueue(db)


def ready_when_leased(queue: FeedbackQueue) -> float:
    """The share of the labelled windows whose GIF was stored before they were leased (built ahead of demand,
    or before the run), rather than while their lease waited for it."""
    lease = Settings.model_fields["lease_seconds"].default  # the server's: leased at lease_expires - lease
    with queue.engine.connect() as conn:
        total, ready = conn.execute(
            text(
                "SELECT COUNT(*), COALESCE(SUM(CASE WHEN g.created_at < w.lease_expires - :lease THEN 1 "
                "ELSE 0 END), 0) FROM windows AS w JOIN gifs AS g ON g.window_id = w.id "
                "WHERE w.status = 'labelled'"
            ),
            {"lease": lease},
        ).one()
    return round(int(ready) / max(int(total), 1), 3)


def bench_latency(
    windows: list[Window],
    db: str | Path,
    clients: int,
    rounds: int,
    max_seconds: float,
    think_s: float = 0.0,
    jitter: bool = False,
    workers: int = 1,
    prefetch: int | None = None,
    cold: bool = False,
) -> dict[str, Any]:
    """Starts ``python -m webui`` on loopback, builds every GIF (not when ``cold``), then runs the labellers."""
    queue = empty_queue(db)
    ids = queue.enqueue(
        queue.ensure_run("latency-bench", env_id="FourRooms-v0", label_budget=len(windows)),
        windows,
        list(np.linspace(1, 0, len(windows))),
    )
    server, url = start_server(db, workers=workers, prefetch=prefetch)
    try:
        with httpx.Client(base_url=url, timeout=10) as c:
            for i in [] if cold else ids:  # cached from here on (in the queue; in memory where built)
                c.get(f"/api/windows/{i}/gif").raise_for_status()
        processes = [server.pid, *_children(server.pid)]
        cpu0, t0, own0 = sum(map(_cpu_seconds, processes)), time.perf_counter(), time.process_time()
        lat = asyncio.run(_load(url, clients, rounds, max_seconds, think_s, jitter))
        seconds, cpu = time.perf_counter() - t0, sum(map(_cpu_seconds, processes)) - cpu0
        own = time.process_time() - own0
    finally:
        server.terminate()
        server.wait(15)
    rounds = lat.pop("next_round")
    out: dict[str, Any] = {k: summary(v) for k, v in lat.items() if v}
    out["next_by_round"] = by_round(lat["next"], rounds)
    out["gifs_ready_when_leased"] = ready_when_leased(queue)
    requests = sum(len(v) for v in lat.values())
    out.update(
        database=queue.dialect,
        workers=workers,
        prefetch="server default" if prefetch is None else prefetch,
        gifs_built_first=not cold,
        clients=clients,
        seconds=round(seconds, 2),
        requests=requests,
        server_cpu_ms_per_request=round(1000 * cpu / max(requests, 1), 3),
        client_cpu_ms_per_request=round(1000 * own / max(requests, 1), 3),
    )
    return out


def latency_runs(a: argparse.Namespace) -> dict[str, tuple[int, float, bool]]:
    """Each latency run's (rounds per client, pause in ms, jittered): burst no pause; paced every client
    pauses ``think_ms`` (lockstep); jittered 0.5-1.5 x ``think_ms``."""
    return {
        "burst": (a.rounds, 0.0, False),
        "paced": (a.rounds // 2, a.think_ms, False),
        "paced_jittered": (a.rounds // 2, a.think_ms, True),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Runs both benchmarks, prints them and writes ``benchmarks/results/web.json``."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.web_bench", description=__doc__)
    p.add_argument("--windows", type=int, default=100, help="windows for the GIF build benchmark")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--rounds", type=int, default=40, help="next -> GIF -> score loops per client")
    p.add_argument("--think-ms", type=float, default=500.0, help="paced run: pause before each next window")
    p.add_argument("--max-seconds", type=float, default=30.0, help="limit on each latency run")
    p.add_argument("--workers", type=int, default=1, help="server processes")
    p.add_argument("--db", help="a PostgreSQL database URL for the latency runs' queue (emptied first)")
    p.add_argument("--prefetch", type=int, metavar="N", help="the server's --prefetch (default: its own)")
    p.add_argument(
        "--cold", action="store_true", help="latency runs: no GIF is built before the labellers start"
    )
    p.add_argument(
        "--runs", nargs="+", choices=("burst", "paced", "paced_jittered"), help="latency runs (all)"
    )
    p.add_argument("--matrix", action="store_true", help="the deployment table (above), to web_matrix.json")
    p.add_argument("--out", type=Path, help="where to write the figures (default: results/web.json)")
    a = p.parse_args(argv)
    if a.matrix:
        return matrix(a)
    a.out = a.out or RESULTS
    n = a.clients * a.rounds + a.clients
    with tempfile.TemporaryDirectory() as tmp:
        gif = bench_gif_build(four_rooms_windows(a.windows, seed=0), Path(tmp) / "gif.sqlite")
        runs = latency_runs(a)
        latency = {
            name: bench_latency(
                four_rooms_windows(n, seed=1 + k),
                a.db or Path(tmp) / f"{name}.sqlite",
                a.clients,
                rounds,
                a.max_seconds,
                think_s=think / 1000,
                jitter=jitter,
                workers=a.workers,
                prefetch=a.prefetch,
                cold=a.cold,
            )
            for k, (name, (rounds, think, jitter)) in enumerate(runs.items())
            if a.runs is None or name in a.runs
        }
    if "paced" in latency:
        latency["paced"]["think_ms"] = a.think_ms
    if "paced_jittered" in latency:
        latency["paced_jittered"]["think_ms"] = f"{a.think_ms / 2:g}-{1.5 * a.think_ms:g}, uniform per pause"
    result = {
        "gif_build": gif,
        "latency_ms": latency,
        "goals_ms": GOALS_MS,
        "met": {
            "gif_build_median": gif["render_encode_ms"]["median"] <= GOALS_MS["gif_build_median"],
            **{
                f"{kind}_{run}": r[kind]["p99"] <= GOALS_MS[f"{kind}_p99"]
                for run, r in latency.items()
                for kind in ("gif", "next")
            },
        },
        "machine": {"cpus": os.cpu_count(), "loadavg_1m_at_end": round(os.getloadavg()[0], 2)},
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return save(a.out, result)


# The deployment table's cells (``--matrix``): (name, workers, latency runs, cold, prefetch).
MATRIX = (
    ("1 worker", 1, ("paced", "paced_jittered"), False, None),
    ("2 workers", 2, ("paced", "paced_jittered"), False, None),
    ("2 workers, cold", 2, ("paced",), True, None),
    ("2 workers, cold, no prefetch", 2, ("paced",), True, 0),
)


def matrix(a: argparse.Namespace) -> dict[str, Any]:
    """Each ``MATRIX`` cell on a SQLite file and, with ``--db``, on that server database (emptied first)."""
    n = a.clients * a.rounds + a.clients
    runs = latency_runs(a)
    cells: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for database in ["sqlite", *(["postgresql"] if a.db else [])]:
            for name, workers, kinds, cold, prefetch in MATRIX:
                for k, kind in enumerate(kinds):
                    rounds, think, jitter = runs[kind]
                    where = a.db if database == "postgresql" else Path(tmp) / f"{len(cells)}.sqlite"
                    r = bench_latency(
                        four_rooms_windows(n, seed=1 + k),
                        where,
                        a.clients,
                        rounds,
                        a.max_seconds,
                        think_s=think / 1000,
                        jitter=jitter,
                        workers=workers,
                        prefetch=prefetch,
                        cold=cold,
                    )
                    cells.append({"database": database, "setting": name, "run": kind, **r})
                    rounds = r["next_by_round"]
                    later = rounds["later_rounds_p99"]  # None with one round a labeller
                    print(
                        f"{database} {name} {kind}: next p99 {r['next']['p99']:.0f} ms (first round "
                        f"{rounds['first_round_p99']:.0f}, later {'-' if later is None else f'{later:.0f}'})",
                        flush=True,
                    )
    result = {
        "think_ms": a.think_ms,
        "cells": cells,
        "goals_ms": GOALS_MS,
        "machine": {"cpus": os.cpu_count(), "loadavg_1m_at_end": round(os.getloadavg()[0], 2)},
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return save(a.out or RESULTS.with_name("web_matrix.json"), result)


def save(path: Path, result: dict[str, Any]) -> dict[str, Any]:
    """Writes a benchmark's figures as JSON, prints them and returns them."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
