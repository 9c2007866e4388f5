import sqlite3
import time

import numpy as np
import pytest
from conftest import random_four_rooms_windows

from rp_callback.db import QueueFileError
from rp_callback.queue import (
    AlreadyLabelledError,
    FeedbackQueue,
    InvalidScoreError,
    UnknownWindowError,
    from_npy,
    to_npy,
)
from rp_callback.window import Window


@pytest.fixture
def queue(db_url):
    """A fresh queue, once on a SQLite file and once on the PostgreSQL server (``conftest.db_url``)."""
    return FeedbackQueue(db_url)


def _fill(queue, n=5):
    run = queue.ensure_run("r", env_id="FourRooms-v0", label_budget=10)
    windows = random_four_rooms_windows(n)
    ids = queue.enqueue(run, windows, priorities=list(range(n)))
    return run, windows, ids


def test_array_round_trip_is_exact(queue):
    rng = np.random.default_rng(0)
    w = Window(
        obs=rng.normal(size=(10, 11)).astype(np.float32),
        actions=rng.uniform(-1, 1, (10, 3)).astype(np.float32),
        next_obs=rng.normal(size=(10, 11)).astype(np.float32),
        mask=np.arange(10) < 7,
        render_states=rng.normal(size=(10, 12)),
        truth=rng.normal(size=10),
        env_index=3,
        start_step=1234,
    )
    run = queue.ensure_run("exact")
    (wid,) = queue.enqueue(run, [w], [0.5])
    back = queue.window(wid)
    for k in ("obs", "actions", "next_obs", "mask", "render_states", "truth"):
        a, b = getattr(w, k), getattr(back, k)
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    assert (back.env_index, back.start_step) == (3, 1234)


def test_npy_bytes_are_what_np_save_writes():
    import io

    rng = np.random.default_rng(1)
    arrays = [
        rng.normal(size=(10, 4)).astype(np.float32),
        np.arange(10),
        np.arange(10) < 3,
        rng.normal(size=(2, 3, 4)).astype(">f8"),  # big-endian keeps its byte order
        np.zeros((0, 5)),
        np.asfortranarray(rng.normal(size=(3, 4))),
        np.zeros(2, dtype=[("a", "<i4"), ("b", "<f8")]),
    ]
    for a in arrays:
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
        assert to_npy(a) == buf.getvalue() and np.array_equal(from_npy(to_npy(a)), a), a.dtype


def test_npy_is_read_as_np_load_reads_it_without_parsing_python(monkeypatch):
    """The web server reads windows in several threads at once; on CPython 3.11 before 3.11.8 two threads
    parsing Python at once can fail one with a spurious SystemError, so plain arrays are read without
    ``np.load``'s ``ast.literal_eval`` of the header (every dtype, order and ``.npy`` version np.save writes)."""
    import ast
    import io

    rng = np.random.default_rng(2)
    arrays = [
        rng.normal(size=(10, 4)).astype(np.float32),
        np.float64(3.5),  # 0-d
        np.arange(7, dtype=np.int16),
        np.arange(10) < 3,
        rng.integers(0, 255, size=(2, 8, 8, 3), dtype=np.uint8),
        rng.normal(size=(2, 3, 4)).astype(">f8"),
        np.zeros((0, 5)),
        np.asfortranarray(rng.normal(size=(3, 4, 2))),  # np.save keeps Fortran order
        np.array(["ab", "c"]),
        np.array([1, 2], dtype="datetime64[s]"),
    ]
    written = []
    for a in arrays:
        buf = io.BytesIO()
        np.save(buf, a, allow_pickle=False)
        written.append(buf.getvalue())
    written.append(to_npy(arrays[0]))
    written.append(  # a version 2.0 header (np.save writes it for headers over 65535 bytes)
        written[0][:6] + b"\x02\x00" + len(written[0][10:128]).to_bytes(4, "little") + written[0][10:]
    )
    expected = [np.load(io.BytesIO(b), allow_pickle=False) for b in written]

    def no_parsing(*args, **kwargs):
        raise AssertionError("ast.parse called")

    monkeypatch.setattr(ast, "parse", no_parsing)
    for b, want in zip(written, expected, strict=True):
        got = from_npy(b)
        assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want), want
        assert got.flags.writeable and got.flags.f_contiguous == want.flags.f_contiguous
    with pytest.raises(ValueError, match="EOF"):
        from_npy(written[0][:-4])  # truncated, as np.load refuses it
    with pytest.raises(ValueError, match="magic"):
        from_npy(b"junk")
    monkeypatch.undo()
    record = np.zeros(2, dtype=[("a", "<i4"), ("b", "<f8")])  # structured: np.load reads the header
    assert np.array_equal(from_npy(to_npy(record)), record)


