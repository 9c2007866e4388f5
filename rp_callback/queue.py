"""The SQLite queue between a trainer and its scorers (simulated, or people in the browser).

Every write that others rely on is a single atomic statement or one short transaction whose first statement
writes, so concurrent processes never see half a label and never hand one window to two labellers.
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, insert, text
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError
from sqlmodel import Session, col, select

from rp_callback.config import SCORE_HIGH, SCORE_LOW
from rp_callback.db import make_engine
from rp_callback.faults import crash_point
from rp_callback.tables import FigureRow, LabelRow, RunRow, SkipRow, WindowRow
from rp_callback.window import Window

_LATEST_LABEL_SQL = f"SELECT max(id) FROM {LabelRow.__tablename__}"  # see FeedbackQueue.latest_label_id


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


@dataclass(frozen=True)
class ScoredWindow:
    """A label read back from the queue: its id (for ``labels_since``), the window, the 1..10 score and who
    gave it."""

    label_id: int
    window_id: int
    score: float
    window: Window
    labeller: str = ""


def to_npy(x: np.ndarray) -> bytes:
    """An array as ``.npy`` bytes."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(x), allow_pickle=False)
    return buf.getvalue()


def from_npy(b: bytes) -> np.ndarray:
    """``.npy`` bytes back to an array; object arrays are refused (never unpickled)."""
    return np.load(io.BytesIO(b), allow_pickle=False)


def validate_score(score: Any) -> float:
    """Returns the score as float, or raises InvalidScoreError saying what is accepted."""
    if isinstance(score, bool) or not isinstance(score, (int, float, np.integer, np.floating)):
        raise InvalidScoreError(f"score must be a number from 1 to 10, got {score!r}")
    s = float(score)
    if not math.isfinite(s) or not SCORE_LOW <= s <= SCORE_HIGH:
        raise InvalidScoreError(f"score must be a number from 1 to 10, got {score!r}")
    return s


