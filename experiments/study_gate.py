"""The uncertainty gate (the report's figs. 10-12): fixed variance thresholds vs the label-budget gate vs
uniformly random selection.

    python -m experiments.study_gate              # 5 conditions x 3 seeds, 300K transitions each (~15 min)
    python -m experiments.study_gate --quick      # a smoke run

- ``budget-b200``: the default gate: the most uncertain windows at a rate that spends 200 labels over the run
  (a quarter of the picks uniform, for coverage).
- ``random-b200``: the same schedule and count, every pick uniform: the control for "does uncertainty help".
- ``threshold-<t>``: the report's gate: every window whose ensemble variance (label units^2) exceeds t, capped
  at 1,000 labels. The label count is an outcome here, so compare these by labels asked and success.

Writes ``results/gate/``: ``results.json`` (labels asked, RP held-out loss, success per run), ``results.csv``,
``curves.png``, ``curves_vs_labels.png`` and ``table.md``.
"""

from __future__ import annotations

import sys
from typing import Any

from experiments.core_study import FEEDBACK_NOW, study_main

THRESHOLDS = (0.1, 0.03, 0.01)
CONDITIONS = {
    "budget-b200": FEEDBACK_NOW,
    "random-b200": {**FEEDBACK_NOW, "uniform_fraction": 1.0},
    **{
        f"threshold-{t:g}": {
            **FEEDBACK_NOW,
            "gate": "threshold",
            "threshold": t,
            "budget": 1000,
            "uniform_fraction": 0.0,
        }
        for t in THRESHOLDS
    },
}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return study_main(CONDITIONS, "results/gate", "Gate: success vs transitions", __doc__, argv)


if __name__ == "__main__":
    main(sys.argv[1:])