def test_npy_never_unpickles():
    with pytest.raises(ValueError):
        from_npy(to_npy(np.array([{"a": 1}], dtype=object)))


def test_enqueue_returns_ids_in_order_and_counts(queue):
    run, windows, ids = _fill(queue, 5)
    assert ids == sorted(ids) and len(set(ids)) == 5
    assert queue.window(ids[2]).start_step == windows[2].start_step
    assert queue.counts(run)["pending"] == 5 and queue.counts(run)["labels"] == 0
    assert queue.ensure_run("r") == run  # a resumed run finds its own


def test_lease_highest_priority_first_and_expiry(queue):
    run, _, ids = _fill(queue, 3)
    a = queue.next_window("alice", lease_seconds=60)
    b = queue.next_window("bob", lease_seconds=0.05)
    assert a == ids[2] and b == ids[1]
    assert queue.next_window("alice", lease_seconds=60) == a  # alice's own lease comes back to her
    time.sleep(0.1)
    assert queue.next_window("carol", lease_seconds=60) == b  # bob's lease expired
    assert queue.next_window("dave", lease_seconds=60) == ids[0]
    assert queue.next_window("erin", lease_seconds=60) is None


def test_labels_validated_durable_and_once(queue, db_url):
    run, windows, ids = _fill(queue, 3)
    lid = queue.label(ids[0], 7, "alice", seconds=2.5)
    with pytest.raises(AlreadyLabelledError):
        queue.label(ids[0], 3, "bob")
    with pytest.raises(UnknownWindowError):
        queue.label(10_000, 5, "bob")
    for bad in (0, 11, float("nan"), "7", None, True):
        with pytest.raises(InvalidScoreError):
            queue.label(ids[1], bad, "bob")
    queue.label(ids[1], 5.5, "bob")
    queue.skip(ids[2], "carol")
    got = queue.labels_since(0, run)
    assert [(g.window_id, g.score) for g in got] == [(ids[0], 7.0), (ids[1], 5.5)]
    assert got[0].label_id == lid and np.array_equal(got[0].window.obs, windows[0].obs)
    assert queue.labels_since(lid, run)[0].window_id == ids[1]
    assert queue.latest_label_id(run) == got[-1].label_id == queue.latest_label_id()
    assert queue.latest_label_id(queue.ensure_run("other")) == 0  # per run; 0 when it has none
    assert queue.counts(run) == {
        "pending": 0,
        "leased": 0,
        "labelled": 2,
        "skipped": 1,
        "expired": 0,
        "labels": 2,
    }
    # another connection (another process) sees the label at once
    other = FeedbackQueue(db_url, create=False)
    stored = other.label_of(ids[0])
    assert (stored.score, stored.labeller, stored.seconds) == (7.0, "alice", 2.5)
    if queue.path is not None:
        assert sqlite3.connect(queue.path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_label_many_is_all_or_nothing(queue):
    run, _, ids = _fill(queue, 3)
    with pytest.raises(UnknownWindowError):
        queue.label_many([(ids[0], 5), (99_999, 5)], "sim")
    assert queue.counts(run)["labels"] == 0
    assert queue.window_row(ids[0]).status == "pending"


def test_priorities_metrics_and_expiry(queue):
    run, _, ids = _fill(queue, 3)
    queue.update_priorities(ids, [5.0, 1.0, 0.0])
    assert queue.next_window("a") == ids[0]
    queue.expire([ids[1]])
    assert queue.window_row(ids[1]).status == "expired"
    queue.record_figures(run, 100, {"rp_val_loss": 0.5, "nan": float("nan")})
    queue.record_figures(run, 200, {"rp_val_loss": 0.25})
    assert queue.latest_figures(run) == {"rp_val_loss": 0.25}


def test_unwritable_newer_and_corrupt_files_are_refused_untouched(tmp_path):
    with pytest.raises(QueueFileError, match="writable"):
        FeedbackQueue("/proc/no/such/dir/q.sqlite")
    newer = tmp_path / "newer.sqlite"
    con = sqlite3.connect(newer)
    con.execute("PRAGMA user_version = 99")
    con.close()
    before = newer.read_bytes()
    with pytest.raises(QueueFileError, match="newer version"):
        FeedbackQueue(newer)
    assert newer.read_bytes() == before
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not a database" * 100)
    with pytest.raises(QueueFileError, match="not a usable queue"):
        FeedbackQueue(junk)
    assert junk.read_bytes() == b"this is not a database" * 100
    with pytest.raises(FileNotFoundError, match="no queue database"):
        FeedbackQueue(tmp_path / "absent.sqlite", create=False)


def test_labels_commit_with_a_full_sync_and_leases_without(queue):
    from sqlalchemy import text

    sync, labels, leases = (
        ("PRAGMA synchronous", 2, 1)  # FULL, NORMAL
        if queue.path is not None
        else ("SHOW synchronous_commit", "on", "off")
    )
    with queue.engine.connect() as conn:
        assert conn.execute(text(sync)).scalar_one() == labels
    with queue.fast_engine.connect() as conn:
        assert conn.execute(text(sync)).scalar_one() == leases


def test_a_lease_is_one_statement_and_a_windows_details_come_with_its_gif_in_one_read(queue):
    """The page's hot path: whether the labeller's lease is renewed or a new window leased, one statement;
    on a server, with no transaction or ping around it."""
    from sqlalchemy import event, text

    run, _, ids = _fill(queue, 3)
    statements = []
    event.listen(queue.single_engine, "before_cursor_execute", lambda *a: statements.append(a[2]))
    a = queue.next_window("alice")
    assert queue.next_window("alice") == a == ids[2]  # her own lease, renewed
    assert queue.next_window("bob", exclude=[ids[1]]) == ids[0]
    assert len(statements) == 3 and all(s.startswith("UPDATE windows") for s in statements)
    if queue.path is None:
        with queue.single_engine.connect() as conn:
            assert conn.connection.dbapi_connection.autocommit  # no BEGIN, no COMMIT
            assert conn.execute(text("SHOW synchronous_commit")).scalar_one() == "off"
    queue.store_gif(ids[1], "k", b"GIF89a")
    assert queue.window_meta(ids[1], with_gif=True).gif == b"GIF89a"
    assert queue.window_meta(ids[1]).gif is None and queue.window_meta(ids[1]).gif_key == "k"
    assert queue.window_meta(ids[0], with_gif=True).gif is None  # none built yet
    assert queue.window_meta(10_000, with_gif=True) is None


def test_a_label_commit_finds_the_log_of_other_writes_already_on_disk(tmp_path, monkeypatch):
    """Leases, windows and GIFs commit without a flush; the log they leave is flushed before a label's
    transaction, not inside it (where the file's one write lock is held)."""
    import os

    queue = FeedbackQueue(tmp_path / "q.sqlite")
    _, _, ids = _fill(queue, 2)
    flushed = []
    real = os.fsync
    monkeypatch.setattr(
        os, "fsync", lambda fd: flushed.append(os.readlink(f"/proc/self/fd/{fd}")) or real(fd)
    )
    queue.label(ids[0], 5, "ada")
    assert flushed and flushed[0] == f"{tmp_path / 'q.sqlite'}-wal"
    assert queue.label_of(ids[0]).score == 5


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_processes_opening_a_fresh_file_at_once_all_get_the_schema(tmp_path, backend, request):
    """A trainer and a web server often create the queue at the same moment; neither may fail."""
    import subprocess
    import sys

    code = (
        "import pathlib, sys, time\n"
        "from rp_callback.queue import FeedbackQueue\n"
        "pathlib.Path(sys.argv[2]).touch()\n"
        "go = pathlib.Path(sys.argv[3])\n"
        "while not go.exists(): time.sleep(0.001)\n"  # not a spin: on 2 cores it starves the others' imports
        "FeedbackQueue(sys.argv[1]).ensure_run('r', env_id='FourRooms-v0', label_budget=1)\n"
    )
    n = 6 if backend == "sqlite" else 4  # a server round: one fresh database
    ready = [tmp_path / f"ready{i}" for i in range(n)]
    procs = []
    for rnd in range(2 if backend == "sqlite" else 1):
        go = tmp_path / f"go{rnd}"
        path = (
            str(tmp_path / f"q{rnd}.sqlite")
            if backend == "sqlite"
            else request.getfixturevalue("postgres").database()
        )
        for r in ready:
            r.unlink(missing_ok=True)
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", code, str(path), str(ready[i]), str(go)], stderr=subprocess.PIPE
            )
            for i in range(n)
        ]
        deadline = time.monotonic() + 120
        while not all(r.exists() for r in ready) and time.monotonic() < deadline:
            time.sleep(0.01)
        go.touch()
        for p in procs:
            _, err = p.communicate(timeout=60)
            assert p.returncode == 0, err.decode()[-1500:]
        assert len(FeedbackQueue(path).runs()) == 1


