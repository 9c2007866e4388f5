"""Crash safety and load, end to end with real processes (``benchmarks.reliability`` holds the procedures;
``python -m benchmarks.reliability`` runs them for the README's figures), on a SQLite file and on the
PostgreSQL server, with fewer kills and a shorter load than the benchmark's (fewest on the server), to keep the
suite's time.

Slow (about five minutes together, the longest tests of the suite, so ``conftest.py`` starts them first):
``make test-slow`` runs them, ``make test`` leaves them out, ``.ci/run`` runs both.
"""

import pytest

from benchmarks import reliability

pytestmark = pytest.mark.slow
BACKENDS = ["sqlite", "postgresql"]


def _db(backend, request, tmp_path, name):
    """A SQLite file under ``tmp_path``, or a fresh database on the session's server."""
    if backend == "sqlite":
        return tmp_path / name
    return request.getfixturevalue("postgres").database()


# On the server, the crash point inside the database's write transaction: the others (mid-fit, a checkpoint's
# temp file and its rename) are the trainer's files, the same whichever database holds the queue.
CRASH_POINTS = {"sqlite": reliability.CRASH_POINTS, "postgresql": ("enqueue",)}


@pytest.mark.parametrize("backend", BACKENDS)
def test_trainer_survives_sigkill_at_random_moments_and_every_crash_point(tmp_path, backend, request):
    random_kills = (
        2 if backend == "sqlite" else 1
    )  # the benchmark's loop does 10 (python -m benchmarks.reliability)
    db = None if backend == "sqlite" else _db(backend, request, tmp_path, "")
    crash = CRASH_POINTS[backend]
    r = reliability.kill_trainer(tmp_path / "run", random_kills=random_kills, db=db, crash_points=crash)
    assert r["kills"] >= random_kills + len(crash)
    assert r["labels_submitted"] > 0
    assert r["labels_lost"] == 0 and r["labelled_windows_offered_again"] == 0
    assert r["labels_used_after_resume"] == r["labels_submitted"]
    points = {k["crash_point"].split(":")[0] for k in r["per_kill"]}
    assert points == {"random", *crash}
    # every checkpoint a kill left behind loaded (check_run_dir raises otherwise), and the run ends with both
    assert r["final_checkpoints_loaded"] and any(k["agent"] for k in r["per_kill"])


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_label_is_stored_and_acknowledged_or_retried_when_the_server_is_killed(tmp_path, backend, request):
    r = reliability.kill_server(
        _db(backend, request, tmp_path, "q.sqlite"), kills=3 if backend == "sqlite" else 2
    )
    assert r["labels_stored"] == r["labels_posted"] and r["labels_lost"] == 0
    assert r["unanswered_then_retried"] > 0  # the kills did land mid-burst


@pytest.mark.parametrize("backend", BACKENDS)
def test_sixteen_labellers_at_once_beside_a_running_trainer(tmp_path, backend, request):
    db = None if backend == "sqlite" else _db(backend, request, tmp_path, "")
    r = reliability.load(tmp_path / "load", seconds=20 if backend == "sqlite" else 15, clients=16, db=db)
    assert r["trainer_running_throughout"] and r["labels_acknowledged"] > (100 if backend == "sqlite" else 20)
    assert r["labels_lost"] == 0 and r["labels_duplicated"] == 0 and r["locked_errors"] == 0
    assert not any(code.startswith("5") for code in r["status_codes"])
    print("load p99 ms:", {k: v["p99"] for k, v in r["latency_ms"].items()})
