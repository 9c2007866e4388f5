"""Fewer labels: the options that attack the 100-label failure, one at a time, on tuned and held-out maps.

    python -m experiments.study_fewer --seeds 5                      # DEFAULT on the report's map
    python -m experiments.study_fewer --seeds 5 --layouts 100,101,102,103,104   # on the held-out layouts
    python -m experiments.study_fewer --conditions b100,b100-explore --seeds 2  # a pilot

The failure at 100 labels (RESULTS.md's headline table): the budget runs out while the agent still meets
states the model was never told about. Every condition is the library's default fit and gate (optimism 0.5,
the budget over the first half of the run, ``budget_horizon=0.5``) with the noise-free ``discrete`` scorer
unless it says otherwise. ``-explore`` adds the state-novelty bonus (``FeedbackConfig.explore``, PEBBLE's
k-nearest-neighbour state entropy) that fades over the first half of the run (``-explore-long``: over all of
it), so the agent reaches more of the map while the first labels are asked. ``-return`` takes a quarter of
the gate's picks by the highest predicted window return (``FeedbackConfig.return_fraction``): the windows the
agent is drawn to, where an over-estimate it climbs and stays on is what a label corrects. The labellers of
``experiments.study_labellers`` (``noisy-1``, ``panel``, ``stuck-is-bad``) show whether either helps people.

Writes ``results/fewer/`` (``results.json``, ``results.csv``, ``curves.png``, ``curves_vs_labels.png``,
``table.md``).
"""

from __future__ import annotations

import sys
from typing import Any

from experiments.core_study import FEEDBACK_NOW, study_main

EARLY = {**FEEDBACK_NOW, "budget_horizon": 0.5}
EXPLORE = {"explore": 1.0, "explore_horizon": 0.5}
CONDITIONS: dict[str, dict[str, Any]] = {}
for budget in (25, 50, 100, 200):
    CONDITIONS[f"b{budget}"] = {**EARLY, "budget": budget}
    CONDITIONS[f"b{budget}-explore"] = {**EARLY, "budget": budget, **EXPLORE}
CONDITIONS.update(
    {
        # a quarter of the gate's picks by predicted return: the windows the agent is drawn to
        "b100-return": {**EARLY, "budget": 100, "return_fraction": 0.25},
        "b100-return-0.5": {**EARLY, "budget": 100, "return_fraction": 0.5, "uniform_fraction": 0.25},
        "b200-return": {**EARLY, "return_fraction": 0.25},
        "noisy-1-return": {**EARLY, "scorer": "noisy", "noise_std": 1.0, "return_fraction": 0.25},
        "panel-return": {**EARLY, "scorer": "panel", "return_fraction": 0.25},
        "stuck-is-bad-return": {**EARLY, "scorer": "stuck-is-bad", "return_fraction": 0.25},
        "b100-explore-0.3": {**EARLY, "budget": 100, "explore": 0.3, "explore_horizon": 0.5},
        "b100-explore-long": {**EARLY, "budget": 100, "explore": 1.0, "explore_horizon": 1.0},
        "b100-explore-3": {**EARLY, "budget": 100, "explore": 3.0, "explore_horizon": 1.0},
        "noisy-1-explore": {**EARLY, "scorer": "noisy", "noise_std": 1.0, **EXPLORE},
        "stuck-is-bad-explore": {**EARLY, "scorer": "stuck-is-bad", **EXPLORE},
        "panel-explore": {**EARLY, "scorer": "panel", **EXPLORE},
        "panel-calibrated-explore": {**EARLY, "scorer": "panel", "calibration": "affine", **EXPLORE},
    }
)
DEFAULT = (  # what RESULTS.md study 10 shows
    "b100", "b100-explore", "b100-explore-long", "b100-return", "b200-explore",
    "noisy-1-explore", "noisy-1-return", "panel-explore", "panel-return",
    "stuck-is-bad-explore", "stuck-is-bad-return",
)  # fmt: skip


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--conditions" not in argv:
        argv = ["--conditions", ",".join(DEFAULT), *argv]
    return study_main(CONDITIONS, "results/fewer", "Fewer labels: success vs transitions", __doc__, argv)


if __name__ == "__main__":
    main()
