"""``python -m webui --workers 2``: both processes serve, and a window's GIF is built once and then served from
the queue's cache by whichever worker gets the request. On PostgreSQL, the case workers are for; on SQLite the
workers are processes sharing one file, as the two-process test's trainer and page are (add it to the
parametrisation to run it there too)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from conftest import random_four_rooms_windows

from rp_callback.queue import FeedbackQueue

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _workers(pid: int) -> list[int]:
    """The server's worker processes (multiprocessing children, not its resource tracker)."""
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        children = [int(p) for p in f.read().split()]
    out = []
    for child in children:
        with open(f"/proc/{child}/cmdline", "rb") as f:
            if b"spawn_main" in f.read():
                out.append(child)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["postgresql"])  # add "sqlite" to run it on a file as well
def test_two_workers_share_one_queue_and_build_each_gif_once(tmp_path, backend, request):
    db = str(tmp_path / "q.sqlite") if backend == "sqlite" else request.getfixturevalue("postgres").database()
    queue = FeedbackQueue(db)
    run = queue.ensure_run("w", env_id="FourRooms-v0")
    ids = queue.enqueue(run, random_four_rooms_windows(6), [float(i) for i in range(6)])
    port = _free_port()
    log = open(tmp_path / "web.log", "w")  # noqa: SIM115
    server = subprocess.Popen(
        [sys.executable, "-m", "webui", "--db", db, "--port", str(port), "--workers", "2", "--renderer",
         "experiments.renderers:register"],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            assert server.poll() is None, (tmp_path / "web.log").read_text()[-2000:]
            try:
                if (
                    httpx.get(f"{url}/api/stats", timeout=5).status_code == 200
                    and len(_workers(server.pid)) >= 2
                ):
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "the workers did not come up"
            time.sleep(0.2)
        for i in ids:  # the first request builds each GIF and stores it
            assert httpx.get(f"{url}/api/windows/{i}/gif", timeout=10).status_code == 200
        built = {i: queue.window_meta(i).gif_key for i in ids}
        with queue.engine.connect() as conn:
            stamps = dict(conn.exec_driver_sql("SELECT window_id, created_at FROM gifs").all())
        assert set(stamps) == set(ids) and all(built.values())
        for _ in range(4):  # new connections, spread over both workers: served from the cache
            for i in ids:
                res = httpx.get(f"{url}/api/windows/{i}/gif", timeout=10)
                assert res.status_code == 200 and res.headers["content-type"] == "image/gif"
        with queue.engine.connect() as conn:
            assert dict(conn.exec_driver_sql("SELECT window_id, created_at FROM gifs").all()) == stamps
        got = httpx.post(f"{url}/api/next", json={"labeller": "ada"}, timeout=10).json()["window"]
        res = httpx.post(
            f"{url}/api/windows/{got['id']}/label", json={"score": 8, "labeller": "ada"}, timeout=10
        )
        assert res.status_code == 201 and queue.label_of(got["id"]).score == 8
        assert len(_workers(server.pid)) == 2
    finally:
        server.terminate()
        server.wait(30)
        log.close()
