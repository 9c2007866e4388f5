"""``python -m webui --workers 2``: both processes serve, and a window's GIF is built once and then served from
the queue's cache by whichever worker gets the request; both prefetch the next windows' GIFs, and a window both
build at once is stored once. On PostgreSQL, the case workers are for; on SQLite the workers are processes
sharing one file, as the two-process test's trainer and page are (add it to the first test's parametrisation
to run it there too)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from conftest import random_four_rooms_windows

from rp_callback.queue import FeedbackQueue

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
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


@contextlib.contextmanager
def _two_workers(db: str, tmp_path: Path, *options: str) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """``python -m webui --workers 2`` over ``db``, once both workers are up: its URL and process."""
    port = _free_port()
    log = open(tmp_path / "web.log", "w")  # noqa: SIM115
    server = subprocess.Popen(
        [sys.executable, "-m", "webui", "--db", db, "--port", str(port), "--workers", "2", "--renderer",
         "experiments.renderers:register", *options],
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
        yield url, server
    finally:
        server.terminate()
        server.wait(30)
        log.close()


def _database(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> str:
    return (
        str(tmp_path / "q.sqlite") if backend == "sqlite" else request.getfixturevalue("postgres").database()
    )


def _stamps(queue: FeedbackQueue) -> dict[int, float]:
    """When each cached GIF was stored, by window."""
    with queue.engine.connect() as conn:
        return dict(conn.exec_driver_sql("SELECT window_id, created_at FROM gifs").all())


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["postgresql"])  # add "sqlite" to run it on a file as well
def test_two_workers_share_one_queue_and_build_each_gif_once(tmp_path, backend, request):
    db = _database(backend, tmp_path, request)
    queue = FeedbackQueue(db)
    run = queue.ensure_run("w", env_id="FourRooms-v0")
    ids = queue.enqueue(run, random_four_rooms_windows(6), [float(i) for i in range(6)])
    with _two_workers(db, tmp_path, "--prefetch", "0") as (url, server):  # each GIF built when asked for
        assert _stamps(queue) == {}
        for i in ids:  # the first request builds each GIF and stores it
            assert httpx.get(f"{url}/api/windows/{i}/gif", timeout=10).status_code == 200
        built = {i: queue.window_meta(i).gif_key for i in ids}
        stamps = _stamps(queue)
        assert set(stamps) == set(ids) and all(built.values())
        for _ in range(4):  # new connections, spread over both workers: served from the cache
            for i in ids:
                res = httpx.get(f"{url}/api/windows/{i}/gif", timeout=10)
                assert res.status_code == 200 and res.headers["content-type"] == "image/gif"
        assert _stamps(queue) == stamps
        got = httpx.post(f"{url}/api/next", json={"labeller": "ada"}, timeout=10).json()["window"]
        res = httpx.post(
            f"{url}/api/windows/{got['id']}/label", json={"score": 8, "labeller": "ada"}, timeout=10
        )
        assert res.status_code == 201 and queue.label_of(got["id"]).score == 8
        assert len(_workers(server.pid)) == 2


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_two_workers_prefetch_the_next_windows_and_store_each_gif_once(tmp_path, backend, request):
    db = _database(backend, tmp_path, request)
    queue = FeedbackQueue(db)
    run = queue.ensure_run("w", env_id="FourRooms-v0")
    ids = queue.enqueue(run, random_four_rooms_windows(8), [float(i) for i in range(8)])
    line = ids[::-1]  # lease order: highest priority first
    with _two_workers(db, tmp_path, "--prefetch", "5") as (url, _server):
        deadline = time.monotonic() + 60
        while set(_stamps(queue)) != set(line[:5]):  # both workers prefetch the same 5, with no request
            assert time.monotonic() < deadline, f"prefetched: {sorted(_stamps(queue))}"
            time.sleep(0.1)
        stamps = _stamps(queue)
        time.sleep(1.0)  # passes of both workers: each finds the 5 cached, and whoever built one second kept
        assert _stamps(queue) == stamps  # the first GIF stored
        for _ in range(3):  # leased by either worker: built already
            got = httpx.post(f"{url}/api/next", json={"labeller": "ada"}, timeout=10).json()["window"]
            assert got["id"] in stamps
            res = httpx.get(f"{url}{got['gif_url']}", timeout=10)
            assert res.status_code == 200 and res.headers["content-type"] == "image/gif"
            res = httpx.post(
                f"{url}/api/windows/{got['id']}/label", json={"score": 5, "labeller": "ada"}, timeout=10
            )
            assert res.status_code == 201
        while set(_stamps(queue)) != set(line):  # the line moved up by 3: its last 3 are prefetched too
            assert time.monotonic() < deadline, f"prefetched: {sorted(_stamps(queue))}"
            time.sleep(0.1)
        assert {i: t for i, t in _stamps(queue).items() if i in stamps} == stamps


def _sockets(pids: list[int], port: int, state: str) -> dict[int, int]:
    """How many sockets on local ``port`` in ``state`` each process holds (Linux /proc; "01" established,
    "0A" listening)."""
    owner = {}
    for pid in pids:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    owner[int(link[8:-1])] = pid
    counts = dict.fromkeys(pids, 0)
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local_port, inode = int(fields[1].rsplit(":", 1)[1], 16), int(fields[9])
            if local_port == port and fields[3] == state and inode in owner:
                counts[owner[inode]] += 1
    return counts


@pytest.mark.slow
def test_labellers_who_connect_at_once_are_spread_over_the_workers(tmp_path):
    """16 labellers opening the page at the same moment: each worker serves some of them. (On one shared
    socket, one worker took all 16 connections and the other served nobody.)"""
    db = tmp_path / "q.sqlite"
    FeedbackQueue(db).ensure_run("w", env_id="FourRooms-v0")
    with _two_workers(str(db), tmp_path, "--prefetch", "0") as (url, server):
        port = int(url.rsplit(":", 1)[1])
        deadline = time.monotonic() + 60
        while min(_sockets(_workers(server.pid), port, "0A").values()) < 1:  # each listens on its own
            assert time.monotonic() < deadline, "a worker does not listen"
            time.sleep(0.1)
        sockets = [socket.create_connection(("127.0.0.1", port)) for _ in range(16)]
        try:
            for s in sockets:
                s.sendall(b"GET /api/stats HTTP/1.1\r\nHost: x\r\n\r\n")
            for s in sockets:
                assert s.recv(12).startswith(b"HTTP/1.1 200")
            counts = _sockets(_workers(server.pid), port, "01")
        finally:
            for s in sockets:
                s.close()
    assert sum(counts.values()) == 16 and min(counts.values()) >= 2, counts


def test_the_latency_benchmarks_client_speaks_to_the_real_server(tmp_path):
    """``benchmarks.web_bench.Connection``, the load generator's light HTTP/1.1 client: a labeller's round
    (next window, its GIF, a score) over one kept-alive connection, through ``python -m webui``."""
    import asyncio
    import json

    from benchmarks.web_bench import Connection, start_server

    db = tmp_path / "q.sqlite"
    q = FeedbackQueue(db)
    q.enqueue(q.ensure_run("r", env_id="FourRooms-v0"), random_four_rooms_windows(2), [0.2, 0.9])
    server, url = start_server(db)

    async def round_trip() -> dict[str, tuple[int, dict[str, str], bytes]]:
        c = Connection(url)
        try:
            out = {"next": await c.request("POST", "/api/next", {"labeller": "ada"})}
            window = json.loads(out["next"][2])["window"]
            label = f"/api/windows/{window['id']}/label"
            out["gif"] = await c.request("GET", window["gif_url"])
            out["label"] = await c.request("POST", label, {"score": 7, "labeller": "ada"})
            out["again"] = await c.request("POST", label, {"score": 3, "labeller": "bo"})
            out["gif after 409"] = await c.request("GET", window["gif_url"])
            return out
        finally:
            await c.close()

    try:
        got = asyncio.run(round_trip())
    finally:
        server.terminate()
        server.wait(15)
    assert got["next"][0] == 200
    for gif in (got["gif"], got["gif after 409"]):  # the connection still serves after a refused score
        assert gif[0] == 200 and gif[1]["content-type"] == "image/gif" and gif[2][:6] == b"GIF89a"
    assert got["label"][0] == 201 and json.loads(got["label"][2])["score"] == 7
    assert got["again"][0] == 409  # another score for the same window: refused
    assert [(r.score, r.labeller) for r, _ in q.labelled(q.runs()[0].id)] == [(7.0, "ada")]


def test_the_latency_benchmark_reports_the_first_round_apart():
    from benchmarks.web_bench import by_round

    ms = [90.0, 80.0, 10.0, 12.0, 11.0, 9.0]  # two labellers, three rounds each
    got = by_round(ms, [0, 0, 1, 1, 2, 2])
    assert got["max_ms"] == [90.0, 12.0, 11.0]
    assert 89 < got["first_round_p99"] <= 90 and 11.9 < got["later_rounds_p99"] <= 12
    assert by_round([30.0, 40.0], [0, 0])["later_rounds_p99"] is None  # one round a labeller: no later ones


def test_a_workers_socket_shares_its_address_and_sends_without_delay():
    """Each worker's socket joins the others on one address (``SO_REUSEPORT``) and is a TCP socket by name,
    so that asyncio turns Nagle's algorithm off on its connections (a two-write response otherwise waited
    some 40 ms for the client's delayed acknowledgement)."""
    from webui import workers

    first = workers.bind("127.0.0.1", 0)
    try:
        port = first.getsockname()[1]
        second = workers.bind("127.0.0.1", port)  # the same address, as the next worker binds it
        assert first.proto == second.proto == socket.IPPROTO_TCP
        assert first.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT) == 1
        second.close()
    finally:
        first.close()


