"""Repeats: windows already labelled, shown again so the agreement between scores of one window is measured.

``FeedbackConfig.repeat_fraction`` of the windows the gate asks for re-show a window the run has labelled
(``RepeatPicker``), one whose latest label is ``repeat_min_delay`` labels old or more, so it is not still
fresh in mind: in a one-person session the same person scores it again (test-retest), in a panel it may
go to another (inter-labeller). A repeat is a window row like any other, so it counts against the label
budget, and it carries the digest (``Window.digest``) of the window it repeats: a run's labels of one digest
are the scores of one window, and ``agreement`` pairs them up. Nothing else marks a repeat, so the queue's
schema is unchanged; a window another trainer of the run happened to queue as well is paired the same way,
which is as much a second measurement.

Every figure is finite or None, never NaN.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike
from sqlmodel import col, select

from rp_callback.labellers import logger_key
from rp_callback.tables import WindowRow
from rp_callback.window import Window

if TYPE_CHECKING:
    from rp_callback.queue import FeedbackQueue

MIN_CORRELATED = 3  # pairs before a correlation is given


class RepeatPicker:
    """Which labelled windows to show again, at ``fraction`` of the windows asked.

    How many a gate's picks give up to repeats is counted, not drawn: the share owed is carried from gate to
    gate, so over the run the repeats are ``fraction`` of the windows asked, give or take one (fewer when too
    few windows are labelled yet). Which windows is drawn uniformly from the distinct labelled ones that
    waited long enough, from a stream of its own (``seed``), so the gate's draws are those of a run without
    repeats until a repeat changes what is labelled; ``fraction=0`` draws nothing.

    The wait is counted in labels: a window is drawn only once ``min_delay`` labels of the run have come in
    after its latest one, whoever gave them. A repeat is queued after that and shown later still, so at least
    ``min_delay`` other labels lie between two scores of one window.

    Args:
        fraction: the share of the windows asked that are repeats (``FeedbackConfig.repeat_fraction``).
        seed: seeds the draw.
        min_delay: the labels a window waits after its latest label (``FeedbackConfig.repeat_min_delay``).
    """

    def __init__(self, fraction: float, seed: int = 0, min_delay: int = 0) -> None:
        self.fraction = fraction
        self.min_delay = min_delay
        self.rng = np.random.default_rng([seed, 0x2E9EA7])  # its own stream: the gate's is untouched
        self.labelled: dict[str, Window] = {}  # digest -> the window, in the order first labelled
        self.labels = 0  # labels noted so far
        self._latest: dict[str, int] = {}  # digest -> ``labels`` just after the window's latest label
        self._owed = 0.0

    def add_labelled(self, window: Window) -> None:
        """Notes a label of ``window``, in the order the labels came in (a repeat's label adds no window, and
        starts its wait again)."""
        digest = window.digest()
        self.labelled.setdefault(digest, window)
        self.labels += 1
        self._latest[digest] = self.labels

    def ready(self, digest: str) -> bool:
        """Whether the labelled window ``digest`` has waited ``min_delay`` labels since its latest label."""
        return self.labels - self._latest[digest] >= self.min_delay

    def how_many(self, asked: int) -> int:
        """Of ``asked`` windows the gate picked, how many to give up to repeats (at most ``asked``)."""
        if not self.fraction or not asked:
            return 0
        self._owed += self.fraction * asked
        n = min(asked, int(self._owed + 1e-9))
        self._owed -= n
        return n

    def draw(self, n: int, still_open: set[str]) -> list[Window]:
        """Up to ``n`` distinct labelled windows that waited ``min_delay`` labels, uniformly, none whose digest
        is in ``still_open`` (a copy waiting for its score: never shown twice at once); a shortfall is owed to
        the next gate."""
        pool = [w for d, w in self.labelled.items() if d not in still_open and self.ready(d)] if n else []
        k = min(n, len(pool))
        self._owed += n - k
        if not k:
            return []
        return [pool[i] for i in sorted(self.rng.choice(len(pool), size=k, replace=False).tolist())]


def open_digests(queue: FeedbackQueue, run_id: int) -> set[str]:
    """The digests of the run's windows still waiting for a score (pending or leased)."""
    q = select(WindowRow.digest).where(
        WindowRow.run_id == int(run_id), col(WindowRow.status).in_(("pending", "leased"))
    )

    def attempt(_n: int) -> set[str]:
        with queue.engine.connect() as conn:
            return {d for d in conn.execute(q).scalars() if d is not None}

    return queue._retrying(attempt)  # on a server, a lost connection is retried as the queue's own reads are


