"""Scorer type (the report's figs. 13-15): continuous vs discrete vs noisy scores, on one 1..10 scale, and
the report's mismatched scales.

    python -m experiments.study_scorer            # 8 conditions x 3 seeds, 300K transitions each (~25 min)
    python -m experiments.study_scorer --quick    # a smoke run

Part 1, the label-budget gate at 200 labels, every scorer on the one 1..10 scale (a 10-step window's
`progress` return -10..10 mapped onto 1..10): ``continuous``, ``discrete`` (rounded to integers) and
``noisy-<s>`` (Gaussian noise of s score points, then rounded).

Part 2, the report's puzzle: under a fixed variance threshold its discrete user was asked ~20x fewer windows
than its perfect one. Its discrete user gave the window *mean* (rounded to 0.2) where the perfect one gave the
sum: a 10x smaller label scale. With the threshold gate (variance > 0.03 label units^2, capped at 1,000):
``thr-continuous`` and ``thr-discrete`` share our one scale; ``thr-report-mean`` reproduces the report's
discrete user (``experiments.four_rooms.ReportMeanScorer``). If scale explains it, ``thr-report-mean`` asks
far fewer windows than ``thr-continuous`` while ``thr-discrete`` asks about as many.

Writes ``results/scorer/`` (``results.json``, ``results.csv``, ``curves.png``, ``curves_vs_labels.png``,
``table.md``).
"""

from __future__ import annotations

import sys
from typing import Any

from experiments.core_study import FEEDBACK_NOW, study_main

NOISE = (0.5, 1.0, 2.0)
THRESHOLD = {"gate": "threshold", "threshold": 0.03, "budget": 1000, "uniform_fraction": 0.0}
CONDITIONS = {
    "continuous": {**FEEDBACK_NOW, "scorer": "continuous"},
    "discrete": FEEDBACK_NOW,
    **{f"noisy-{s:g}": {**FEEDBACK_NOW, "scorer": "noisy", "noise_std": s} for s in NOISE},
    "thr-continuous": {**FEEDBACK_NOW, **THRESHOLD, "scorer": "continuous"},
    "thr-discrete": {**FEEDBACK_NOW, **THRESHOLD},
    "thr-report-mean": {**FEEDBACK_NOW, **THRESHOLD, "scorer": "report-mean"},
}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return study_main(CONDITIONS, "results/scorer", "Scorer type: success vs transitions", __doc__, argv)


if __name__ == "__main__":
    main(sys.argv[1:])
