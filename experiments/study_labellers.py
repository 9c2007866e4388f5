"""Labellers who are people (issue: real labellers are not a perfect scorer): four rooms, 200 labels.

    python -m experiments.study_labellers --seeds 5       # every condition x 5 seeds, 300K transitions each
    python -m experiments.study_labellers --quick         # a smoke run
    python -m experiments.study_labellers --early --seeds 5  # EARLY_CONDITIONS into results/labellers_early

The labellers (``labeller.people``): the noise-free ``discrete`` scorer; ``noisy`` with 1 score point of
Gaussian noise; the three-person ``panel`` (harsh: the lower half of the scale; generous: the upper half;
careless: noise 1.5 and 10% random scores), each window labelled by one of them under their name; ``stuck-is-bad``, who scores a window where the agent
stands still 1-3 whatever its progress, as people do. Each with
the library's plain fit (MSE, one pooled scale) and with the fit for people (``calibration="affine"``: one
map of the scale per labeller, fitted with the model; ``rank_weight=0.5``: half of the loss from the order of
each labeller's own scores), and with calibration alone. ``experiments.people_offline`` compares more
options offline.

Writes ``results/labellers/`` (``results.json``, ``results.csv``, ``curves.png``, ``curves_vs_labels.png``,
``table.md``).
"""

from __future__ import annotations

import sys
from typing import Any

from experiments.core_study import FEEDBACK_NOW, study_main