class FeedbackQueue:
    """Windows waiting for scores, and the scores, in one SQLite file (created if missing).

    Args:
        path: the database file; the trainer and the web server open the same one.
        create: create the file if it does not exist (the web server opens with ``create=False``).
    """

    def __init__(self, path: str | Path, create: bool = True) -> None:
        self.path = Path(path)
        self.engine: Engine = make_engine(self.path, create=create)  # labels: on disk before acknowledged
        # Leases, enqueued windows and figures can be redone, so they skip the per-commit disk flush.
        self.fast_engine: Engine = make_engine(self.path, synchronous="NORMAL", check=False)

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

    def run(self, name: str) -> RunRow | None:
        """The run named ``name``, or None."""
        with Session(self.engine) as s:
            return s.exec(select(RunRow).where(RunRow.name == name)).first()

    def finish_run(self, run_id: int, finished: bool = True) -> None:
        """Marks the run's training ended (or, ``finished=False``, going again): ``next_window`` offers no
        window of a finished run. Its windows stay as they are, and a score for one is still stored."""
        with self.engine.begin() as conn:
            conn.execute(
                text("UPDATE runs SET finished_at = :t WHERE id = :r"),
                {"t": time.time() if finished else None, "r": run_id},
            )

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

    def runs(self) -> list[RunRow]:
        """Every run, oldest first."""
        with Session(self.engine) as s:
            return list(s.exec(select(RunRow).order_by(RunRow.id)))  # type: ignore[arg-type]

    def asked(self, run_id: int) -> int:
        """How many windows the run has queued so far (its spent label budget), over all its trainers."""
        with Session(self.engine) as s:
            row = s.get(RunRow, run_id)
            if row is None:
                raise UnknownRunError(f"no run with id {run_id}")
            return int(row.asked)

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
        now = time.time()
        with self.fast_engine.begin() as conn:
            # The first statement writes, so the transaction holds the write lock before it reads the budget.
            spent = conn.execute(
                text("UPDATE runs SET asked = asked WHERE id = :r RETURNING asked, label_budget"),
                {"r": run_id},
            ).one_or_none()
            if spent is None:
                raise UnknownRunError(f"no run with id {run_id}; create it with ensure_run first")
            asked, budget = int(spent[0]), spent[1]
            room = len(windows) if budget is None else max(0, min(len(windows), int(budget) - asked))
            if room == 0:
                return []
            rows = [
                {
                    "run_id": run_id,
                    "env_id": env_id,
                    "env_index": w.env_index,
                    "start_step": w.start_step,
                    "length": w.length,
                    "priority": float(p),
                    "status": "pending",
                    "created_at": now,
                    "digest": w.digest(),
                    "obs": to_npy(w.obs),
                    "actions": to_npy(w.actions),
                    "next_obs": to_npy(w.next_obs),
                    "mask": to_npy(w.mask),
                    "render_states": None if w.render_states is None else to_npy(w.render_states),
                    "truth": None if w.truth is None else to_npy(w.truth),
                    "render_kind": render_kind,
                    "context_states": None if w.context_states is None else to_npy(w.context_states),
                    "episode_step": w.episode_step,
                    "episode_end": w.episode_end,
                }
                for w, p in zip(windows[:room], priorities[:room], strict=True)
            ]
            conn.execute(insert(WindowRow), rows)
            # The batch holds the write lock from its first row on, so its rowids are consecutive.
            last = int(conn.execute(text("SELECT last_insert_rowid()")).scalar_one())
            conn.execute(
                text("UPDATE runs SET asked = asked + :n WHERE id = :r"), {"n": len(rows), "r": run_id}
            )
            crash_point("enqueue")  # inside the transaction: a crash here must leave no half batch
        return list(range(last - len(rows) + 1, last + 1))

    def digests(self, run_id: int) -> set[str]:
        """The digests (``Window.digest``) of every window the run has queued."""
        with Session(self.engine) as s:
            q = select(WindowRow.digest).where(WindowRow.run_id == run_id)
            return {d for d in s.exec(q) if d is not None}

    def window(self, window_id: int) -> Window:
        """The window with this id, arrays restored exactly; raises UnknownWindowError."""
        with Session(self.engine) as s:
            row = s.get(WindowRow, window_id)
            if row is None:
                raise UnknownWindowError(f"no window with id {window_id}")
            return _row_to_window(row)

    def window_row(self, window_id: int) -> WindowRow | None:
        """The raw row (status, lease, priority, arrays), or None."""
        with Session(self.engine) as s:
            return s.get(WindowRow, window_id)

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
        now = time.time()
        run_clause = "" if run_id is None else "AND run_id = :run"
        run_clause += (
            " AND run_id NOT IN (SELECT id FROM runs WHERE finished_at IS NOT NULL)"  # live runs only
        )
        if exclude:
            run_clause += " AND id NOT IN (SELECT value FROM json_each(:exclude))"
        excluded = json.dumps([int(i) for i in exclude])
        with self.fast_engine.begin() as conn:
            held = conn.execute(
                text(
                    f"UPDATE windows SET lease_expires = :exp WHERE id = (SELECT id FROM windows WHERE status = 'leased' "
                    f"AND lease_owner = :who AND lease_expires >= :now {run_clause} ORDER BY priority DESC LIMIT 1) RETURNING id"
                ),
                {"exp": now + lease_seconds, "who": labeller, "now": now, "run": run_id, "exclude": excluded},
            ).scalar_one_or_none()
            if held is not None:
                return int(held)
            got = conn.execute(
                text(
                    f"UPDATE windows SET status = 'leased', lease_owner = :who, lease_expires = :exp WHERE id = ("
                    f"SELECT id FROM windows WHERE (status = 'pending' OR (status = 'leased' AND lease_expires < :now)) "
                    f"{run_clause} ORDER BY priority DESC, id ASC LIMIT 1) RETURNING id"
                ),
                {"exp": now + lease_seconds, "who": labeller, "now": now, "run": run_id, "exclude": excluded},
            ).scalar_one_or_none()
        return None if got is None else int(got)

    def release(self, window_id: int, labeller: str) -> None:
        """Gives a window leased to ``labeller`` back to the pool (pending, no lease); any other state is kept."""
        with self.fast_engine.begin() as conn:
            conn.execute(
                text(
                    "UPDATE windows SET status = 'pending', lease_owner = NULL, lease_expires = NULL "
                    "WHERE id = :i AND status = 'leased' AND lease_owner = :who"
                ),
                {"i": int(window_id), "who": labeller},
            )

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

    def update_priorities(self, ids: Sequence[int], priorities: Sequence[float]) -> None:
        """Re-prioritises windows still pending or leased (after the reward model changed)."""
        with self.fast_engine.begin() as conn:
            conn.execute(
                text("UPDATE windows SET priority = :p WHERE id = :i AND status IN ('pending', 'leased')"),
                [{"p": float(p), "i": int(i)} for i, p in zip(ids, priorities, strict=True)],
            )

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
        now = time.time()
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
                    res = conn.execute(
                        insert(LabelRow).values(
                            window_id=window_id,
                            run_id=run,
                            labeller=labeller,
                            score=score,
                            seconds=seconds,
                            created_at=now,
                        )
                    )
                    out.append(int(res.inserted_primary_key[0]))  # type: ignore[index]
        except IntegrityError as e:
            raise AlreadyLabelledError(f"a window in {[i for i, _ in checked]} is already labelled") from e
        return out

    def label_of(self, window_id: int) -> LabelRow | None:
        """The window's stored label, or None."""
        with Session(self.engine) as s:
            return s.exec(select(LabelRow).where(LabelRow.window_id == int(window_id))).first()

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

    def latest_label_id(self, run_id: int | None = None) -> int:
        """The newest label's id (0 when there is none): a cheap check before ``labels_since``.

        A trainer asks this at every sync, mostly to learn that nothing changed, so it is one fixed statement
        on the driver's connection: building and compiling it through SQLAlchemy costs about ten times the
        query.
        """
        sql, params = (
            (_LATEST_LABEL_SQL, ())
            if run_id is None
            else (_LATEST_LABEL_SQL + " WHERE run_id = ?", (run_id,))
        )
        conn = self.engine.raw_connection()
        try:
            cur = conn.cursor()
            cur.execute(sql, params)
            row = cur.fetchone()  # max() always gives one row: NULL when there is no label
            return int(row[0] or 0) if row is not None else 0
        finally:
            conn.close()  # back to the pool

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

    # --- trainer figures -----------------------------------------------------------------------------------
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

    def last_figure_at(self, run_id: int | None = None) -> float | None:
        """When the trainer last recorded a figure (its heartbeat), or None if it never did."""
        with Session(self.engine) as s:
            q = select(func.max(FigureRow.created_at))
            if run_id is not None:
                q = q.where(FigureRow.run_id == run_id)
            value = s.exec(q).one()
            return None if value is None else float(value)

    def latest_figures(self, run_id: int | None = None) -> dict[str, float]:
        """The most recent value of each trainer figure."""
        with Session(self.engine) as s:
            sub = select(FigureRow.key, func.max(FigureRow.id).label("mid")).group_by(FigureRow.key)
            if run_id is not None:
                sub = sub.where(FigureRow.run_id == run_id)
            subq = sub.subquery()
            rows = s.exec(select(FigureRow).join(subq, FigureRow.id == subq.c.mid))  # type: ignore[arg-type]
            return {r.key: r.value for r in rows}


def _row_to_window(row: WindowRow) -> Window:
    return Window(
        obs=from_npy(row.obs),
        actions=from_npy(row.actions),
        next_obs=from_npy(row.next_obs),
        mask=from_npy(row.mask),
        render_states=None if row.render_states is None else from_npy(row.render_states),
        truth=None if row.truth is None else from_npy(row.truth),
        env_index=row.env_index,
        start_step=row.start_step,
        episode_end=bool(row.episode_end),
        context_states=None if row.context_states is None else from_npy(row.context_states),
        episode_step=row.episode_step,
    )
