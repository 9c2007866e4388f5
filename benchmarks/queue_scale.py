"""Queue scale: enqueue rate, lease (``next_window``) latency and size per window with many windows stored.

    python -m benchmarks.queue_scale [--windows 1000000] [--db URL] [--out benchmarks/results/queue_scale.json]

Fills a fresh queue (a SQLite file in a temp dir, or the empty PostgreSQL database ``--db``) with four-rooms
windows in batches of ``--batch`` (a rollout's worth, as a trainer enqueues them), then leaves ``--pending``
of them pending (the rest labelled, as in a long-running lab queue) and times ``--leases`` calls of
``next_window`` from distinct labellers, each followed by a label, as the page makes them. Goals (the issue):
enqueue >= 5,000 windows/s and next p99 <= 20 ms with 1,000,000 windows stored.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import text

from benchmarks.web_bench import save, summary
from experiments.envs import random_walk_windows
from rp_callback.queue import FeedbackQueue

RESULTS = Path(__file__).parent / "results" / "queue_scale.json"
GOALS = {"enqueue_per_s": 5000.0, "next_p99_ms": 20.0}


def size_bytes(queue: FeedbackQueue) -> int:
    """What the queue's database takes on disk (SQLite: the file and its WAL; a server: its tables and
    indexes)."""
    if queue.path is not None:
        wal = Path(f"{queue.path}-wal")
        return queue.path.stat().st_size + (wal.stat().st_size if wal.exists() else 0)
    with queue.engine.connect() as conn:
        return int(
            conn.execute(
                text(
                    "SELECT sum(pg_total_relation_size(c.oid)) FROM pg_class c JOIN pg_namespace n ON "
                    "n.oid = c.relnamespace WHERE n.nspname = 'public' AND c.relkind = 'r'"
                )
            ).scalar_one()
        )


def fill(queue: FeedbackQueue, n: int, batch: int, pending: int, seed: int = 0) -> dict[str, Any]:
    """Enqueues ``n`` windows; all but ``pending`` (the lowest ids) are then marked labelled."""
    pool = random_walk_windows(min(n, 2000), seed=seed)
    rng = np.random.default_rng(seed)
    run = queue.ensure_run("scale", env_id="FourRooms-v0")
    t0, done = time.perf_counter(), 0
    while done < n:
        k = min(batch, n - done)
        windows = [pool[(done + i) % len(pool)] for i in range(k)]
        queue.enqueue(run, windows, rng.random(k).tolist(), env_id="FourRooms-v0")
        done += k
    seconds = time.perf_counter() - t0
    with queue.engine.begin() as conn:  # a long-running queue: most windows were labelled long ago
        conn.execute(text("UPDATE windows SET status = 'labelled' WHERE id > :p"), {"p": pending})
    if queue.path is None:  # what autovacuum does on a server soon after; a SQLite file is never analysed
        with queue.engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.execute(text("VACUUM ANALYZE windows"))
    return {"windows": n, "batch": batch, "seconds": round(seconds, 2), "per_s": round(n / seconds, 1)}


def leases(queue: FeedbackQueue, count: int) -> dict[str, Any]:
    """``count`` leases, each by a new labeller and then labelled; their latency in milliseconds."""
    ms = []
    for i in range(count):
        t0 = time.perf_counter()
        wid = queue.next_window(f"scale-{i}", lease_seconds=60)
        ms.append(1000 * (time.perf_counter() - t0))
        assert wid is not None, "the queue ran out of pending windows: raise --pending"
        queue.label(wid, 1 + i % 10, f"scale-{i}")
    return summary(ms)


def run(db: str | None, n: int, batch: int, pending: int, count: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        queue = FeedbackQueue(db or Path(tmp) / "scale.sqlite")
        filled = fill(queue, n, batch, pending)
        size = size_bytes(queue)
        result = {
            "database": queue.dialect,
            "enqueue": filled,
            "next_ms": leases(queue, count),
            "bytes_per_window": round(size / n, 1),
            "database_mb": round(size / 2**20, 1),
        }
        queue.dispose()
    result["met"] = {
        "enqueue_per_s": filled["per_s"] >= GOALS["enqueue_per_s"],
        "next_p99_ms": result["next_ms"]["p99"] <= GOALS["next_p99_ms"],
    }
    return result


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(prog="python -m benchmarks.queue_scale", description=__doc__)
    p.add_argument("--windows", type=int, default=1_000_000)
    p.add_argument("--batch", type=int, default=256, help="windows per enqueue (a rollout's worth)")
    p.add_argument("--pending", type=int, default=10_000, help="windows left pending after the fill")
    p.add_argument("--leases", type=int, default=1000)
    p.add_argument("--db", help="an empty PostgreSQL database URL (default: a SQLite file in a temp dir)")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    result = run(a.db, a.windows, a.batch, a.pending, a.leases)
    result.update(goals=GOALS, machine={"cpus": os.cpu_count()}, when=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    return save(a.out, result)


if __name__ == "__main__":
    main()
