"""The queue between trainers and their scorers (simulated, or people in the browser): a SQLite file, or a
PostgreSQL database that many trainers and web workers share.

Every write that others rely on is a single atomic statement or one short transaction whose first statement
writes (locks the row it reads), so concurrent processes never see half a label and never hand one window to
two labellers. On a server, a lost connection is retried for ``reconnect_seconds`` without storing anything
twice (``_retrying``), then reported as ``QueueUnavailableError``.
"""

from __future__ import annotations

import functools
import io
import json
import math
import os
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import numpy as np
from sqlalchemy import bindparam, func, insert, text
from sqlalchemy.dialects.postgresql import insert as postgresql_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, IntegrityError
from sqlmodel import Session, col, select

from rp_callback import codec
from rp_callback.config import SCORE_HIGH, SCORE_LOW
from rp_callback.db import connection_lost, database, describe, make_engine
from rp_callback.faults import crash_point
from rp_callback.tables import FigureRow, GifRow, LabelRow, RunRow, SkipRow, WindowRow
from rp_callback.window import Window

_LATEST_LABEL_SQL = f"SELECT max(id) FROM {LabelRow.__tablename__}"  # see FeedbackQueue.latest_label_id
T = TypeVar("T")
P = ParamSpec("P")


class UnknownWindowError(KeyError):
    """No window with that id."""


class UnknownRunError(KeyError):
    """No run with that id."""


class RunExistsError(ValueError):
    """A run of that name is already in the queue."""


class AlreadyLabelledError(ValueError):
    """The window already holds a score (one score per window)."""


class InvalidScoreError(ValueError):
    """A score outside 1..10 or not a finite number."""


class QueueUnavailableError(RuntimeError):
    """The database server could not be reached for ``reconnect_seconds``; the call stored nothing it could
    not repeat, so making it again once the server is back is safe."""


@dataclass(frozen=True)
class ScoredWindow:
    """A label read back from the queue: its id (for ``labels_since``), the window, the 1..10 score and who
    gave it."""

    label_id: int
    window_id: int
    score: float
    window: Window
    labeller: str = ""


@dataclass(frozen=True)
class WindowMeta:
    """What the page needs to know about a window to draw and show it (never its truth).

    ``env_id`` is the window's, or else its run's; ``render_kind`` as stored ("": the env's own states);
    ``gif_*`` describe the cached GIF, if one was stored (``store_gif``).
    """

    run_id: int
    run: str
    length: int
    lease_expires: float | None
    env_id: str
    render_kind: str
    has_render_states: bool
    episode_step: int | None
    episode_end: bool | None
    gif_key: str | None
    gif_legend: str
    gif_context_frames: int
    gif: bytes | None = None  # the cached GIF itself, when asked for (``window_meta(with_gif=True)``)


@dataclass(frozen=True)
class ReplayArrays:
    """A window's arrays a renderer draws from (``Window``'s shapes; no truth)."""

    render_states: np.ndarray | None
    mask: np.ndarray
    actions: np.ndarray
    obs: np.ndarray
    next_obs: np.ndarray
    context_states: np.ndarray | None


_META_SQL = (
    "SELECT w.run_id, r.name, w.length, w.lease_expires, w.env_id, r.env_id, w.render_kind, "
    "w.render_states IS NOT NULL, w.episode_step, w.episode_end, g.key, g.legend, g.context_frames{} "
    "FROM windows AS w JOIN runs AS r ON r.id = w.run_id LEFT JOIN gifs AS g ON g.window_id = w.id "
    "WHERE w.id = :id"
)
_WINDOW_META = text(_META_SQL.format(""))
_WINDOW_META_GIF = text(_META_SQL.format(", g.gif"))  # one read where a lease would make two
_CACHED_GIF = text("SELECT gif FROM gifs WHERE window_id = :id AND key = :key")
_REPLAY_ARRAYS = text(
    "SELECT render_states, mask, actions, obs, next_obs, context_states FROM windows WHERE id = :id"
)


def _reconnecting(method: Callable[P, T]) -> Callable[P, T]:
    """A queue method that is safe to repeat whole, retried as ``FeedbackQueue._retrying`` says."""

    @functools.wraps(method)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> T:
        queue = args[0]
        assert isinstance(queue, FeedbackQueue)
        return queue._retrying(lambda _attempt: method(*args, **kwargs))

    return wrapper


def to_npy(x: np.ndarray) -> bytes:
    """An array as ``.npy`` bytes, the same bytes as ``np.save`` writes.

    A trainer stores six arrays per window, and ``np.save`` spends most of its time building the same header
    again for every array of one dtype and shape: the header is built once per (dtype, shape) instead.
    """
    x = np.ascontiguousarray(x)
    if x.dtype.hasobject or x.dtype.fields is not None:  # np.save refuses (object) or handles (records) them
        buf = io.BytesIO()
        np.save(buf, x, allow_pickle=False)
        return buf.getvalue()
    return _npy_header(x.dtype.str, x.shape) + x.tobytes()


