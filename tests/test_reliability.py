"""Crash safety and load, end to end with real processes (``benchmarks.reliability`` holds the procedures;
``python -m benchmarks.reliability`` runs them for the README's figures).

Slow (about four minutes together): deselect with ``-m 'not slow'``; ``.ci/run`` runs them.
"""

import pytest

from benchmarks import reliability

pytestmark = pytest.mark.slow


def test_trainer_survives_sigkill_at_random_moments_and_every_crash_point(tmp_path):
    r = reliability.kill_trainer(tmp_path / "run", random_kills=10)
    assert r["kills"] >= 10 + len(reliability.CRASH_POINTS)
    assert r["labels_submitted"] > 0
    assert r["labels_lost"] == 0 and r["labelled_windows_offered_again"] == 0
    assert r["labels_used_after_resume"] == r["labels_submitted"]
    points = {k["crash_point"].split(":")[0] for k in r["per_kill"]}
    assert points == {"random", *reliability.CRASH_POINTS}
    # every checkpoint a kill left behind loaded (check_run_dir raises otherwise), and the run ends with both
    assert r["final_checkpoints_loaded"] and any(k["agent"] for k in r["per_kill"])


def test_a_label_is_stored_and_acknowledged_or_retried_when_the_server_is_killed(tmp_path):
    r = reliability.kill_server(tmp_path / "q.sqlite", kills=5)
    assert r["labels_stored"] == r["labels_posted"] and r["labels_lost"] == 0
    assert r["unanswered_then_retried"] > 0  # the kills did land mid-burst


def test_sixteen_labellers_for_a_minute_beside_a_running_trainer(tmp_path):
    r = reliability.load(tmp_path / "load" / "q.sqlite", seconds=60, clients=16)
    assert r["trainer_running_throughout"] and r["labels_acknowledged"] > 100
    assert r["labels_lost"] == 0 and r["labels_duplicated"] == 0 and r["locked_errors"] == 0
    assert not any(code.startswith("5") for code in r["status_codes"])
    print("load p99 ms:", {k: v["p99"] for k, v in r["latency_ms"].items()})