def test_a_second_workers_server_on_a_port_already_served_stops_at_once(tmp_path, capsys):
    """``SO_REUSEPORT`` would let a second ``--workers`` server of the same user join the first one's port,
    and the two would split its labellers between two queues; the port's lock refuses it."""
    from webui import workers
    from webui.__main__ import main

    held = workers.claim(port := _free_port())  # as a running server's parent holds it
    try:
        db = str(tmp_path / "q.sqlite")
        assert main(["--db", db, "--port", str(port), "--workers", "2"]) == 2
        assert "another `python -m webui --workers` already serves port" in capsys.readouterr().err
    finally:
        os.close(held)
    os.close(workers.claim(port))  # free again once the first one lets go


@pytest.mark.slow
def test_a_worker_that_dies_is_replaced_and_the_page_keeps_serving(tmp_path):
    db = tmp_path / "q.sqlite"
    FeedbackQueue(db).ensure_run("w", env_id="FourRooms-v0")
    with _two_workers(str(db), tmp_path, "--prefetch", "0") as (url, server):
        first = sorted(_workers(server.pid))
        os.kill(first[0], 9)
        deadline = time.monotonic() + 60
        while True:
            now = _workers(server.pid)
            if len(now) == 2 and first[0] not in now:
                break
            assert time.monotonic() < deadline, f"workers: {now}"
            time.sleep(0.2)
        assert first[1] in now  # the other one was left alone
        for _ in range(8):  # new connections, over both workers
            assert httpx.get(f"{url}/api/stats", timeout=10).status_code == 200
    assert server.returncode is not None