PEOPLE_FIT = {"calibration": "affine", "rank_weight": 0.5}
LABELLERS = {
    "discrete": {},
    "noisy-1": {"scorer": "noisy", "noise_std": 1.0},
    "panel": {"scorer": "panel"},
    "stuck-is-bad": {"scorer": "stuck-is-bad"},
}
FITS = {"": {}, "-people-fit": PEOPLE_FIT, "-calibrated": {"calibration": "affine"}}
CONDITIONS = {
    f"{name}{suffix}": {**FEEDBACK_NOW, **labeller, **fit}
    for name, labeller in LABELLERS.items()
    for suffix, fit in FITS.items()
}
# The budget spent over the first half of the run (the library's default budget_horizon, where the studies
# above spend it over 0.8): the agent then trains on a reward that no longer moves for half the run.
EARLY = {**FEEDBACK_NOW, "budget_horizon": 0.5}
# The page's examples as labels, with a walk into the goal from each of its open sides (study 16).
SIDES = {"fit_examples": True, "goal_sides": True}
CONDITIONS.update(
    {
        "discrete-early": EARLY,
        "noisy-1-early": {**EARLY, **LABELLERS["noisy-1"]},
        # the optimism bonus only where members disagree more than on 90% of labelled states
        "noisy-1-early-floor": {**EARLY, **LABELLERS["noisy-1"], "optimism_floor": 0.9},
        "panel-early": {**EARLY, **LABELLERS["panel"]},
        "panel-calibrated-early": {**EARLY, **LABELLERS["panel"], "calibration": "affine"},
        "stuck-is-bad-early": {**EARLY, **LABELLERS["stuck-is-bad"]},
        # a learned cost for every step that changes nothing (RewardNetConfig.still_cost)
        "stuck-is-bad-early-still-cost": {**EARLY, **LABELLERS["stuck-is-bad"], "still_cost": True},
        "panel-calibrated-weighed-early": {
            **EARLY,
            **LABELLERS["panel"],
            "calibration": "affine",
            "weigh_labellers": True,
        },
        # a fresh PPO agent once the budget is spent and fitted, on the finished reward
        "discrete-early-reset": {**EARLY, "reset_agent": True},
        # each fit joined a rollout later (fit_overlap=1): does learning keep its spread? (the cost issue)
        "discrete-early-overlap": {**EARLY, "fit_overlap": 1},
        # gamma * Phi(s') - Phi(s), Phi from its top and 0 once the goal ends the episode: a peak of Phi short
        # of the goal can no longer hold the agent (FeedbackConfig.potential_discount)
        "discrete-early-discount": {**EARLY, "potential_discount": True},
        # a smaller learned reward beside the goal's +1: a ridge short of the goal is worth less than reaching it
        # (a trap needs the ridge's excess over the goal's Phi, times reward_scale / sigma, above the +1)
        "discrete-early-scale005": {**EARLY, "reward_scale": 0.05},
        "discrete-early-scale003": {**EARLY, "reward_scale": 0.03},
        "noisy-1-early-reset": {**EARLY, **LABELLERS["noisy-1"], "reset_agent": True},
        # The learned reward fading to 0 over the second half of the run, once the budget is spent: the agent
        # finishes on the env's reward alone, so a potential that peaks short of the goal stops holding it.
        "discrete-early-fade": {**EARLY, "reward_fade": 0.5},
        "noisy-1-early-fade": {**EARLY, **LABELLERS["noisy-1"], "reward_fade": 0.5},
        # The first three windows that reach the goal asked whatever their variance (terminal_first)
        "discrete-early-first3": {**EARLY, "terminal_first": 3},
        "noisy-1-early-first3": {**EARLY, **LABELLERS["noisy-1"], "terminal_first": 3},
        "stuck-is-bad-early-first3": {**EARLY, **LABELLERS["stuck-is-bad"], "terminal_first": 3},
        # ... and the agent re-initialised once the budget is spent and fitted, so it learns from the finished
        # potential rather than from the policy that the changing one left it with
        "discrete-early-first3-reset": {**EARLY, "terminal_first": 3, "reset_agent": True},
        "noisy-1-early-first3-reset": {
            **EARLY,
            **LABELLERS["noisy-1"],
            "terminal_first": 3,
            "reset_agent": True,
        },
        # a quarter of the gate's picks (at least one) for windows that end at the goal: the goal's own Phi is
        # the least known value on the map while the budget is spent (FeedbackConfig.terminal_fraction)
        "discrete-early-terminal": {**EARLY, "terminal_fraction": 0.25},
        "noisy-1-early-terminal": {**EARLY, **LABELLERS["noisy-1"], "terminal_fraction": 0.25},
        "panel-early-terminal": {**EARLY, **LABELLERS["panel"], "terminal_fraction": 0.25},
        # the reward model reads the map's graph-Laplacian eigenvectors beside the position (an oracle of a
        # representation learned from transitions: a wall separates cells in it); the agent reads the position
        "discrete-early-graph": {**EARLY, "obs": "graph"},
        "noisy-1-early-graph": {**EARLY, **LABELLERS["noisy-1"], "obs": "graph"},
        # reaching the goal paid as if the goal's Phi were the highest on the labelled states (success_top):
        # no ridge short of the goal can be worth more than finishing
        "discrete-early-top": {**EARLY, "success_top": True},
        "noisy-1-early-top": {**EARLY, **LABELLERS["noisy-1"], "success_top": True},
        "panel-early-top": {**EARLY, **LABELLERS["panel"], "success_top": True},
        "stuck-is-bad-early-top": {**EARLY, **LABELLERS["stuck-is-bad"], "success_top": True},
        # ... with the state-novelty bonus over the first half (study 10's explore=1.0): a run that never meets
        # the goal cannot be helped by what reaching it pays
        "discrete-early-top-explore": {**EARLY, "success_top": True, "explore": 1.0},
        "noisy-1-early-top-explore": {**EARLY, **LABELLERS["noisy-1"], "success_top": True, "explore": 1.0},
        # the page's examples and one that walks into the goal fit as labels, the budget's first four
        # (FeedbackConfig.fit_examples): the goal's Phi is known before any agent of the run finds the goal
        "discrete-early-examples": {**EARLY, "fit_examples": True},
        "noisy-1-early-examples": {**EARLY, **LABELLERS["noisy-1"], "fit_examples": True},
        # ... and finishing paid as the top wherever the agent finishes (success_top), for a potential the
        # examples carry on past a goal inside its room
        "discrete-early-examples-top": {**EARLY, "fit_examples": True, "success_top": True},
        "panel-early-examples": {**EARLY, **LABELLERS["panel"], "fit_examples": True},
        "stuck-is-bad-early-examples": {**EARLY, **LABELLERS["stuck-is-bad"], "fit_examples": True},
        # the library's defaults at smaller budgets: success against labels (the fewer-labels issue's curve)
        **{f"discrete-early-b{b}": {**EARLY, "budget": b} for b in (25, 50, 100)},
        **{
            f"discrete-early-b{b}-examples": {**EARLY, "budget": b, "fit_examples": True}
            for b in (25, 50, 100)
        },
        # ... with a walk into the goal from each open side (goal_sides), so no approach's rise is carried on
        # past the goal
        **{
            f"{who}-early-examples-sides": {**EARLY, **labeller, **SIDES}
            for who, labeller in LABELLERS.items()
        },
        **{f"discrete-early-b{b}-examples-sides": {**EARLY, "budget": b, **SIDES} for b in (25, 50, 100)},
        # ... and the last 3 steps into the goal from each side, for a potential flat on top (study 16)
        "discrete-early-b100-examples-sides-last3": {**EARLY, "budget": 100, **SIDES, "goal_last": 3},
        "noisy-1-early-b100-examples": {**EARLY, **LABELLERS["noisy-1"], "budget": 100, "fit_examples": True},
        "noisy-1-early-terminal-floor": {
            **EARLY,
            **LABELLERS["noisy-1"],
            "terminal_fraction": 0.25,
            "optimism_floor": 0.9,
        },
    }
)


# What ``--early`` runs: the labellers with the budget spent over the first half, and the options for people.
EARLY_CONDITIONS = (
    "discrete-early",
    "noisy-1-early",
    "noisy-1-early-floor",
    "panel-early",
    "panel-calibrated-early",
    "panel-calibrated-weighed-early",
    "stuck-is-bad-early",
    "stuck-is-bad-early-still-cost",
)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--early" in argv:  # the same as --conditions <EARLY_CONDITIONS> --out results/labellers_early
        argv.remove("--early")
        argv = ["--conditions", ",".join(EARLY_CONDITIONS), "--out", "results/labellers_early", *argv]
    return study_main(CONDITIONS, "results/labellers", "Labellers: success vs transitions", __doc__, argv)


if __name__ == "__main__":
    main()
