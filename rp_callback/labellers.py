"""Per-labeller figures: how much each person scored and how fast, and how far their scores sit from the model.

Two halves, read by the labelling page side by side:

- the queue's own record (``label_log``): every label's labeller, score, seconds taken, time and window digest,
  from which the page counts labels, takes the median seconds per label, draws labels over time and score
  histograms, and pairs up the labels of one window (``rp_callback.repeats``) for the agreement figures;
- the trainer's, after each fit (``fit_figures``): per labeller, the labels the fit used, the RMS and the mean
  of their score minus the model's predicted score for the same window (score points, on the 1..10 scale),
  and where the fit calibrates (``RewardNetConfig.calibration="affine"``) their map's scale and offset and the
  RMS left after it; plus every fitted window's (given, predicted, labeller) for a scatter plot. The trainer
  stores one JSON record of these per fit (``record_fit_figures``); the page reads the newest
  (``latest_fit_figures``).

The fit records live in a table of their own, ``fit_figures``, created on the first write: they are
diagnostics beside the queue's data, so a queue written before they existed is read as it is.

Every number is finite or None (never NaN, so the JSON stays JSON), whatever the labels: one label, one score
for everything, or people who disagree completely.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy import BigInteger, Column, Float, Integer, MetaData, Table, Text, insert, inspect, select
from sqlalchemy.engine import Engine
from sqlalchemy.exc import IntegrityError, OperationalError, ProgrammingError

from rp_callback.config import SCORE_HIGH, SCORE_LOW
from rp_callback.tables import LabelRow, WindowRow

if TYPE_CHECKING:
    from rp_callback.queue import FeedbackQueue

SCORE_MID, SCORE_HALF = (SCORE_LOW + SCORE_HIGH) / 2, (SCORE_HIGH - SCORE_LOW) / 2  # score_to_target's map
KEY_CHARS = re.compile(r"[^A-Za-z0-9_.-]")
KEY_LENGTH = 24  # of a name in a logger key, so keys stay readable as TensorBoard tags and CSV columns

_METADATA = MetaData()
FIT_FIGURES = Table(
    "fit_figures",
    _METADATA,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("run_id", Integer, nullable=False, index=True),
    Column("step", BigInteger, nullable=False, default=0),
    Column("created_at", Float, nullable=False, default=0.0),
    Column("figures", Text, nullable=False),  # JSON, see fit_figures
)


def to_score(target: np.ndarray) -> np.ndarray:
    """A window-return target (label units) as a point on the 1..10 scale: the inverse of ``score_to_target``."""
    return SCORE_MID + SCORE_HALF * np.asarray(target, dtype=np.float64)


def finite(x: float) -> float | None:
    """``x`` as a float, or None where it is NaN or infinite."""
    x = float(x)
    return x if math.isfinite(x) else None


def _rms(err: np.ndarray) -> float | None:
    return finite(np.sqrt(np.mean(err**2))) if len(err) else None


def fit_figures(
    predicted: np.ndarray,
    targets: np.ndarray,
    labellers: Sequence[str],
    window_ids: Sequence[int],
    calibration: dict[str, tuple[float, float]] | None = None,
) -> dict[str, Any]:
    """A fit's per-labeller figures and per-window points, JSON-ready.

    Args:
        predicted: (N,) the ensemble-mean predicted return of each fitted window, in label units.
        targets: (N,) the windows' targets as given (``score_to_target`` of the score), in label units.
        labellers: (N,) who scored each window.
        window_ids: (N,) each window's id in the queue.
        calibration: each labeller's map ``target = a * return + b`` (``RewardModel.calibration``) where the fit
            calibrates, else None.

    Returns:
        ``labellers``: {name: {"used", "rms", "bias"} and with calibration "scale", "offset",
        "rms_calibrated"}, where ``rms`` and ``bias`` are the RMS and the mean of (given score - predicted
        score) in score points (bias > 0: they score higher than the model), ``scale`` the map's slope (1:
        the pooled scale), ``offset`` its offset in score points and ``rms_calibrated`` the RMS of their score
        minus their map of the prediction; ``calibrated``; and ``windows``: {"id", "labeller" (index into
        ``names``), "given", "predicted"} lists, with ``names`` the labellers in index order.
    """
    n = len(predicted)
    if not len(targets) == len(labellers) == len(window_ids) == n:
        raise ValueError(
            f"fit_figures needs one target, labeller and window id per prediction ({n}), got "
            f"{len(targets)}, {len(labellers)} and {len(window_ids)}"
        )
    given, pred = to_score(targets), to_score(predicted)
    who = np.asarray(labellers, dtype=object)
    names = sorted(set(labellers))
    per: dict[str, dict[str, float | int | None]] = {}
    for name in names:
        mine = who == name
        err = given[mine] - pred[mine]
        fig: dict[str, float | int | None] = {
            "used": int(mine.sum()),
            "rms": _rms(err),
            "bias": finite(err.mean()),
        }
        if calibration is not None:
            a, b = calibration.get(name, (1.0, 0.0))
            mapped = to_score(a * np.asarray(predicted, dtype=np.float64)[mine] + b)
            fig.update(
                scale=finite(a), offset=finite(b * SCORE_HALF), rms_calibrated=_rms(given[mine] - mapped)
            )
        per[name] = fig
    index = {name: i for i, name in enumerate(names)}
    return {
        "calibrated": calibration is not None,
        "labellers": per,
        "names": names,
        "windows": {
            "id": [int(i) for i in window_ids],
            "labeller": [index[name] for name in labellers],
            "given": [round(float(g), 3) for g in given],
            "predicted": [None if v is None else round(v, 3) for v in map(finite, pred)],
        },
    }


def logger_key(name: str) -> str:
    """A labeller name as one segment of a logger key: letters, digits, ``_.-`` and at most ``KEY_LENGTH``
    characters, so TensorBoard, CSV and SB3's stdout table all take it. A name that had to change gets a
    short hash of itself, so two names never share a key."""
    clean = KEY_CHARS.sub("_", name)[:KEY_LENGTH]
    if clean == name and name:
        return name
    digest = hashlib.sha1(name.encode("utf-8")).hexdigest()[:6]
    return f"{clean[: KEY_LENGTH - 7] or 'unnamed'}-{digest}"


def logger_figures(figures: dict[str, Any]) -> dict[str, float]:
    """A fit's per-labeller figures as flat logger keys, ``labeller/<logger_key(name)>/<figure>`` (the
    finite ones)."""
    out: dict[str, float] = {}
    for name, fig in figures["labellers"].items():
        for k, v in fig.items():
            if v is not None:
                out[f"labeller/{logger_key(name)}/{k}"] = float(v)
    return out


def record_fit_figures(queue: FeedbackQueue, run_id: int, step: int, figures: dict[str, Any]) -> None:
    """Stores a fit's figures (``fit_figures``) for the page, creating their table the first time."""
    row = {
        "run_id": int(run_id),
        "step": int(step),
        "created_at": time.time(),
        "figures": json.dumps(figures, allow_nan=False, separators=(",", ":")),
    }

    def attempt(_n: int) -> None:
        _create_table(queue.fast_engine)
        with queue.fast_engine.begin() as conn:
            conn.execute(insert(FIT_FIGURES), [row])

    queue._retrying(attempt)  # on a server, a lost connection is retried as the queue's own writes are


