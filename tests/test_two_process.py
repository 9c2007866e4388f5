"""The trainer and the web server as separate processes over one queue (a SQLite file, or a PostgreSQL
database); a scripted client scores windows over HTTP as they appear (the callback in human mode,
``scorer=None``), and the trainer uses those labels."""

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from experiments.demo import DemoArgs, trainer_command, web_command
from rp_callback.queue import FeedbackQueue

ROOT = Path(__file__).resolve().parents[1]
RENDERERS = "experiments.renderers:register"  # the study envs' renderers, as `make demo` passes them


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_until_up(client: httpx.Client, server: subprocess.Popen, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert server.poll() is None, "the web server exited"
        try:
            if client.get("/api/stats").status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError("the web server did not come up")


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_trainer_uses_labels_scored_over_http(tmp_path, backend, request):
    runs, port = tmp_path / "runs", _free_port()
    db = str(runs / "t" / "feedback.sqlite")
    if backend == "postgresql":
        db = request.getfixturevalue("postgres").database()
    logs = {name: open(tmp_path / f"{name}.log", "w") for name in ("web", "trainer")}  # noqa: SIM115
    web = subprocess.Popen(
        [sys.executable, "-m", "webui", "--db", db, "--port", str(port), "--renderer", RENDERERS],
        cwd=ROOT,
        stdout=logs["web"],
        stderr=subprocess.STDOUT,
    )
    trainer = None
    scored: list[int] = []
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as client:
            _wait_until_up(client, web)
            trainer = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "experiments.four_rooms",
                    "--scorer",
                    "human",
                    "--steps",
                    "10000",
                    "--budget",
                    "40",
                    "--n-steps",
                    "128",
                    "--eval-every",
                    "0",
                    "--eval-episodes",
                    "4",
                    "--no-progress-bar",
                    "--runs",
                    str(runs),
                    "--name",
                    "t",
                    "--db",
                    db,
                ],
                cwd=ROOT,
                stdout=logs["trainer"],
                stderr=subprocess.STDOUT,
            )
            deadline = time.monotonic() + 180  # a hang guard: ~20 s alone, more beside another worker
            while trainer.poll() is None:
                assert time.monotonic() < deadline, "the trainer took too long"
                window = client.post("/api/next", json={"labeller": "script"}).json()["window"]
                if window is None:
                    time.sleep(0.05)
                    continue
                assert client.get(window["gif_url"]).headers["content-type"] == "image/gif"
                score = 1 + (window["id"] * 7) % 10
                res = client.post(
                    f"/api/windows/{window['id']}/label",
                    json={"score": score, "labeller": "script", "seconds": 0.1},
                )
                assert res.status_code == 201, res.text
                scored.append(window["id"])
            stats = client.get("/api/stats").json()
    finally:
        for proc in (trainer, web):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                proc.wait(10)
        for f in logs.values():
            f.close()
    assert trainer.returncode == 0, (tmp_path / "trainer.log").read_text()[-3000:]

    with open(runs / "t" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    used = [float(r["feedback/labels_used"]) for r in rows if r.get("feedback/labels_used")]
    fits = [float(r["feedback/fits"]) for r in rows if r.get("feedback/fits")]
    assert len(scored) >= 10
    assert 10 <= max(used) <= len(scored)  # labels scored over HTTP reached the reward model...
    assert max(fits) >= 1  # ...and it was retrained on them
    assert (runs / "t" / "rp.pt").exists()
    queue = FeedbackQueue(db, create=False)
    with queue.engine.connect() as conn:
        labellers = {r[0] for r in conn.exec_driver_sql("SELECT DISTINCT labeller FROM labels")}
    assert labellers == {"script"} and queue.counts()["labels"] == len(scored)
    assert stats["labelled"] == len(scored) and not any(m["key"] == "rp_truth_corr" for m in stats["metrics"])
    print(f"scored {len(scored)} windows over HTTP; the trainer used {max(used):g} in {max(fits):g} fits")


def test_demo_points_server_and_trainer_at_one_file():
    a = DemoArgs(name="d", runs="somewhere", port=8123)
    web, trainer = web_command(a, Path("somewhere") / "d" / "feedback.sqlite"), trainer_command(a)
    assert web[web.index("--db") + 1] == str(Path("somewhere") / "d" / "feedback.sqlite")
    assert trainer[trainer.index("--runs") + 1] == "somewhere" and trainer[trainer.index("--name") + 1] == "d"
    assert trainer[trainer.index("--scorer") + 1] == "human" and "--fresh" not in trainer
    # people need time: the default run is long with them, the usual 300K headless
    assert trainer[trainer.index("--steps") + 1] == "2000000"
    headless = trainer_command(DemoArgs(scorer="discrete"))
    assert headless[headless.index("--steps") + 1] == "300000"


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if text.encode() in f.read():
                    pids.append(int(pid))
        except OSError:
            pass
    return pids


@pytest.mark.slow
def test_demo_stops_both_processes_on_ctrl_c_and_keeps_the_run(tmp_path):
    runs, port = tmp_path / "runs", _free_port()
    demo = subprocess.Popen(
        [sys.executable, "-m", "experiments.demo", "--steps", "1000000", "--budget", "20", "--port", str(port),
         "--runs", str(runs)],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as client:
            _wait_until_up(client, demo)
            deadline = time.monotonic() + 120  # a hang guard, with room for another test worker beside it
            while (window := client.post("/api/next", json={"labeller": "me"}).json()["window"]) is None:
                assert time.monotonic() < deadline, "the trainer queued no window"
                time.sleep(0.2)
            assert (
                client.post(
                    f"/api/windows/{window['id']}/label", json={"score": 9, "labeller": "me"}
                ).status_code
                == 201
            )
        demo.send_signal(signal.SIGINT)
        assert demo.wait(30) == 0  # stopping the demo is how it is used: not an error
    finally:
        if demo.poll() is None:
            demo.kill()
    assert _processes_mentioning(str(runs)) == []  # neither the trainer nor the web server is left
    assert FeedbackQueue(runs / "demo" / "feedback.sqlite", create=False).counts()["labels"] == 1
