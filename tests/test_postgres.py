"""A ``db=`` that is a URL: which are accepted and how the rest are refused, and what only a database server
does (its schema check, losing and getting back the connection). The queue's own guarantees are tested on
both databases in ``test_queue.py``."""

from __future__ import annotations

import sys
import threading
import time

import pytest
from conftest import random_four_rooms_windows
from sqlalchemy.exc import OperationalError

from rp_callback.db import QueueFileError, database, describe
from rp_callback.queue import FeedbackQueue, QueueUnavailableError


@pytest.mark.parametrize(
    ("url", "says"),
    [
        ("mysql://u@h/db", "unsupported database URL scheme 'mysql'"),
        ("postgres://u@h/db", "PostgreSQL's is postgresql://"),
        ("nosuch+driver://u@h/db", "unsupported database URL scheme"),
        ("postgresql+psycopg2://u@h/db", "use postgresql+psycopg://"),
        ("sqlite://", "in-memory"),
        ("sqlite:///:memory:", "in-memory"),
    ],
)
def test_a_url_the_queue_cannot_use_is_refused_with_what_to_pass(url, says, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(QueueFileError) as e:
        FeedbackQueue(url)
    assert says in str(e.value) and "postgresql+psycopg://" in str(e.value)
    assert list(tmp_path.iterdir()) == []  # no folder named after the scheme, no file


def test_a_missing_driver_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, "psycopg", None)  # import psycopg now fails
    with pytest.raises(QueueFileError, match=r'pip install "trajectory-feedback\[postgres\]"'):
        FeedbackQueue("postgresql+psycopg://u@127.0.0.1/db")
    assert list(tmp_path.iterdir()) == []


def test_paths_and_sqlite_urls_are_files_and_passwords_never_shown(tmp_path):
    assert database(tmp_path / "a.sqlite") == tmp_path / "a.sqlite"
    assert database("runs/x/feedback.sqlite").as_posix() == "runs/x/feedback.sqlite"
    q = FeedbackQueue(f"sqlite:///{tmp_path}/b.sqlite")
    assert q.path == tmp_path / "b.sqlite" and q.path.exists() and q.short_name == "b.sqlite"
    assert describe("postgresql+psycopg://ada:s3cret@h:5432/db") == "postgresql+psycopg://ada:***@h:5432/db"


def test_an_unreachable_server_is_reported_at_once(tmp_path):
    import socket

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(QueueFileError, match=r"cannot open the queue database .*:\*\*\*@.*server is running"):
        FeedbackQueue(f"postgresql+psycopg://ada:s3cret@127.0.0.1:{port}/db")
    assert time.monotonic() - t0 < 10


