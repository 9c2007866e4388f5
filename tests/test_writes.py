"""The web app's write lock: one writer at a time, across the processes that serve one SQLite file."""

from __future__ import annotations

import multiprocessing
import threading
import time

from webui.writes import LOCK_SUFFIX, WriteLock


def _hold(path: str, held: multiprocessing.synchronize.Event, seconds: float) -> None:
    from pathlib import Path

    with WriteLock(Path(path)):
        held.set()
        time.sleep(seconds)


def test_a_sqlite_files_writers_wait_for_each_other_across_processes(tmp_path):
    db = tmp_path / "q.sqlite"
    context = multiprocessing.get_context("spawn")
    held = context.Event()
    other = context.Process(target=_hold, args=(str(db), held, 0.6))
    other.start()
    try:
        assert held.wait(30)
        lock = WriteLock(db)
        t0 = time.monotonic()
        with lock:  # waits for the other process to let go
            waited = time.monotonic() - t0
        lock.close()
    finally:
        other.join(30)
    assert waited > 0.3 and other.exitcode == 0
    assert (tmp_path / f"q.sqlite{LOCK_SUFFIX}").exists()


def _most_inside(lock: WriteLock) -> int:
    """The most threads (of 4) ever inside ``lock`` at once."""
    inside, most = [0], [0]

    def write() -> None:
        for _ in range(50):
            with lock:
                inside[0] += 1
                most[0] = max(most[0], inside[0])
                time.sleep(0.0005)
                inside[0] -= 1

    threads = [threading.Thread(target=write) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lock.close()
    return most[0]


def test_threads_of_one_process_take_the_lock_one_at_a_time(tmp_path):
    assert _most_inside(WriteLock(tmp_path / "q.sqlite")) == 1
    assert _most_inside(WriteLock(None)) == 1  # a database server's queue: the thread lock alone


def test_an_error_inside_lets_the_lock_go(tmp_path):
    lock = WriteLock(tmp_path / "q.sqlite")
    try:
        with lock:
            raise RuntimeError("a write failed")
    except RuntimeError:
        pass
    with lock:  # not held any more, by this thread or the file
        pass
    lock.close()
