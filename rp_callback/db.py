"""The one place an engine is made: a SQLite file in WAL mode (a trainer and a web server share one file), or
a PostgreSQL server named by a SQLAlchemy URL (many trainers and web workers on many machines share one)."""

from __future__ import annotations

import re
import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Any

from sqlalchemy import event, inspect, text
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, NoSuchModuleError, OperationalError
from sqlmodel import SQLModel, create_engine

from rp_callback.tables import OPEN_WINDOW_INDEXES, SCHEMA_VERSION

BUSY_TIMEOUT_MS = 15_000
CACHE_KIB = 32_768  # SQLite's page cache per connection (its default is 2 MiB)
# SQLite copies its write-ahead log into the file (a checkpoint, two flushes to disk) once the log holds this
# many pages; its default of 1,000 pages (4 MiB) checkpointed every few batches of windows and about halved
# the enqueue rate of a large queue (benchmarks/queue_scale.py). After a checkpoint the log file is cut back
# to WAL_LIMIT_BYTES (it grows past it while a reader holds an older snapshot).
WAL_CHECKPOINT_PAGES = 16_384
WAL_LIMIT_BYTES = 64 * 2**20
CONNECT_TIMEOUT_S = 10  # a server that does not answer within this is reported, not waited on
SERVER_DRIVERS = {
    "postgresql": ("psycopg",)
}  # backend -> the drivers tested (SQLAlchemy 2.1's default first)
POSTGRES_EXTRA = 'pip install "trajectory-feedback[postgres]", or "psycopg[binary]"'
SCHEMA_TABLE = "queue_schema"  # a server's SQLite ``user_version``: one row, the schema version
SCHEMA_LOCK = 0x52505142  # the advisory lock key under which one process at a time creates the schema
_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")
_SUPPORTED = "pass a file path (runs/x/feedback.sqlite), sqlite:///path, or postgresql+psycopg://user:password@host:5432/db"


class QueueFileError(RuntimeError):
    """The queue database cannot be used as it is (not SQLite, a newer schema, not writable, an unknown URL
    scheme, a missing driver, a server that cannot be reached)."""


def is_url(db: str | Path) -> bool:
    """Whether ``db`` is a SQLAlchemy URL (``scheme://...``) rather than a file path."""
    return isinstance(db, str) and bool(_URL.match(db))


def database(db: str | Path) -> Path | URL:
    """Where a ``db=`` argument points: a SQLite file (a path, or a ``sqlite:///path`` URL) or a server URL.

    Raises:
        QueueFileError: a URL of a backend or driver this package does not support, an in-memory SQLite URL
            (it cannot be shared), or a supported driver that is not installed. The message says what to pass.
    """
    if not is_url(db):
        return Path(db)
    try:
        url = make_url(str(db))
    except ArgumentError as e:
        raise QueueFileError(f"{db!r} is not a database URL SQLAlchemy can read ({e}); {_SUPPORTED}") from e
    backend, shown = url.get_backend_name(), url.render_as_string(hide_password=True)
    if backend == "sqlite":
        if not url.database or url.database == ":memory:":
            raise QueueFileError(
                f"{shown} is an in-memory database, which no other process can see; {_SUPPORTED}"
            )
        return Path(url.database)
    drivers = SERVER_DRIVERS.get(backend)
    try:
        if drivers is None:
            raise NoSuchModuleError(backend)
        driver = url.get_driver_name()
    except NoSuchModuleError as e:
        hint = " (PostgreSQL's is postgresql://)" if backend == "postgres" else ""
        raise QueueFileError(
            f"unsupported database URL scheme {url.drivername!r} in {shown}{hint}; {_SUPPORTED}"
        ) from e
    if driver not in drivers:
        raise QueueFileError(
            f"the {driver} driver in {shown} is not supported; use {backend}+{drivers[0]}://... ({drivers[0]}: "
            f"{POSTGRES_EXTRA})"
        )
    try:
        url.get_dialect().import_dbapi()
    except ImportError as e:
        raise QueueFileError(
            f"{shown} needs the {driver} driver, which is not installed: {POSTGRES_EXTRA}"
        ) from e
    return url


def describe(db: str | Path) -> str:
    """``db`` as it can be shown in a message or a log: a URL's password hidden."""
    if is_url(db):
        try:
            return make_url(str(db)).render_as_string(hide_password=True)
        except ArgumentError:
            return "<an unreadable database URL>"
    return str(db)


def connection_lost(e: BaseException) -> bool:
    """Whether ``e`` says the connection to a database server failed or dropped (worth a reconnect and a
    retry), rather than that the statement was refused."""
    return isinstance(e, OperationalError) or (isinstance(e, DBAPIError) and e.connection_invalidated)