@functools.lru_cache(maxsize=256)
def _npy_header(dtype: str, shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    empty = np.zeros(shape, dtype=dtype)
    np.save(buf, empty, allow_pickle=False)
    return buf.getvalue()[: len(buf.getvalue()) - empty.nbytes]


def obs_bytes(x: np.ndarray, reference: np.ndarray | None = None) -> bytes:
    """A window's observations as stored: image windows compressed (``rp_callback.codec``; the next
    observations against the observations, whose planes they repeat), everything else ``.npy``."""
    return codec.encode(x, reference) if codec.compressible(x) else to_npy(x)


def obs_arrays(obs: bytes, next_obs: bytes) -> tuple[np.ndarray, np.ndarray]:
    """``obs_bytes``' observations and next observations back to arrays, exactly."""
    o = codec.decode(obs)
    return o, codec.decode(next_obs, reference=o)


def from_npy(b: bytes) -> np.ndarray:
    """``.npy`` bytes back to an array; object arrays are refused (never unpickled). Read by
    ``codec.read_npy``, which parses no Python, so the web server's threads may read at once."""
    return codec.read_npy(b)


def validate_score(score: Any) -> float:
    """Returns the score as float, or raises InvalidScoreError saying what is accepted."""
    if isinstance(score, bool) or not isinstance(score, (int, float, np.integer, np.floating)):
        raise InvalidScoreError(f"score must be a number from 1 to 10, got {score!r}")
    s = float(score)
    if not math.isfinite(s) or not SCORE_LOW <= s <= SCORE_HIGH:
        raise InvalidScoreError(f"score must be a number from 1 to 10, got {score!r}")
    return s


class FeedbackQueue:
    """Windows waiting for scores, and the scores, in one database (created if missing).

    Args:
        db: a SQLite file, or a server's SQLAlchemy URL (``postgresql+psycopg://user:password@host/db``); the
            trainers and the web server open the same one.
        create: create the file (or the server's tables) if missing (the web server may open with
            ``create=False``).
        reconnect_seconds: on a server, how long a call whose connection failed or dropped keeps
            reconnecting and retrying before it raises ``QueueUnavailableError``.

    Raises:
        rp_callback.db.QueueFileError: ``db`` cannot be used (see ``rp_callback.db.make_engine``).
    """

    def __init__(self, db: str | Path, create: bool = True, reconnect_seconds: float = 30.0) -> None:
        where = database(db)
        self.path: Path | None = where if isinstance(where, Path) else None  # the SQLite file, if one
        self.where = str(where) if self.path is not None else describe(str(db))  # for messages: no password
        self.reconnect_seconds = reconnect_seconds
        target = self.path if self.path is not None else str(db)
        self.engine: Engine = make_engine(target, create=create)  # labels: on disk before acknowledged
        # Leases, enqueued windows and figures can be redone, so they skip the per-commit disk flush.
        self.fast_engine: Engine = make_engine(target, synchronous="NORMAL", check=False)
        # The labelling page's single statements (a lease, a window's details, a GIF): on a server, one round
        # trip each, with no transaction around it (``make_engine``'s ``autocommit``); on SQLite, the engines
        # above, whose transactions are local calls.
        self.single_engine: Engine = (
            make_engine(target, synchronous="NORMAL", check=False, autocommit=True)
            if self.path is None
            else self.fast_engine
        )
        self._reads = self.engine if self.path is not None else self.single_engine
        self.dialect = self.engine.dialect.name  # "sqlite" or "postgresql"
        self._lease_statements: dict[tuple[bool, bool], Any] = {}

    @property
    def short_name(self) -> str:
        """The queue as the page names it: the file's name, or a server database's name and host."""
        if self.path is not None:
            return self.path.name
        url = self.engine.url
        return f"{url.database} on {url.host or 'localhost'}"

    def __repr__(self) -> str:
        return f"FeedbackQueue({self.where!r})"

    @property
    def engines(self) -> list[Engine]:
        """The queue's engines, each once (on SQLite ``single_engine`` is ``fast_engine``)."""
        return list({id(e): e for e in (self.engine, self.fast_engine, self.single_engine)}.values())

    def dispose(self) -> None:
        """Closes the pooled connections of every engine (a SQLite file's WAL is checkpointed as the last one
        closes); the queue opens new ones if used again."""
        for engine in self.engines:
            engine.dispose()

    def _retrying(self, attempt: Callable[[int], T]) -> T:
        """Runs ``attempt(0)``, and on a server ``attempt(1)``, ``attempt(2)``... while the connection is lost,
        for up to ``reconnect_seconds``. Each attempt is one transaction: a lost one either committed or left
        nothing, and an attempt after the first checks which (``enqueue``, ``label_many``). SQLite waits out
        its own locks (the busy timeout) and is not retried here."""
        if self.path is not None:
            return attempt(0)
        deadline, pause, n = time.monotonic() + self.reconnect_seconds, 0.05, 0
        while True:
            try:
                return attempt(n)
            except DBAPIError as e:
                if not connection_lost(e):
                    raise
                if time.monotonic() + pause > deadline:
                    raise QueueUnavailableError(
                        f"lost the connection to the queue database {self.where} and could not get it back "
                        f"within {self.reconnect_seconds:g} s ({str(e.orig or e).strip().splitlines()[0]}); "
                        "check that the server is running and reachable. Whatever this call did was stored "
                        "once or not at all, so making it again is safe"
                    ) from e
            time.sleep(pause)
            pause, n = min(2.0, pause * 2), n + 1

    # --- runs ----------------------------------------------------------------------------------------------
    def ensure_run(
        self,
        name: str,
        env_id: str = "",
        label_budget: int | None = None,
        config: dict[str, Any] | None = None,
    ) -> int:
        """The id of run ``name``, created if new (a resumed run finds its own, as stored)."""
        try:
            return self.create_run(name, env_id, label_budget, config)
        except RunExistsError:
            row = self.run(name)
            assert row is not None and row.id is not None
            return row.id

    @_reconnecting
    def create_run(
        self,
        name: str,
        env_id: str = "",
        label_budget: int | None = None,
        config: dict[str, Any] | None = None,
    ) -> int:
        """Creates run ``name`` and returns its id; raises RunExistsError when the queue already has it.

        The run's ``label_budget`` is enforced by ``enqueue`` for every trainer that writes into the run.
        """
        row = RunRow(
            name=name,
            env_id=env_id,
            label_budget=label_budget,
            config_json=json.dumps(config or {}, default=str),
            created_at=time.time(),
        )
        with Session(self.engine) as s:
            s.add(row)
            try:
                s.commit()  # one INSERT: of two processes creating the same name, one wins
            except IntegrityError as e:
                raise RunExistsError(f"the queue already holds a run named {name!r}") from e
            s.refresh(row)
            assert row.id is not None
            return row.id

    @_reconnecting
    def run(self, name: str) -> RunRow | None:
        """The run named ``name``, or None."""
        with Session(self.engine) as s:
            return s.exec(select(RunRow).where(RunRow.name == name)).first()

    @_reconnecting
    def finish_run(self, run_id: int, finished: bool = True) -> None:
        """Marks the run's training ended (or, ``finished=False``, going again): ``next_window`` offers no
        window of a finished run. Its windows stay as they are, and a score for one is still stored."""
        with self.engine.begin() as conn:
            conn.execute(
                text("UPDATE runs SET finished_at = :t WHERE id = :r"),
                {"t": time.time() if finished else None, "r": run_id},
            )

    @_reconnecting
    def someone_labelling(self, run_id: int, idle_seconds: float = 120.0) -> bool:
        """Whether someone is labelling the run: a window of it on their screen (a live lease), or a label
        given in the last ``idle_seconds``."""
        now = time.time()
        with self.engine.connect() as conn:
            row = conn.execute(
                text(
                    "SELECT EXISTS (SELECT 1 FROM windows WHERE run_id = :r AND status = 'leased' AND "
                    "lease_expires >= :now) OR EXISTS (SELECT 1 FROM labels WHERE run_id = :r AND "
                    "created_at >= :since)"
                ),
                {"r": run_id, "now": now, "since": now - idle_seconds},
            ).scalar_one()
        return bool(row)

    @_reconnecting
    def runs(self) -> list[RunRow]:
        """Every run, oldest first."""
        with Session(self.engine) as s:
            return list(s.exec(select(RunRow).order_by(RunRow.id)))  # type: ignore[arg-type]

    @_reconnecting
    def run_by_id(self, run_id: int) -> RunRow:
        """The run with id ``run_id`` (its name, env id, budget and stored config); raises UnknownRunError."""
        with Session(self.engine) as s:
            row = s.get(RunRow, int(run_id))
            if row is None:
                raise UnknownRunError(f"no run with id {run_id}")
            return row

    def asked(self, run_id: int) -> int:
        """How many windows the run has queued so far (its spent label budget), over all its trainers."""
        return int(self.run_by_id(run_id).asked)

    # --- windows -------------------------------------------------------------------------------------------
    def enqueue(
        self,
        run_id: int,
        windows: Sequence[Window],
        priorities: Sequence[float],
        env_id: str = "",
        render_kind: str = "",
    ) -> list[int]:
        """Adds windows as ``pending`` in one transaction, within the run's label budget; returns their ids.

        ``render_kind`` says what the windows' render states are (``rp_callback.capture``; "": the env's own).

        Where the run has a ``label_budget``, only as many windows as it has left are added (the first ones
        given), atomically: several trainers writing into one run together never queue more than its budget.
        """
        if len(windows) != len(priorities):
            raise ValueError(f"{len(windows)} windows but {len(priorities)} priorities")
        if not windows:
            return []
        now = time.time()  # also the batch's mark: a retry finds the batch if the lost attempt committed it
        return self._retrying(
            lambda attempt: self._enqueue(run_id, windows, priorities, env_id, render_kind, now, attempt > 0)
        )

    def _enqueue(
        self,
        run_id: int,
        windows: Sequence[Window],
        priorities: Sequence[float],
        env_id: str,
        render_kind: str,
        now: float,
        retry: bool,
    ) -> list[int]:
        with self.fast_engine.begin() as conn:
            # The first statement writes, so the transaction holds the write lock before it reads the budget.
            spent = conn.execute(
                text("UPDATE runs SET asked = asked WHERE id = :r RETURNING asked, label_budget"),
                {"r": run_id},
            ).one_or_none()
            if spent is None:
                raise UnknownRunError(f"no run with id {run_id}; create it with ensure_run first")
            if retry:
                done = conn.execute(
                    text("SELECT id FROM windows WHERE run_id = :r AND created_at = :t ORDER BY id"),
                    {"r": run_id, "t": now},
                ).scalars()
                if ids := [int(i) for i in done]:
                    return ids  # the attempt whose answer was lost committed this batch
            asked, budget = int(spent[0]), spent[1]
            room = len(windows) if budget is None else max(0, min(len(windows), int(budget) - asked))
            if room == 0:
                return []
            rows = [
                {
                    "run_id": run_id,
                    "env_id": env_id,
                    "env_index": int(w.env_index),
                    "start_step": int(w.start_step),
                    "length": w.length,
                    "priority": float(p),
                    "status": "pending",
                    "created_at": now,
                    "digest": w.digest(),
                    "obs": obs_bytes(w.obs),
                    "actions": to_npy(w.actions),
                    "next_obs": obs_bytes(w.next_obs, reference=w.obs),
                    "mask": to_npy(w.mask),
                    "render_states": None if w.render_states is None else to_npy(w.render_states),
                    "truth": None if w.truth is None else to_npy(w.truth),
                    "render_kind": render_kind,
                    "context_states": None if w.context_states is None else to_npy(w.context_states),
                    "episode_step": None if w.episode_step is None else int(w.episode_step),
                    "episode_end": None if w.episode_end is None else bool(w.episode_end),
                }
                for w, p in zip(windows[:room], priorities[:room], strict=True)
            ]
            if self.path is not None:
                _insert_windows_sqlite(conn, rows)
                # The batch holds the write lock from its first row on, so its rowids are consecutive.
                last = int(conn.execute(text("SELECT last_insert_rowid()")).scalar_one())
                ids = list(range(last - len(rows) + 1, last + 1))
            else:
                ids = _copy_windows(conn, rows)
            conn.execute(
                text("UPDATE runs SET asked = asked + :n WHERE id = :r"), {"n": len(rows), "r": run_id}
            )
            crash_point("enqueue")  # inside the transaction: a crash here must leave no half batch
        return ids

    @_reconnecting
    def digests(self, run_id: int) -> set[str]:
        """The digests (``Window.digest``) of every window the run has queued."""
        with Session(self.engine) as s:
            q = select(WindowRow.digest).where(WindowRow.run_id == run_id)
            return {d for d in s.exec(q) if d is not None}

    @_reconnecting
    def window(self, window_id: int) -> Window:
        """The window with this id, arrays restored exactly; raises UnknownWindowError."""
        with Session(self.engine) as s:
            row = s.get(WindowRow, window_id)
            if row is None:
                raise UnknownWindowError(f"no window with id {window_id}")
            return _row_to_window(row)

    @_reconnecting
    def window_row(self, window_id: int) -> WindowRow | None:
        """The raw row (status, lease, priority, arrays), or None."""
        with Session(self.engine) as s:
            return s.get(WindowRow, window_id)

    def _lease_scope(self, run_id: int | None, exclude: Sequence[int]) -> tuple[str, str, dict[str, Any]]:
        """What every lease query reads: the condition on a window's run and id (of ``run_id``, of a live run,
        not in ``exclude``), the condition that it is open to a lease now (pending, or leased with its lease
        run out), and their parameters (``now`` among them)."""
        scope = "" if run_id is None else "AND run_id = :run"
        scope += " AND run_id NOT IN (SELECT id FROM runs WHERE finished_at IS NOT NULL)"  # live runs only
        params: dict[str, Any] = {"now": time.time(), "run": run_id}
        if exclude:
            scope += " AND windows.id NOT IN :exclude"
            params["exclude"] = [int(i) for i in exclude]
        # The open windows are read from the top of a partial index (tables.OPEN_WINDOW_INDEXES). SQLite's
        # planner, without statistics (a queue file is never analysed), may sort every pending window instead:
        # the index is named (``_open_windows``), with the term that lets SQLite use it. PostgreSQL proves that
        # term from the OR by itself, and given it, multiplies the two estimates and sorts a bitmap scan instead.
        is_open = "(status = 'pending' OR (status = 'leased' AND lease_expires < :now))"
        if self.path is not None:
            is_open = f"status IN ('pending', 'leased') AND {is_open}"
        return scope, is_open, params

    def _open_windows(self, run_id: int | None) -> str:
        """The windows table as the lease queries name it: on SQLite, with the open-window index to read."""
        if self.path is None:
            return "windows"
        return "windows INDEXED BY " + ("ix_windows_open" if run_id is None else "ix_windows_open_run")

    @staticmethod
    def _statement(sql: str, exclude: Sequence[int]) -> Any:
        stmt = text(sql)
        return stmt.bindparams(bindparam("exclude", expanding=True)) if exclude else stmt

    @_reconnecting
    def next_window(
        self,
        labeller: str,
        lease_seconds: float = 120.0,
        run_id: int | None = None,
        exclude: Sequence[int] = (),
    ) -> int | None:
        """Leases the most uncertain available window to ``labeller`` and returns its id; None if none.

        Available: of a run whose training has not finished (``finish_run``), pending or leased to someone
        whose lease has expired, and not in ``exclude`` (windows the page could not show). A labeller who already holds a live lease gets that window again (a page reload
        does not burn another window).
        """
        _, _, params = self._lease_scope(run_id, exclude)
        params.update(exp=params["now"] + lease_seconds, who=labeller)
        with self.single_engine.begin() as conn:
            got = conn.execute(self._lease_statement(run_id, bool(exclude)), params).scalar_one_or_none()
        return None if got is None else int(got)

    def _lease_statement(self, run_id: int | None, exclude: bool) -> Any:
        """``next_window``'s one statement, built once per scope: the labeller's live lease renewed if they hold
        one, else the most uncertain open window leased. A statement of its own for each failed every lease a
        second round trip and a second compile."""
        key = (run_id is None, exclude)
        if key not in self._lease_statements:
            scope, is_open, _ = self._lease_scope(run_id, [0] if exclude else [])
            # SQLite runs one writer at a time, so the subqueries see no lease being taken. A server runs them
            # side by side: each subquery locks the row it picks and passes over rows another is taking.
            lock = "" if self.path is not None else " FOR UPDATE SKIP LOCKED"
            held = (
                f"SELECT id FROM windows WHERE status = 'leased' AND lease_owner = :who AND lease_expires >= :now "
                f"{scope} ORDER BY priority DESC LIMIT 1{lock}"
            )
            free = (
                f"SELECT id FROM {self._open_windows(run_id)} WHERE {is_open} {scope} "
                f"ORDER BY priority DESC, id ASC LIMIT 1{lock}"
            )
            self._lease_statements[key] = self._statement(
                "UPDATE windows SET status = 'leased', lease_owner = :who, lease_expires = :exp "
                f"WHERE id = COALESCE(({held}), ({free})) RETURNING id",
                [0] if exclude else [],
            )
        return self._lease_statements[key]

    @_reconnecting
    def upcoming(
        self,
        n: int,
        run_id: int | None = None,
        exclude: Sequence[int] = (),
        without_gif_key: str | Collection[str] = (),
    ) -> list[int]:
        """The ids of the next ``n`` windows ``next_window`` would lease now with the same ``run_id`` and
        ``exclude``, in the order it would lease them, less those whose GIF is cached under ``without_gif_key``
        (a key, or several: ``GifStore.key``); so it may return fewer than ``n``. Reads only: nothing is leased.
        """
        if n <= 0:
            return []
        keys = {without_gif_key} if isinstance(without_gif_key, str) else set(without_gif_key)
        scope, is_open, params = self._lease_scope(run_id, exclude)
        sql = (
            f'SELECT windows.id, gifs."key" FROM {self._open_windows(run_id)} '
            f"LEFT JOIN gifs ON gifs.window_id = windows.id WHERE {is_open} {scope} "
            "ORDER BY priority DESC, windows.id ASC LIMIT :n"
        )
        with self._reads.connect() as conn:
            rows = conn.execute(self._statement(sql, exclude), {**params, "n": int(n)}).all()
        return [int(i) for i, key in rows if key not in keys]

    @_reconnecting
    def release(self, window_id: int, labeller: str) -> None:
        """Gives a window leased to ``labeller`` back to the pool (pending, no lease); any other state is kept."""
        with self.single_engine.begin() as conn:
            conn.execute(
                text(
                    "UPDATE windows SET status = 'pending', lease_owner = NULL, lease_expires = NULL "
                    "WHERE id = :i AND status = 'leased' AND lease_owner = :who"
                ),
                {"i": int(window_id), "who": labeller},
            )

    @_reconnecting
    def pending(self, run_id: int | None = None, limit: int | None = None) -> list[tuple[int, Window]]:
        """Pending windows (not leased), most uncertain first, with their ids."""
        with Session(self.engine) as s:
            q = select(WindowRow).where(WindowRow.status == "pending")
            if run_id is not None:
                q = q.where(WindowRow.run_id == run_id)
            q = q.order_by(col(WindowRow.priority).desc(), col(WindowRow.id))
            if limit is not None:
                q = q.limit(limit)
            return [(int(r.id), _row_to_window(r)) for r in s.exec(q)]  # type: ignore[arg-type]

    @_reconnecting
    def update_priorities(self, ids: Sequence[int], priorities: Sequence[float]) -> None:
        """Re-prioritises windows still pending or leased (after the reward model changed)."""
        with self.fast_engine.begin() as conn:
            conn.execute(
                text("UPDATE windows SET priority = :p WHERE id = :i AND status IN ('pending', 'leased')"),
                [{"p": float(p), "i": int(i)} for i, p in zip(ids, priorities, strict=True)],
            )

    @_reconnecting
    def expire(self, ids: Sequence[int]) -> None:
        """Takes still-pending windows out of the pool (the model no longer needs them)."""
        with self.fast_engine.begin() as conn:
            conn.execute(
                text("UPDATE windows SET status = 'expired' WHERE id = :i AND status = 'pending'"),
                [{"i": int(i)} for i in ids],
            )

    # --- labels --------------------------------------------------------------------------------------------
    def label(self, window_id: int, score: Any, labeller: str, seconds: float | None = None) -> int:
        """Stores a score durably and returns the label id.

        Raises:
            InvalidScoreError: not a finite number in 1..10.
            UnknownWindowError: no such window.
            AlreadyLabelledError: the window already has a score.
        """
        return self.label_many([(window_id, score)], labeller, seconds=seconds)[0]

    def label_many(
        self, scores: Sequence[tuple[int, Any]], labeller: str, seconds: float | None = None
    ) -> list[int]:
        """Stores several scores in one transaction (all or none); returns label ids."""
        checked = [(int(i), validate_score(s)) for i, s in scores]
        if not labeller or len(labeller) > 200:
            raise ValueError("labeller must be a non-empty name of at most 200 characters")
        now = time.time()  # also the labels' mark: a retry finds them if the lost attempt committed them
        self._flush_log()
        return self._retrying(lambda attempt: self._label_many(checked, labeller, seconds, now, attempt > 0))

    def _flush_log(self) -> None:
        """Puts on disk what other writes left in a SQLite file's write-ahead log, before a label's commit.

        Leases, enqueued windows and GIFs commit without a disk flush (``fast_engine``); a label's commit
        flushes the log, and so flushed all of theirs too, while it held the file's one write lock: the first
        label after a few hundred GIFs were stored took 30-40 ms, and every lease waited behind it. Flushed
        here, outside the lock, the commit flushes little more than its own pages.
        """
        if self.path is None:
            return
        try:
            fd = os.open(f"{self.path}-wal", os.O_RDONLY)
        except OSError:
            return  # no log yet (or the file is gone: the commit says so)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _label_many(
        self, checked: list[tuple[int, float]], labeller: str, seconds: float | None, now: float, retry: bool
    ) -> list[int]:
        out = []
        try:
            with self.engine.begin() as conn:
                for window_id, score in checked:
                    run = conn.execute(
                        text(
                            "UPDATE windows SET status = 'labelled', lease_owner = :who WHERE id = :i AND status != 'labelled' RETURNING run_id"
                        ),
                        {"i": window_id, "who": labeller},
                    ).scalar_one_or_none()
                    if run is None:
                        exists = conn.execute(
                            text("SELECT 1 FROM windows WHERE id = :i"), {"i": window_id}
                        ).first()
                        if exists is None:
                            raise UnknownWindowError(f"no window with id {window_id}")
                        raise AlreadyLabelledError(f"window {window_id} is already labelled")
                    # a fixed statement, compiled once: insert(LabelRow).values(...) built and keyed a new
                    # one for every label, a third of the label's CPU
                    label_id = conn.execute(
                        text(
                            "INSERT INTO labels (window_id, run_id, labeller, score, seconds, created_at) "
                            "VALUES (:i, :run, :who, :score, :seconds, :now) RETURNING id"
                        ),
                        {
                            "i": window_id,
                            "run": run,
                            "who": labeller,
                            "score": score,
                            "seconds": seconds,
                            "now": now,
                        },
                    ).scalar_one()
                    out.append(int(label_id))
        except (AlreadyLabelledError, IntegrityError) as e:
            stored = self._labels_stored_at(checked, labeller, now) if retry else None
            if stored is not None:
                return stored  # the attempt whose answer was lost committed these labels
            if isinstance(e, AlreadyLabelledError):
                raise
            raise AlreadyLabelledError(f"a window in {[i for i, _ in checked]} is already labelled") from e
        return out

    def _labels_stored_at(
        self, checked: list[tuple[int, float]], labeller: str, now: float
    ) -> list[int] | None:
        """The ids of these labels if one transaction at ``now`` stored every one of them, else None."""
        with self.engine.connect() as conn:
            rows = conn.execute(
                text("SELECT window_id, id, score FROM labels WHERE labeller = :who AND created_at = :t"),
                {"who": labeller, "t": now},
            ).all()
        stored = {int(w): (int(i), float(s)) for w, i, s in rows}
        if any(stored.get(w, (0, None))[1] != s for w, s in checked):
            return None
        return [stored[w][0] for w, _ in checked]

    @_reconnecting
    def label_of(self, window_id: int) -> LabelRow | None:
        """The window's stored label, or None."""
        with Session(self.engine) as s:
            return s.exec(select(LabelRow).where(LabelRow.window_id == int(window_id))).first()

    @_reconnecting
    def skip(self, window_id: int, labeller: str) -> None:
        """Records "can't tell": the window is set aside (status ``skipped``) and not shown again."""
        with self.engine.begin() as conn:
            run = conn.execute(
                text(
                    "UPDATE windows SET status = 'skipped' WHERE id = :i AND status != 'labelled' RETURNING run_id"
                ),
                {"i": int(window_id)},
            ).scalar_one_or_none()
            if run is None:
                if (
                    conn.execute(text("SELECT 1 FROM windows WHERE id = :i"), {"i": int(window_id)}).first()
                    is None
                ):
                    raise UnknownWindowError(f"no window with id {window_id}")
                raise AlreadyLabelledError(f"window {window_id} is already labelled")
            conn.execute(
                insert(SkipRow).values(window_id=int(window_id), labeller=labeller, created_at=time.time())
            )

    @_reconnecting
    def latest_label_id(self, run_id: int | None = None) -> int:
        """The newest label's id (0 when there is none): a cheap check before ``labels_since``.

        A trainer asks this at every sync, mostly to learn that nothing changed, so it is one fixed statement
        on the driver's connection: building and compiling it through SQLAlchemy costs about ten times the
        query.
        """
        sql, params = (
            (_LATEST_LABEL_SQL, ())
            if run_id is None
            else (_LATEST_LABEL_SQL + (" WHERE run_id = ?" if self.path else " WHERE run_id = %s"), (run_id,))
        )
        conn = self.engine.raw_connection()
        try:
            cur = conn.cursor()
            cur.execute(sql, params)
            row = cur.fetchone()  # max() always gives one row: NULL when there is no label
            return int(row[0] or 0) if row is not None else 0
        finally:
            conn.close()  # back to the pool

    @_reconnecting
    def labels_since(self, after_label_id: int = 0, run_id: int | None = None) -> list[ScoredWindow]:
        """Labels with id > ``after_label_id``, oldest first, each with its window."""
        with Session(self.engine) as s:
            q = select(LabelRow, WindowRow).where(
                LabelRow.window_id == WindowRow.id, col(LabelRow.id) > after_label_id
            )
            if run_id is not None:
                q = q.where(LabelRow.run_id == run_id)
            q = q.order_by(col(LabelRow.id))
            return [
                ScoredWindow(
                    int(lab.id or 0), int(win.id or 0), float(lab.score), _row_to_window(win), lab.labeller
                )
                for lab, win in s.exec(q)
            ]

    @_reconnecting
    def labelled(self, run_id: int) -> list[tuple[LabelRow, Window]]:
        """Every label of the run with its window (arrays exact, no truth), oldest first: a dataset's rows."""
        with Session(self.engine) as s:
            q = (
                select(LabelRow, WindowRow)
                .where(LabelRow.window_id == WindowRow.id, LabelRow.run_id == run_id)
                .order_by(col(LabelRow.id))
            )
            return [(lab, replace(_row_to_window(win), truth=None)) for lab, win in s.exec(q)]

    @_reconnecting
    def counts(self, run_id: int | None = None) -> dict[str, int]:
        """Number of windows in each status, and ``labels``."""
        with Session(self.engine) as s:
            q = select(WindowRow.status, func.count()).group_by(WindowRow.status)
            lq = select(func.count()).select_from(LabelRow)
            if run_id is not None:
                q = q.where(WindowRow.run_id == run_id)
                lq = lq.where(LabelRow.run_id == run_id)
            out = {k: 0 for k in ("pending", "leased", "labelled", "skipped", "expired")}
            out.update({status: int(n) for status, n in s.exec(q)})
            out["labels"] = int(s.exec(lq).one())
            return out

    @_reconnecting
    def labels_given_since(self, since: float, run_id: int | None = None) -> tuple[int, float | None]:
        """How many labels were given at or after ``since`` (unix seconds), and when the first of them was
        (None when there is none): the page's labelling rate."""
        with Session(self.engine) as s:
            q = select(func.count(), func.min(LabelRow.created_at)).where(col(LabelRow.created_at) >= since)
            if run_id is not None:
                q = q.where(LabelRow.run_id == run_id)
            n, first = s.exec(q).one()
            return int(n), None if first is None else float(first)

    # --- trainer figures -----------------------------------------------------------------------------------
    @_reconnecting
    def record_figures(self, run_id: int, step: int, figures: dict[str, float]) -> None:
        """Stores finite trainer figures for the page (one transaction)."""
        now = time.time()
        rows = [
            {"run_id": run_id, "step": step, "key": k, "value": float(v), "created_at": now}
            for k, v in figures.items()
            if math.isfinite(float(v))
        ]
        if rows:
            with self.fast_engine.begin() as conn:
                conn.execute(insert(FigureRow), rows)

    @_reconnecting
    def last_figure_at(self, run_id: int | None = None) -> float | None:
        """When the trainer last recorded a figure (its heartbeat), or None if it never did."""
        with Session(self.engine) as s:
            q = select(func.max(FigureRow.created_at))
            if run_id is not None:
                q = q.where(FigureRow.run_id == run_id)
            value = s.exec(q).one()
            return None if value is None else float(value)

    @_reconnecting
    def latest_figures(self, run_id: int | None = None) -> dict[str, float]:
        """The most recent value of each trainer figure."""
        with Session(self.engine) as s:
            sub = select(FigureRow.key, func.max(FigureRow.id).label("mid")).group_by(FigureRow.key)
            if run_id is not None:
                sub = sub.where(FigureRow.run_id == run_id)
            subq = sub.subquery()
            rows = s.exec(select(FigureRow).join(subq, FigureRow.id == subq.c.mid))  # type: ignore[arg-type]
            return {r.key: r.value for r in rows}

    # --- what the page draws: window details, arrays and the GIF cache ----------------------------------------
    @_reconnecting
    def window_meta(self, window_id: int, with_gif: bool = False) -> WindowMeta | None:
        """What the page needs to draw and show the window, with its cached GIF's details (and, ``with_gif``,
        the GIF's bytes, whatever its key); None if no window."""
        with self._reads.connect() as conn:
            row = conn.execute(_WINDOW_META_GIF if with_gif else _WINDOW_META, {"id": int(window_id)}).first()
        if row is None:
            return None
        run_id, run, length, lease, w_env, r_env, kind, has, ep_step, ep_end, key, legend, ctx = row[:13]
        gif = row[13] if with_gif else None
        return WindowMeta(
            run_id=int(run_id),
            run=run,
            length=int(length),
            lease_expires=lease,
            env_id=w_env or r_env,
            render_kind=kind or "",
            has_render_states=bool(has),
            episode_step=ep_step,
            episode_end=None if ep_end is None else bool(ep_end),
            gif_key=key,
            gif_legend=legend or "",
            gif_context_frames=int(ctx or 0),
            gif=None if gif is None else bytes(gif),
        )

    @_reconnecting
    def replay_arrays(self, window_id: int) -> ReplayArrays:
        """The arrays a renderer draws the window from; raises UnknownWindowError."""
        with self.engine.connect() as conn:
            row = conn.execute(_REPLAY_ARRAYS, {"id": int(window_id)}).first()
        if row is None:
            raise UnknownWindowError(f"no window with id {window_id}")
        states, mask, actions, obs, next_obs, context = row
        obs, next_obs = obs_arrays(obs, next_obs)
        return ReplayArrays(
            render_states=None if states is None else from_npy(states),
            mask=from_npy(mask),
            actions=from_npy(actions),
            obs=obs,
            next_obs=next_obs,
            context_states=None if context is None else from_npy(context),
        )

    @_reconnecting
    def run_config(self, run_id: int) -> dict[str, Any]:
        """The config the run was created with (its task, env spec, spaces); {} if none or unreadable."""
        with self.engine.connect() as conn:
            raw = conn.execute(
                text("SELECT config_json FROM runs WHERE id = :id"), {"id": int(run_id)}
            ).scalar_one_or_none()
        try:
            config = json.loads(raw or "{}")
        except ValueError:
            return {}
        return config if isinstance(config, dict) else {}

    @_reconnecting
    def cached_gif(self, window_id: int, key: str) -> bytes | None:
        """The window's stored GIF if it was built with ``key`` (renderer and playback), else None."""
        with self._reads.connect() as conn:
            gif = conn.execute(_CACHED_GIF, {"id": int(window_id), "key": key}).scalar_one_or_none()
        return None if gif is None else bytes(gif)

    @_reconnecting
    def store_gif(
        self, window_id: int, key: str, gif: bytes, legend: str = "", context_frames: int = 0
    ) -> None:
        """Stores the window's GIF, so every web worker serves it without building it again; replaces one built
        with another key, and keeps one already built with this key (the first of several processes that built
        it at once wins, and the others' writes change nothing)."""
        now = time.time()
        values = {"key": key, "gif": gif, "legend": legend, "context_frames": int(context_frames)}
        upsert = sqlite_insert if self.path is not None else postgresql_insert
        stmt = upsert(GifRow).values(window_id=int(window_id), created_at=now, **values)
        stmt = stmt.on_conflict_do_update(
            index_elements=["window_id"], set_={**values, "created_at": now}, where=col(GifRow.key) != key
        )
        with self.single_engine.begin() as conn:
            conn.execute(stmt)