@dataclass(frozen=True)
class Agreement:
    """How closely pairs of scores of one window agree.

    Attributes:
        pairs: the number of pairs.
        mean_abs_diff: the mean absolute difference of a pair's scores, score points (None: no pair).
        correlation: Pearson's r of the pairs, each counted in both orders where the pair has no order (the
            double-entry intraclass correlation); None below ``MIN_CORRELATED`` pairs or without spread.
    """

    pairs: int = 0
    mean_abs_diff: float | None = None
    correlation: float | None = None

    @classmethod
    def of(cls, a: ArrayLike, b: ArrayLike, ordered: bool = False) -> Agreement:
        """The agreement of the pairs ``(a[i], b[i])``; ``ordered``: ``a`` is one side's (r of a against b)."""
        x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        if not len(x):
            return cls()
        r = None
        if len(x) >= MIN_CORRELATED:
            u, v = (x, y) if ordered else (np.concatenate([x, y]), np.concatenate([y, x]))
            if u.std() > 0 and v.std() > 0:
                r = _finite(np.corrcoef(u, v)[0, 1])
        return cls(len(x), _finite(np.abs(x - y).mean()), r)

    def logger_figures(self, prefix: str) -> dict[str, float]:
        """``<prefix>/pairs``, ``/mean_abs_diff`` and ``/correlation``, the defined ones."""
        values = {
            "pairs": float(self.pairs),
            "mean_abs_diff": self.mean_abs_diff,
            "correlation": self.correlation,
        }
        return {f"{prefix}/{k}": v for k, v in values.items() if v is not None}


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


@dataclass(frozen=True)
class ScorePairs:
    """Every pair of labels of one window: (P,) arrays of each side's score and labeller."""

    score_a: np.ndarray
    score_b: np.ndarray
    who_a: np.ndarray
    who_b: np.ndarray

    @classmethod
    def of(cls, keys: Sequence[str | None], labellers: Sequence[str], scores: Sequence[float]) -> ScorePairs:
        """The pairs among labels with the same key (a window's digest; None: unknown, never paired)."""
        groups: dict[str, list[int]] = {}
        for n, key in enumerate(keys):
            if key is not None:
                groups.setdefault(key, []).append(n)
        pairs = [p for idx in groups.values() if len(idx) > 1 for p in itertools.combinations(idx, 2)]
        i, j = (np.array([p[k] for p in pairs], dtype=np.int64) for k in (0, 1))
        s, who = np.asarray(scores, dtype=np.float64), np.asarray(labellers, dtype=object)
        return cls(s[i], s[j], who[i], who[j])

    @property
    def same(self) -> np.ndarray:
        """(P,) bool: both labels by one labeller."""
        return np.asarray(self.who_a == self.who_b, dtype=bool)

    def test_retest(self, labeller: str | None = None) -> Agreement:
        """Pairs by one labeller (``labeller``, or anyone)."""
        mine = self.same if labeller is None else self.same & (self.who_a == labeller)
        return Agreement.of(self.score_a[mine], self.score_b[mine])

    def inter_labeller(self) -> Agreement:
        """Pairs by two different labellers."""
        other = ~self.same
        return Agreement.of(self.score_a[other], self.score_b[other])

    def with_others(self, labeller: str) -> Agreement:
        """Pairs of ``labeller``'s score and another labeller's, r of theirs against the other's."""
        a, b = ~self.same & (self.who_a == labeller), ~self.same & (self.who_b == labeller)
        theirs = np.concatenate([self.score_a[a], self.score_b[b]])
        others = np.concatenate([self.score_b[a], self.score_a[b]])
        return Agreement.of(theirs, others, ordered=True)

    def logger_figures(self) -> dict[str, float]:
        """The run's ``agreement/{test_retest,inter_labeller}/{pairs,mean_abs_diff,correlation}``, once a
        window has two labels."""
        if not len(self.score_a):
            return {}
        return {
            **self.test_retest().logger_figures("agreement/test_retest"),
            **self.inter_labeller().logger_figures("agreement/inter_labeller"),
        }

    def labeller_figures(self) -> dict[str, float]:
        """Each paired labeller's own agreement, ``labeller/<logger_key(name)>/{test_retest,with_others}/
        {pairs,mean_abs_diff,correlation}``: their pairs of their own scores of one window, and their score
        against another labeller's of the same window (``with_others``), for every labeller with a pair of
        either kind."""
        out: dict[str, float] = {}
        for name in sorted(set(self.who_a.tolist()) | set(self.who_b.tolist())):
            prefix = f"labeller/{logger_key(name)}"
            out.update(self.test_retest(name).logger_figures(f"{prefix}/test_retest"))
            out.update(self.with_others(name).logger_figures(f"{prefix}/with_others"))
        return out


def repeat_count(keys: Sequence[str | None]) -> int:
    """How many of the labels (in ``keys``, one window digest each) are of a window labelled before them."""
    seen: set[str] = set()
    n = 0
    for key in keys:
        if key is not None:
            n += key in seen
            seen.add(key)
    return n