def test_switching_to_wal_retries_while_another_process_holds_the_lock():
    """SQLite may answer the switch to WAL 'database is locked' at once; the connection retries, and other
    errors still surface."""
    import sqlite3

    from rp_callback.db import _set_wal

    class Cursor:
        def __init__(self, errors):
            self.errors, self.calls = list(errors), 0

        def execute(self, sql):
            self.calls += 1
            if self.errors:
                raise self.errors.pop(0)

    locked = sqlite3.OperationalError("database is locked")
    cur = Cursor([locked, locked])
    _set_wal(cur)
    assert cur.calls == 3
    with pytest.raises(sqlite3.OperationalError, match="disk I/O"):
        _set_wal(Cursor([sqlite3.OperationalError("disk I/O error")]))


def test_a_run_name_is_created_once_and_its_budget_is_enforced_in_the_queue(queue):
    from rp_callback.queue import RunExistsError, UnknownRunError

    run = queue.create_run("r", label_budget=7)
    with pytest.raises(RunExistsError):
        queue.create_run("r")
    assert queue.ensure_run("r") == run and queue.run("r").label_budget == 7
    assert (queue.run_by_id(run).name, queue.run_by_id(run).label_budget) == ("r", 7)
    with pytest.raises(UnknownRunError, match="no run with id 999"):
        queue.run_by_id(999)
    windows = random_four_rooms_windows(5)
    assert len(queue.enqueue(run, windows, [0.0] * 5)) == 5
    ids = queue.enqueue(run, windows, [1.0, 2.0, 3.0, 4.0, 5.0])
    assert len(ids) == 2 and queue.asked(run) == 7  # the first two given, then the budget is spent
    assert queue.enqueue(run, windows, [0.0] * 5) == [] and queue.counts(run)["pending"] == 7
    with pytest.raises(UnknownRunError):
        queue.enqueue(999, windows, [0.0] * 5)


