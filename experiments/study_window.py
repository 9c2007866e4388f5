"""Window length (the report's fig. 9): how long should a scored window be?

    python -m experiments.study_window             # W = 1, 3, 5, 10, 20; 3 seeds; 200 labels each (~15 min)
    python -m experiments.study_window --quick     # a smoke run

Two measurements at the same number of labels (200 discrete scores on one 1..10 scale, the window's return
range -W..W mapped onto it):

- **RP accuracy**, offline: the potential-form RP fit on 200 random-walk windows of length W; correlation of
  its per-step reward with the true per-step reward (`progress`) on 5,000 held-out random-walk steps, and of
  its potential with the true one (-BFS distance) over every free cell.
- **Agent success**, online: PPO on sparse reward + the callback with W-step windows, 300K transitions.

Writes ``results/window_len/``: the online study's files (``results.json``, ``results.csv``, ``curves.png``,
``table.md``) and ``accuracy.json`` / ``accuracy.md`` for the offline fits.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.core_study import FEEDBACK_NOW, study_main
from experiments.envs import FourRoomsEnv, random_walk_windows
from experiments.outputs import write_json
from experiments.reward_maps import potential_map
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.window import stack_windows

LENGTHS = (1, 3, 5, 10, 20)
LABELS = 200
CONDITIONS = {f"w{w}": {**FEEDBACK_NOW, "budget": LABELS, "window_len": w} for w in LENGTHS}


def accuracy(window_len: int, labels: int, seed: int, held_out: list[Any]) -> dict[str, float]:
    """Fits the RP on ``labels`` random-walk windows of ``window_len`` steps; its per-step and map accuracy."""
    torch.manual_seed(seed)
    env = FourRoomsEnv()
    scorer = SimulatedScorer("discrete", -window_len, window_len)
    train = LabelSet()
    for w in random_walk_windows(labels, window_len=window_len, seed=1000 + seed):
        train.add(w, scorer.score(w))  # type: ignore[arg-type]
    model = RewardModel(env.observation_space, env.action_space, RewardNetConfig(), seed=seed)
    fit = fit_reward_model(model, *train.batch(), np.random.default_rng(seed))
    b = stack_windows(held_out)
    m = b["mask"]
    pred, _ = model.predict_steps(b["obs"][m], b["actions"][m], b["next_obs"][m])
    truth = np.stack([w.truth for w in held_out])[m]
    phi = potential_map(model, env)
    free = ~env.walls
    return {
        "window_len": window_len,
        "seed": seed,
        "step_corr": float(np.corrcoef(pred, truth)[0, 1]) if pred.std() > 0 else 0.0,
        "potential_corr": float(np.corrcoef(phi[free], -env.dist[free].astype(float))[0, 1]),
        "val_loss": float(fit["val_loss"]),
    }


def offline_accuracy(out: Path, seeds: int, labels: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    held_out = random_walk_windows(500, window_len=10, seed=99)  # 5,000 steps from states all over the map
    rows = [accuracy(w, labels, s, held_out) for w in LENGTHS for s in range(seeds)]
    summary: dict[str, Any] = {"labels": labels, "seeds": seeds, "runs": rows, "mean": {}}
    lines = ["| W | per-step corr (mean, min-max) | potential corr (mean) |", "|---|---|---|"]
    for w in LENGTHS:
        rs = [r for r in rows if r["window_len"] == w]
        sc = np.array([r["step_corr"] for r in rs])
        pc = float(np.mean([r["potential_corr"] for r in rs]))
        summary["mean"][str(w)] = {"step_corr": float(sc.mean()), "potential_corr": pc}
        lines.append(f"| {w} | {sc.mean():.2f} ({sc.min():.2f}-{sc.max():.2f}) | {pc:.2f} |")
    write_json(out / "accuracy.json", summary)
    (out / "accuracy.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return summary


def main(argv: list[str] | None = None) -> dict[str, Any]:
    results = study_main(
        CONDITIONS,
        "results/window_len",
        f"Window length, {LABELS} labels: success vs transitions",
        __doc__,
        argv,
    )
    quick = results["settings"]["quick"]
    acc = offline_accuracy(Path(results["settings"]["out"]), 1 if quick else 3, 20 if quick else LABELS)
    return {**results, "accuracy": acc}


if __name__ == "__main__":
    main(sys.argv[1:])
