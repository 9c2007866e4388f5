"""What a scorer is, and how an in-process one scores a run's pending windows through the queue."""

from __future__ import annotations

import contextlib
from typing import Protocol

from rp_callback.queue import AlreadyLabelledError, FeedbackQueue
from rp_callback.window import Window


class Scorer(Protocol):
    """Anything that gives a window a 1..10 score (or None: "can't tell")."""

    name: str

    def score(self, window: Window) -> float | None: ...


def score_pending(scorer: Scorer, queue: FeedbackQueue, run_id: int | None = None) -> int:
    """Has ``scorer`` score every pending window of the run, writing through the queue; returns the count."""
    scored = [(wid, scorer.score(w)) for wid, w in queue.pending(run_id=run_id)]
    return write_scores(queue, scored, scorer.name)


def write_scores(queue: FeedbackQueue, scored: list[tuple[int, float | None]], labeller: str) -> int:
    """Writes one labeller's scores (None: a skip) through the queue; returns how many scores it wrote.

    The scores go in one transaction. Where another labeller scored or skipped one of the windows between
    the read and the write (another process on the same queue), that window keeps their answer and the
    others are written one by one.
    """
    labels = [(wid, s) for wid, s in scored if s is not None]
    done = 0
    if labels:
        try:
            queue.label_many(labels, labeller)
            done = len(labels)
        except AlreadyLabelledError:
            for wid, s in labels:
                with contextlib.suppress(AlreadyLabelledError):
                    queue.label(wid, s, labeller)
                    done += 1
    for wid in (wid for wid, s in scored if s is None):
        with contextlib.suppress(AlreadyLabelledError):
            queue.skip(wid, labeller)
    return done