def make_engine(
    db: str | Path,
    create: bool = True,
    synchronous: str = "FULL",
    check: bool = True,
    autocommit: bool = False,
) -> Engine:
    """Opens (and by default creates) the queue at ``db``; checks it before touching it.

    Args:
        db: the SQLite file, or a server's SQLAlchemy URL (``postgresql+psycopg://user@host:5432/db``; the
            database must exist, its tables are created).
        create: create the file (or the server's tables) if missing.
        synchronous: "FULL" (each commit is on disk before it returns: labels) or "NORMAL" (survives a process
            crash, maybe not a power cut or a server crash: leases, enqueued windows, figures). SQLite's
            ``synchronous``; on a server, ``synchronous_commit`` on or off.
        check: check an existing database first (skip for a second engine on a database already checked).
        autocommit: on a server, an engine for single statements only: each statement commits by itself,
            and a connection is lent without a test first (no ``BEGIN``, ``COMMIT`` or ping: one round trip
            where there were four); its callers retry a lost connection themselves. Ignored for SQLite.

    Raises:
        QueueFileError: the directory is not writable, the file is not a SQLite database, it was written by a
            newer schema version, the URL is not supported, or the server cannot be reached. The database is
            left untouched in each case.
        FileNotFoundError: ``create=False`` and there is no queue yet.
    """
    if synchronous not in ("FULL", "NORMAL"):
        raise ValueError(f"synchronous must be 'FULL' or 'NORMAL', got {synchronous!r}")
    where = database(db)
    if isinstance(where, URL):
        return _server_engine(where, create, synchronous, check, autocommit)
    path = where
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
    event.listen(engine, "connect", lambda conn, rec: _on_connect(conn, rec, synchronous))
    _create_schema(engine)
    return engine


def _server_engine(url: URL, create: bool, synchronous: str, check: bool, autocommit: bool = False) -> Engine:
    """An engine on a database server; its pool tests a connection before lending it (``pool_pre_ping``), so
    a server restart costs a reconnect, not an error (``autocommit``: neither, see ``make_engine``)."""
    shown = url.render_as_string(hide_password=True)
    options: dict[str, Any] = {"isolation_level": "AUTOCOMMIT"} if autocommit else {"pool_pre_ping": True}
    engine = create_engine(url, connect_args={"connect_timeout": CONNECT_TIMEOUT_S}, **options)
    if synchronous == "NORMAL":
        event.listen(engine, "connect", _commit_without_flush)
    if check:
        try:
            with engine.begin() as conn:
                _server_schema(conn, shown, create)
        except OperationalError as e:
            engine.dispose()
            reason = str(e.orig).strip().splitlines()[0] if e.orig is not None else str(e)
            raise QueueFileError(
                f"cannot open the queue database {shown}: {reason}; check the URL, that the server is "
                "running and reachable, and that the database exists (createdb NAME)"
            ) from e
        except BaseException:
            engine.dispose()
            raise
    return engine


def _commit_without_flush(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("SET synchronous_commit TO off")
    cur.close()
    dbapi_conn.commit()


def _server_schema(conn: Any, shown: str, create: bool) -> None:
    """Checks the server's schema version and creates the missing tables, one process at a time.

    The advisory lock is the server's ``BEGIN IMMEDIATE``: processes opening a fresh database at once wait
    for each other, and one creates the schema. Every table is created in this transaction, so a process
    killed midway leaves none.
    """
    conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": SCHEMA_LOCK})
    seen = inspect(conn)
    version = (
        conn.execute(text(f"SELECT max(version) FROM {SCHEMA_TABLE}")).scalar_one()
        if seen.has_table(SCHEMA_TABLE)
        else None
    )
    if version is not None and version > SCHEMA_VERSION:
        raise QueueFileError(
            f"{shown} was written by a newer version of this package (schema {version}, this one reads up to "
            f"{SCHEMA_VERSION}); it is left untouched: upgrade the package or use another database"
        )
    has_queue = seen.has_table("runs")
    if has_queue and version is None:
        raise QueueFileError(
            f"{shown} has a table named runs but no {SCHEMA_TABLE}: it belongs to something else; it is left "
            "untouched: give the queue a database of its own (createdb NAME)"
        )
    if not has_queue and not create:
        raise FileNotFoundError(f"no queue in {shown}; start a training run with db={shown!r} first")
    SQLModel.metadata.create_all(conn)  # on every open, as on SQLite: a table added since is created
    _add_indexes(conn)
    if version != SCHEMA_VERSION:
        conn.execute(text(f"CREATE TABLE IF NOT EXISTS {SCHEMA_TABLE} (version INTEGER NOT NULL)"))
        conn.execute(text(f"DELETE FROM {SCHEMA_TABLE}"))
        conn.execute(text(f"INSERT INTO {SCHEMA_TABLE} (version) VALUES (:v)"), {"v": SCHEMA_VERSION})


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
    _add_indexes(conn)


def _add_indexes(conn: Any) -> None:
    """Indexes a queue of an earlier release lacks; they change no table, so no schema version either."""
    for index in OPEN_WINDOW_INDEXES:
        index.create(conn, checkfirst=True)


def _on_connect(dbapi_conn: Any, _record: Any, synchronous: str = "FULL") -> None:
    cur = dbapi_conn.cursor()
    cur.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
    _set_wal(cur)
    cur.execute(f"PRAGMA synchronous={synchronous}")
    cur.execute(f"PRAGMA cache_size=-{CACHE_KIB}")  # a large queue's indexes stay in memory as it grows
    cur.execute(f"PRAGMA wal_autocheckpoint={WAL_CHECKPOINT_PAGES}")
    cur.execute(f"PRAGMA journal_size_limit={WAL_LIMIT_BYTES}")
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
