"""Window labels vs whole-episode labels: at the same number of labels, do 10-step windows beat whole
episodes (the trajectory-feedback setting, one score per episode)?

    python -m experiments.study_episode           # 4 conditions x 3 seeds, 300K transitions each (~12 min)
    python -m experiments.study_episode --quick   # a smoke run

- ``windows-b<n>``: 10-step windows, the return range -10..10 mapped onto 1..10.
- ``episodes-b<n>``: one window per episode (window length = the 180-step time limit; an episode that reaches
  the goal early gives a shorter, masked window), its `progress` return mapped onto 1..10 over -46..46 (46 is
  the largest BFS distance, so the largest possible progress).

Both use the discrete scorer, the potential-form RP and the label-budget gate. Writes ``results/episode/``.
"""

from __future__ import annotations

import sys
from typing import Any

from experiments.core_study import FEEDBACK_NOW, study_main

BUDGETS = (100, 200)
CONDITIONS = {
    **{f"windows-b{b}": {**FEEDBACK_NOW, "budget": b} for b in BUDGETS},
    **{
        f"episodes-b{b}": {**FEEDBACK_NOW, "budget": b, "window_len": 180, "score_range": 46.0}
        for b in BUDGETS
    },
}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return study_main(CONDITIONS, "results/episode", "Window vs whole-episode labels", __doc__, argv)


if __name__ == "__main__":
    main(sys.argv[1:])