def _insert_windows_sqlite(conn: Any, rows: list[dict[str, Any]]) -> None:
    """Inserts window rows on SQLite in ``conn``'s transaction, as one driver-level ``executemany``.

    SQLAlchemy's ``insert(WindowRow)`` spent about as long building each row's parameters as SQLite took to
    store it; the rows are plain Python values already (ints, floats, strings, bytes, None), so they go to
    the driver as they are.
    """
    columns = list(rows[0])
    sql = f"INSERT INTO windows ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})"
    conn.exec_driver_sql(sql, [tuple(row.values()) for row in rows])


def _copy_windows(conn: Any, rows: list[dict[str, Any]]) -> list[int]:
    """Inserts window rows on PostgreSQL with COPY, in ``conn``'s transaction; returns their ids in order.

    The ids are drawn from the table's own sequence first, so they rise in the order given, as SQLite's do.
    A multi-row INSERT ... RETURNING spent most of its time having the driver parse its thousands of
    placeholders; COPY sends the rows as data.
    """
    ids = sorted(
        int(i)
        for i in conn.execute(
            text("SELECT nextval(pg_get_serial_sequence('windows', 'id')) FROM generate_series(1, :n)"),
            {"n": len(rows)},
        ).scalars()
    )
    columns = ["id", *rows[0]]
    cursor = conn.connection.driver_connection.cursor()  # the same connection, so the same transaction
    try:
        with cursor.copy(f"COPY windows ({', '.join(columns)}) FROM STDIN") as copy:
            for window_id, row in zip(ids, rows, strict=True):
                copy.write_row((window_id, *row.values()))
    finally:
        cursor.close()
    return ids


def _row_to_window(row: WindowRow) -> Window:
    obs, next_obs = obs_arrays(row.obs, row.next_obs)
    return Window(
        obs=obs,
        actions=from_npy(row.actions),
        next_obs=next_obs,
        mask=from_npy(row.mask),
        render_states=None if row.render_states is None else from_npy(row.render_states),
        truth=None if row.truth is None else from_npy(row.truth),
        env_index=row.env_index,
        start_step=row.start_step,
        episode_end=bool(row.episode_end),
        context_states=None if row.context_states is None else from_npy(row.context_states),
        episode_step=row.episode_step,
    )
