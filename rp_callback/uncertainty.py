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


class UncertaintyGate:
    """Decides, for a batch of candidate windows, which to queue for scoring.

    Uncertainty is the ensemble variance of the predicted window *return*: the quantity a label constrains, in
    the units of the label target. Modes (``FeedbackConfig.gate``):

    - ``"budget"``: a schedule allows ``label_budget * min(1, f0 + (1 - f0) * t / (h * T))`` labels by step t
      of a T-step run (f0 = ``initial_fraction``, h = ``budget_horizon``); each call asks for the most
      uncertain candidates up to what the schedule allows now.
    - ``"threshold"``: every candidate whose variance exceeds ``threshold``, capped by the budget if one is set.

    In both, ``uniform_fraction`` of the picks are drawn uniformly from the candidates not picked by variance,
    so the labelled set also covers what the ensemble is wrongly sure about.
    """

    def __init__(self, config: FeedbackConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.asked = 0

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

    def select(self, variances: np.ndarray, step: int, total_steps: int) -> GateDecision:
        """Picks candidates to queue; ``variances`` is (N,) and finite. Updates the count of labels asked."""
        n = len(variances)
        room = max(0, self.allowed(step, total_steps) - self.asked)
        if n == 0 or room == 0:
            return GateDecision(np.zeros(0, dtype=np.int64), float("nan"))
        order = np.argsort(-variances, kind="stable")
        if self.config.gate == "threshold":
            eligible = int((variances > self.config.threshold).sum())
            k = min(room, eligible)
        else:
            k = min(room, n)
        n_uniform = int(round(k * self.config.uniform_fraction))
        by_var = order[: k - n_uniform]
        rest = order[k - n_uniform :]
        uniform = (
            self.rng.choice(rest, size=min(n_uniform, len(rest)), replace=False) if n_uniform else rest[:0]
        )
        picked = np.concatenate([by_var, uniform]).astype(np.int64)
        self.asked += len(picked)
        threshold = float(variances[by_var[-1]]) if len(by_var) else float("nan")
        return GateDecision(picked, threshold)
