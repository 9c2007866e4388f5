"""Simulated scorers: label windows from the env's ground truth, on the same 1..10 scale as people."""

from __future__ import annotations

from typing import Literal

import numpy as np

from rp_callback.config import SCORE_HIGH, SCORE_LOW
from rp_callback.queue import FeedbackQueue
from rp_callback.scoring import Scorer, score_pending
from rp_callback.window import Window

__all__ = ["Scorer", "SimulatedScorer", "score_pending"]

ScorerMode = Literal["continuous", "discrete", "noisy"]


class SimulatedScorer:
    """Scores a window from the sum of its per-step truth.

    The window's true return R is mapped linearly from ``[low, high]`` onto exactly ``[1, 10]`` and clipped:
    ``s = 1 + 9 * (R - low) / (high - low)``. Then, by ``mode``:

    - ``"continuous"``: s as a real number.
    - ``"discrete"``: s rounded to an integer; all of 1..10 are reached over the range.
    - ``"noisy"``: ``round(s + N(0, noise_std))`` clipped to 1..10, an integer; noise is in score points.

    Args:
        mode: see above.
        low, high: the window-return range mapped onto 1..10 (for four-rooms ``progress`` with 10-step
            windows, -10 and 10).
        noise_std: Gaussian noise in score points ("noisy" mode; also allowed for "continuous").
        seed: seeds the noise.
    """

    def __init__(
        self,
        mode: ScorerMode = "discrete",
        low: float = -10.0,
        high: float = 10.0,
        noise_std: float = 0.0,
        seed: int = 0,
    ) -> None:
        if mode not in ("continuous", "discrete", "noisy"):
            raise ValueError(f"mode must be 'continuous', 'discrete' or 'noisy', got {mode!r}")
        if not high > low:
            raise ValueError(f"high must be greater than low, got low={low}, high={high}")
        if noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {noise_std}")
        if mode == "noisy" and noise_std == 0:
            raise ValueError("mode='noisy' needs noise_std > 0 (in score points, e.g. 1.0)")
        self.mode = mode
        self.low, self.high, self.noise_std = float(low), float(high), float(noise_std)
        self.rng = np.random.default_rng(seed)
        self.name = f"sim:{mode}" + (f":{noise_std:g}" if noise_std else "")

    def score_return(self, true_return: float) -> float:
        """The score for a window whose truth sums to ``true_return``."""
        s = SCORE_LOW + (SCORE_HIGH - SCORE_LOW) * (true_return - self.low) / (self.high - self.low)
        s = float(np.clip(s, SCORE_LOW, SCORE_HIGH))
        if self.noise_std:
            s += float(self.rng.normal(0.0, self.noise_std))
        if self.mode != "continuous":
            s = float(np.rint(s))
        return float(np.clip(s, SCORE_LOW, SCORE_HIGH))

    def score(self, window: Window) -> float | None:
        """The window's score; raises ValueError when the window carries no truth."""
        r = window.true_return
        if r is None:
            raise ValueError(
                "this window has no per-step truth, so a simulated scorer cannot score it: make the env put it "
                "in info[truth_key] (TrajectoryFeedbackCallback(truth_key=...))"
            )
        return self.score_return(r)

    def label_pending(self, queue: FeedbackQueue, run_id: int | None = None) -> int:
        """Scores every pending window of the run through the queue; returns how many it labelled."""
        return score_pending(self, queue, run_id)