def test_concurrent_labellers_each_get_a_window_of_their_own(queue, db_url):
    """Leases are taken atomically: labellers asking at the same instant, each with a connection of their own
    (as web workers and processes are), never get the same window, and every window goes to someone."""
    import threading

    run = queue.ensure_run("r", env_id="FourRooms-v0")
    ids = queue.enqueue(run, random_four_rooms_windows(24), priorities=[0.0] * 24)
    queues = [FeedbackQueue(db_url, create=False) for _ in range(6)]
    got: list[int] = []
    start = threading.Barrier(len(queues))

    def labeller(q, who):
        start.wait()
        for _ in range(4):
            got.append(q.next_window(f"{who}-{_}", lease_seconds=60))

    threads = [threading.Thread(target=labeller, args=(q, f"l{i}")) for i, q in enumerate(queues)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert sorted(got) == sorted(ids)
    assert queue.next_window("late") is None


def test_trainers_of_one_run_never_queue_more_than_its_budget_together(queue, db_url):
    import threading

    run = queue.create_run("shared", label_budget=17)
    queues = [FeedbackQueue(db_url, create=False) for _ in range(5)]
    start = threading.Barrier(len(queues))
    added: list[int] = []

    def trainer(q, seed):
        start.wait()
        for k in range(3):
            added.extend(q.enqueue(run, random_four_rooms_windows(2, seed=seed * 10 + k), [0.0, 0.0]))

    threads = [threading.Thread(target=trainer, args=(q, i)) for i, q in enumerate(queues)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(added) == len(set(added)) == 17 == queue.asked(run) == queue.counts(run)["pending"]


def test_a_schema_1_file_gets_each_runs_spent_budget(tmp_path):
    path = tmp_path / "old.sqlite"
    queue = FeedbackQueue(path)
    run = queue.ensure_run("r", label_budget=10)
    queue.enqueue(run, random_four_rooms_windows(4), [0.0] * 4)
    queue.dispose()
    con = sqlite3.connect(path)
    con.execute("ALTER TABLE runs DROP COLUMN asked")  # as schema 1 wrote it
    con.execute("DROP INDEX IF EXISTS ix_windows_digest")  # schema 1 had the column and its index
    con.execute("ALTER TABLE windows DROP COLUMN digest")
    con.execute("PRAGMA user_version = 1")
    con.commit()
    con.close()
    reopened = FeedbackQueue(path)
    assert reopened.asked(run) == 4 and reopened.digests(run) == set()  # old windows have no digest
    assert len(reopened.enqueue(run, random_four_rooms_windows(8), [0.0] * 8)) == 6


def test_labels_given_since_counts_each_runs_recent_labels(queue):
    run, _, ids = _fill(queue, 3)
    other = queue.ensure_run("other")
    (theirs,) = queue.enqueue(other, random_four_rooms_windows(1), [0.0])
    assert queue.labels_given_since(0.0) == (0, None)
    before = time.time()
    queue.label(ids[0], 5, "ada")
    queue.label(ids[1], 6, "ada")
    queue.label(theirs, 7, "bob")
    n, first = queue.labels_given_since(before, run)
    assert n == 2 and first is not None and before <= first <= time.time()
    assert queue.labels_given_since(before)[0] == 3 and queue.labels_given_since(time.time() + 1) == (0, None)