def _create_table(engine: Engine) -> None:
    """Creates ``fit_figures`` if missing; another trainer creating it at the same moment is no error."""
    try:
        FIT_FIGURES.create(engine, checkfirst=True)
    except (IntegrityError, ProgrammingError, OperationalError):
        if not inspect(engine).has_table(FIT_FIGURES.name):
            raise


@dataclass(frozen=True)
class FitRecord:
    """The newest fit's figures of a run (``fit_figures``), the trainer's step and when they were stored."""

    step: int
    created_at: float
    figures: dict[str, Any]


def latest_fit_figures(queue: FeedbackQueue, run_id: int) -> FitRecord | None:
    """The run's newest fit figures, or None before its first fit (or in a queue without the table)."""
    with queue.engine.connect() as conn:
        if not inspect(conn).has_table(FIT_FIGURES.name):
            return None
        row = conn.execute(
            select(FIT_FIGURES.c.step, FIT_FIGURES.c.created_at, FIT_FIGURES.c.figures)
            .where(FIT_FIGURES.c.run_id == int(run_id))
            .order_by(FIT_FIGURES.c.id.desc())
            .limit(1)
        ).first()
    if row is None:
        return None
    return FitRecord(step=int(row[0]), created_at=float(row[1]), figures=json.loads(row[2]))


@dataclass(frozen=True)
class LabelLog:
    """Every label of a run, oldest first: (N,) arrays of who, score, seconds taken (NaN: not sent), time and
    the window's digest (``Window.digest``; None for a window queued before digests were stored)."""

    labeller: np.ndarray
    score: np.ndarray
    seconds: np.ndarray
    created_at: np.ndarray
    digest: np.ndarray


def label_log(queue: FeedbackQueue, run_id: int) -> LabelLog:
    """The run's labels as the queue holds them (no windows, no truth)."""
    q = (
        select(LabelRow.labeller, LabelRow.score, LabelRow.seconds, LabelRow.created_at, WindowRow.digest)  # type: ignore[call-overload]
        .join(WindowRow, WindowRow.id == LabelRow.window_id)
        .where(LabelRow.run_id == int(run_id))
        .order_by(LabelRow.id)
    )
    with queue.engine.connect() as conn:
        rows = conn.execute(q).all()
    return LabelLog(
        labeller=np.array([r[0] for r in rows], dtype=object),
        score=np.array([r[1] for r in rows], dtype=np.float64),
        seconds=np.array([np.nan if r[2] is None else r[2] for r in rows], dtype=np.float64),
        created_at=np.array([r[3] for r in rows], dtype=np.float64),
        digest=np.array([r[4] for r in rows], dtype=object),
    )
