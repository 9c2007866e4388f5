"""The uncertainty gate: which windows are worth a person's label."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rp_callback.config import FeedbackConfig


@dataclass(frozen=True)
class GateDecision:
    """Which candidates to ask about, and the variance the decision drew its line at (label units^2)."""

    picked: np.ndarray  # (n_picked,) indices into the candidates, most uncertain first
    threshold: float  # variance of the least uncertain window picked by variance (NaN if none)
    forced: int = 0  # how many of the first picks were taken for ending their episode (terminal_first or
    # terminal_fraction), whatever their variance: the caller must queue them, not trade them for repeats


class UncertaintyGate:
    """Decides, for a batch of candidate windows, which to queue for scoring.

    Uncertainty is the ensemble variance of the predicted window *return*: the quantity a label constrains, in
    the units of the label target. Modes (``FeedbackConfig.gate``):

    - ``"budget"``: a schedule allows ``label_budget * min(1, f0 + (1 - f0) * t / (h * T))`` labels by step t
      of a T-step run (f0 = ``initial_fraction``, h = ``budget_horizon``); each call asks for the most
      uncertain candidates up to what the schedule allows now.
    - ``"threshold"``: every candidate whose variance exceeds ``threshold``, capped by the budget if one is set.

    In both, ``return_fraction`` of the picks are the candidates with the highest predicted return among
    those not picked by variance (where the agent is drawn: an over-estimate there is what it exploits), and
    ``uniform_fraction`` are drawn uniformly from the rest, so the labelled set also covers what the ensemble
    is wrongly sure about. Before all of these, ``terminal_fraction`` of the picks (at least one) go to the
    candidates whose last step ended their episode by termination (``terminal``), most uncertain first; and
    until ``terminal_first`` such windows have been asked, every one a gate sees is (within what the schedule
    allows at that gate, in threshold mode too: whatever their variance). The windows ``terminal_fraction``
    takes count toward ``terminal_first``'s.
    """

    def __init__(self, config: FeedbackConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.asked = 0
        self.terminal_asked = 0  # windows asked because they end their episode by termination

    def allowed(self, step: int, total_steps: int) -> int:
        """How many labels the run may have asked for by ``step`` (the whole budget for threshold mode)."""
        budget = self.config.label_budget
        if budget is None:
            return np.iinfo(np.int64).max
        if self.config.gate == "threshold":
            return budget
        frac = self.config.initial_fraction + (1 - self.config.initial_fraction) * step / max(
            1.0, self.config.budget_horizon * total_steps
        )
        return int(budget * min(1.0, frac))

    def select(
        self,
        variances: np.ndarray,
        step: int,
        total_steps: int,
        returns: np.ndarray | None = None,
        terminal: np.ndarray | None = None,
    ) -> GateDecision:
        """Picks candidates to queue; ``variances`` (and ``returns``, the ensemble-mean predicted return, needed
        when ``return_fraction`` > 0; ``terminal``, bool, which candidates end their episode by termination,
        used when ``terminal_fraction`` or ``terminal_first`` > 0) are (N,) and finite. Updates the count of
        labels asked."""
        n = len(variances)
        room = max(0, self.allowed(step, total_steps) - self.asked)
        if n == 0 or room == 0:
            return GateDecision(np.zeros(0, dtype=np.int64), float("nan"))
        order = np.argsort(-variances, kind="stable")
        owed = max(0, self.config.terminal_first - self.terminal_asked) if terminal is not None else 0
        if self.config.gate == "threshold":
            eligible = int((variances > self.config.threshold).sum())
            # the owed terminal windows are asked whatever their variance, so they widen the pick
            ends_here = int(np.sum(terminal)) if terminal is not None else 0
            k = min(room, max(eligible, min(owed, ends_here)))
        else:
            k = min(room, n)
        first = order[:0]
        n_end = max(1, int(round(k * self.config.terminal_fraction))) if self.config.terminal_fraction else 0
        n_end = max(n_end, min(k, owed))
        if n_end > 0 and k and terminal is not None:
            ends = order[np.asarray(terminal, dtype=bool)[order]]  # most uncertain first
            first = ends[:n_end]
            order = order[~np.isin(order, first)]
            k -= len(first)
            self.terminal_asked += len(first)
        n_uniform = int(round(k * self.config.uniform_fraction))
        n_return = int(round(k * self.config.return_fraction))
        if n_return and returns is None:
            raise ValueError("return_fraction > 0 needs the candidates' predicted returns")
        by_var = order[: max(0, k - n_uniform - n_return)]
        rest = order[len(by_var) :]
        if n_return:
            assert returns is not None
            ranked = rest[np.argsort(-returns[rest], kind="stable")]
            by_return, rest = ranked[:n_return], ranked[n_return:]
        else:
            by_return = rest[:0]
        uniform = (
            self.rng.choice(rest, size=min(n_uniform, len(rest)), replace=False) if n_uniform else rest[:0]
        )
        picked = np.concatenate([first, by_var, by_return, uniform]).astype(np.int64)
        self.asked += len(picked)
        threshold = float(variances[by_var[-1]]) if len(by_var) else float("nan")
        return GateDecision(picked, threshold, forced=len(first))
