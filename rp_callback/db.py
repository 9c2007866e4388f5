"""The one place an engine is made: SQLite in WAL mode, so a trainer and a web server share one file."""

from __future__ import annotations

import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import Engine
from sqlmodel import SQLModel, create_engine

from rp_callback.tables import SCHEMA_VERSION

BUSY_TIMEOUT_MS = 15_000


class QueueFileError(RuntimeError):
    """The queue file cannot be used as it is (not SQLite, a newer schema, not writable)."""


def make_engine(
    path: str | Path, create: bool = True, synchronous: str = "FULL", check: bool = True
) -> Engine:
    """Opens (and by default creates) the queue file at ``path``; checks it before touching it.

    Args:
        path: the SQLite file.
        create: create it if missing.
        synchronous: SQLite's ``synchronous`` for this engine's connections: "FULL" (each commit is on disk
            before it returns: labels) or "NORMAL" (in WAL mode, survives a process crash but maybe not a power
            cut: leases, enqueued windows, figures).
        check: check an existing file first (skip for a second engine on a file already checked).

    Raises:
        QueueFileError: the directory is not writable, the file is not a SQLite database, or it was written
            by a newer schema version. The file is left untouched in each case.
        FileNotFoundError: ``create=False`` and there is no file.
    """
    path = Path(path)
    if not path.exists():
        if not create:
            raise FileNotFoundError(
                f"no queue database at {path}; start a training run with db={str(path)!r} first"
            )
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # a probe of its own, so that processes creating the same file at once do not delete each other's
            tempfile.TemporaryFile(dir=path.parent).close()
        except OSError as e:
            raise QueueFileError(
                f"cannot create the queue database at {path}: {e}; pass a writable db path"
            ) from e
    elif check:
        _check_existing(path)
    engine = create_engine(
        f"sqlite:///{path}", connect_args={"timeout": BUSY_TIMEOUT_MS / 1000, "check_same_thread": False}
    )
    if synchronous not in ("FULL", "NORMAL"):
        raise ValueError(f"synchronous must be 'FULL' or 'NORMAL', got {synchronous!r}")
    event.listen(engine, "connect", lambda conn, rec: _on_connect(conn, rec, synchronous))
    _create_schema(engine)
    return engine


def _create_schema(engine: Engine) -> None:
    """Creates the missing tables and sets the schema version in one write transaction.

    A trainer and a web server often open a fresh file at the same moment. ``create_all`` checks for each
    table and then creates it; without a lock both processes can see a table missing and the second
    ``CREATE TABLE`` fails. ``BEGIN IMMEDIATE`` takes SQLite's write lock first (waiting up to the busy
    timeout), so one process creates the schema and the other finds it complete. A process killed midway
    leaves no partial schema, since the transaction never commits.
    """
    with engine.connect() as conn:
        conn.exec_driver_sql("BEGIN IMMEDIATE")
        SQLModel.metadata.create_all(conn)
        _migrate(conn)
        conn.exec_driver_sql(f"PRAGMA user_version = {SCHEMA_VERSION}")
        conn.commit()


# Schema 3: what the page replays a window with, and when a run finished.
ADDED_COLUMNS = {
    "runs": (("finished_at", "FLOAT"),),
    "windows": (
        ("render_kind", "VARCHAR NOT NULL DEFAULT ''"),
        ("context_states", "BLOB"),
        ("episode_step", "INTEGER"),
        ("episode_end", "BOOLEAN"),
    ),
    "gifs": (("legend", "VARCHAR NOT NULL DEFAULT ''"), ("context_frames", "INTEGER NOT NULL DEFAULT 0")),
}


def _migrate(conn: Any) -> None:
    """Brings a file of an older schema up to this one, inside ``_create_schema``'s transaction.

    Schema 1 had no ``runs.asked``: it is added and set to the windows each run has queued; nor
    ``windows.digest``: it is added empty (those windows are not recognised when seen again). Schema 2 had
    none of the columns the page replays a window with, nor ``runs.finished_at`` (``ADDED_COLUMNS``): they
    are added empty, and an older window's render states count as the env's own.
    """
    if "digest" not in {row[1] for row in conn.exec_driver_sql("PRAGMA table_info(windows)")}:
        conn.exec_driver_sql("ALTER TABLE windows ADD COLUMN digest VARCHAR")
        conn.exec_driver_sql("CREATE INDEX IF NOT EXISTS ix_windows_digest ON windows (digest)")
    columns = {row[1] for row in conn.exec_driver_sql("PRAGMA table_info(runs)")}
    if "asked" not in columns:
        conn.exec_driver_sql("ALTER TABLE runs ADD COLUMN asked INTEGER NOT NULL DEFAULT 0")
        conn.exec_driver_sql(
            "UPDATE runs SET asked = (SELECT count(*) FROM windows WHERE windows.run_id = runs.id)"
        )
    for table, new in ADDED_COLUMNS.items():
        have = {row[1] for row in conn.exec_driver_sql(f"PRAGMA table_info({table})")}
        for name, decl in new:
            if name not in have:
                conn.exec_driver_sql(f"ALTER TABLE {table} ADD COLUMN {name} {decl}")


def _on_connect(dbapi_conn: Any, _record: Any, synchronous: str = "FULL") -> None:
    cur = dbapi_conn.cursor()
    cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
    _set_wal(cur)
    cur.execute(f"PRAGMA synchronous={synchronous}")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


def _set_wal(cur: Any) -> None:
    """Switches the file to WAL, retrying while another process holds the lock the switch needs.

    On a fresh file several processes connect at once, and SQLite can answer the switch "database is
    locked" at once instead of waiting out the busy timeout (it declines to wait where waiting could
    deadlock). The retries stop at the same timeout.
    """
    deadline = time.monotonic() + BUSY_TIMEOUT_MS / 1000
    while True:
        try:
            cur.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _check_existing(path: Path) -> None:
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=BUSY_TIMEOUT_MS / 1000)
        try:
            version = con.execute("PRAGMA user_version").fetchone()[0]
            con.execute("SELECT name FROM sqlite_master LIMIT 1").fetchall()
            if con.execute("PRAGMA quick_check").fetchone()[0] != "ok":
                raise sqlite3.DatabaseError("integrity check failed")
        finally:
            con.close()
    except sqlite3.DatabaseError as e:
        raise QueueFileError(
            f"{path} is not a usable queue database ({e}); it is left as it is: move it away or pass another db path"
        ) from e
    if version > SCHEMA_VERSION:
        raise QueueFileError(
            f"{path} was written by a newer version of this package (schema {version}, this one reads up to "
            f"{SCHEMA_VERSION}); it is left untouched: upgrade the package or use another db path"
        )