def test_the_callback_takes_a_url_and_needs_a_checkpoint_path_for_it(postgres, tmp_path, monkeypatch):
    from rp_callback import TrajectoryFeedbackCallback

    monkeypatch.chdir(tmp_path)
    url = postgres.database()
    with pytest.raises(ValueError, match="checkpoint_path"):
        TrajectoryFeedbackCallback(db=url)
    cb = TrajectoryFeedbackCallback(db=url, checkpoint_path=tmp_path / "rp.pt")
    assert cb.queue is not None and cb.queue.path is None and cb.queue.dialect == "postgresql"
    with pytest.raises(QueueFileError, match="unsupported database URL scheme"):
        TrajectoryFeedbackCallback(db="mysql://u@h/db", checkpoint_path=tmp_path / "rp.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written but what was asked


def test_a_newer_or_foreign_database_is_refused_untouched(postgres):
    import psycopg

    newer, foreign, empty = postgres.database(), postgres.database(), postgres.database()
    FeedbackQueue(newer)
    plain = newer.replace("+psycopg", "")
    with psycopg.connect(plain, autocommit=True) as conn:
        conn.execute("UPDATE queue_schema SET version = 99")
    with pytest.raises(QueueFileError, match="newer version"):
        FeedbackQueue(newer)
    with psycopg.connect(foreign.replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute("CREATE TABLE runs (id integer)")
    with pytest.raises(QueueFileError, match="belongs to something else"):
        FeedbackQueue(foreign)
    with psycopg.connect(foreign.replace("+psycopg", ""), autocommit=True) as conn:
        tables = {r[0] for r in conn.execute("SELECT tablename FROM pg_tables WHERE schemaname = 'public'")}
    assert tables == {"runs"}
    with pytest.raises(FileNotFoundError, match="no queue in"):
        FeedbackQueue(empty, create=False)


def _fill(url: str) -> tuple[FeedbackQueue, int, list[int]]:
    queue = FeedbackQueue(url, reconnect_seconds=30)
    run = queue.ensure_run("r", env_id="FourRooms-v0", label_budget=20)
    return queue, run, queue.enqueue(run, random_four_rooms_windows(4), [0.0] * 4)


def test_connections_the_server_dropped_are_replaced_and_the_label_stored(postgres):
    url = postgres.database()
    queue, run, ids = _fill(url)
    name = url.rsplit("/", 1)[1]
    postgres.admin(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'")
    assert queue.label(ids[0], 7, "ada") > 0
    assert queue.counts(run)["labels"] == 1


def test_the_pages_single_statements_reconnect_when_the_server_dropped_their_connections(postgres):
    """Their engine lends connections without testing them first; a dropped one costs a retry."""
    url = postgres.database()
    queue, run, ids = _fill(url)
    queue.store_gif(ids[0], "k", b"GIF89a")
    assert queue.window_meta(ids[0], with_gif=True).gif == b"GIF89a"  # a connection in each pool
    name = url.rsplit("/", 1)[1]
    postgres.admin(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'")
    assert queue.next_window("ada") == ids[0]
    assert queue.window_meta(ids[0], with_gif=True).gif == b"GIF89a"
    assert queue.counts(run)["leased"] == 1


def test_a_label_waits_out_a_server_restart_and_is_stored_once(postgres):
    url = postgres.database()
    queue, run, ids = _fill(url)
    postgres.stop()
    restart = threading.Timer(1.5, postgres.resume)
    restart.start()
    try:
        t0 = time.monotonic()
        label_id = queue.label(ids[1], 4, "ada")  # reconnects and retries while the server is down
        assert time.monotonic() - t0 >= 1.0
    finally:
        restart.join()
    assert queue.label_of(ids[1]).id == label_id and queue.counts(run)["labels"] == 1


def test_a_server_that_stays_away_gives_a_clear_error_and_loses_nothing(postgres):
    url = postgres.database()
    queue, run, ids = _fill(url)
    queue.reconnect_seconds = 0.5
    postgres.stop()
    try:
        with pytest.raises(
            QueueUnavailableError, match="could not get it back within 0.5 s.*making it again is safe"
        ):
            queue.label(ids[2], 9, "ada")
    finally:
        postgres.resume()
    assert queue.label(ids[2], 9, "ada") > 0 and queue.counts(run)["labels"] == 1


def _lose_the_answer_once(monkeypatch, queue: FeedbackQueue, method: str) -> None:
    """The first attempt of ``method`` commits, then its connection drops before the answer comes back."""
    real = getattr(queue, method)
    calls = []

    def once(*args, **kwargs):
        result = real(*args, **kwargs)
        if not calls:
            calls.append(result)
            raise OperationalError("COMMIT", {}, Exception("server closed the connection unexpectedly"))
        return result

    monkeypatch.setattr(queue, method, once)


def test_a_retry_after_a_lost_answer_stores_nothing_twice(postgres, monkeypatch):
    url = postgres.database()
    queue, run, ids = _fill(url)
    _lose_the_answer_once(monkeypatch, queue, "_label_many")
    (label_id,) = queue.label_many([(ids[0], 6)], "ada")
    assert queue.label_of(ids[0]).id == label_id and queue.counts(run)["labels"] == 1
    _lose_the_answer_once(monkeypatch, queue, "_enqueue")
    more = queue.enqueue(run, random_four_rooms_windows(3, seed=1), [1.0] * 3)
    assert len(more) == 3 and queue.asked(run) == 7 and queue.counts(run)["pending"] == 6


def test_the_page_answers_503_while_the_server_stays_away_and_then_stores_the_label(postgres):
    from fastapi.testclient import TestClient

    from webui.app import create_app
    from webui.settings import Settings

    url = postgres.database()
    _, run, ids = _fill(url)
    app = create_app(Settings(db=url))
    app.state.queue.reconnect_seconds = 0.3
    with TestClient(app) as client:
        postgres.stop()
        try:
            res = client.post(f"/api/windows/{ids[0]}/label", json={"score": 3, "labeller": "ada"})
            assert res.status_code == 503 and res.headers["retry-after"] == "5"
            assert "making it again is safe" in res.json()["detail"] and "***" not in res.json()["detail"]
        finally:
            postgres.resume()
        res = client.post(f"/api/windows/{ids[0]}/label", json={"score": 3, "labeller": "ada"})
        assert res.status_code in (200, 201) and app.state.queue.counts(run)["labels"] == 1


def test_a_table_missing_from_a_queue_is_created_when_it_is_opened(postgres):
    """As on SQLite: a table added by a later release (here: gifs, dropped) is created on the next open."""
    import psycopg

    url = postgres.database()
    FeedbackQueue(url).engine.dispose()
    with psycopg.connect(url.replace("+psycopg", ""), autocommit=True) as conn:
        conn.execute("DROP TABLE gifs")
    queue = FeedbackQueue(url, create=False)
    run = queue.ensure_run("r", env_id="FourRooms-v0")
    (wid,) = queue.enqueue(run, random_four_rooms_windows(1), [0.0])
    queue.store_gif(wid, "k", b"GIF89a")
    assert queue.cached_gif(wid, "k") == b"GIF89a"
