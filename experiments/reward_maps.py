"""Predicted vs true reward over the four-rooms map (the report's fig. 17), for RPs fit on few and more windows.

    python -m experiments.reward_maps                  # 50 and 200 windows, 3 seeds each (about a minute)
    python -m experiments.reward_maps --quick          # a smoke run
    python -m experiments.reward_maps --layout 101     # on a generated four-rooms layout

Windows are random walks from random free cells, scored by the discrete simulated scorer on the `progress`
truth; the fitted potential-form RP's Phi per cell is drawn beside the true potential (-BFS distance), and
its correlation with it is saved. Writes ``<out>/maps.png`` and ``<out>/summary.json``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.cli import parse_args
from experiments.envs import MOVES, FourRoomsEnv, random_walk_windows
from experiments.outputs import write_json
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig
from rp_callback.trainer import LabelSet, fit_reward_model


@dataclass
class MapArgs:
    windows: str = "50,200"  # comma-separated label counts
    seeds: int = 3
    out: str = "results/reward_maps"
    quick: bool = False
    layout: int = 0  # the four-rooms map (0: the report's)


def potential_map(model: RewardModel, env: FourRoomsEnv) -> np.ndarray:
    """The ensemble-mean Phi of every free cell of the env's layout, (30, 30) with NaN on walls."""
    free, cell_obs = env.free_cells()
    obs = torch.as_tensor(cell_obs)
    with torch.no_grad():
        phi = (model.f(model.feat.obs(obs)) - model.phi_center[:, None]).mean(0).numpy()
    out = np.full(env.walls.shape, np.nan)
    out[tuple(free.T)] = phi
    return out


def map_corr(model: RewardModel, env: FourRoomsEnv) -> float:
    """The correlation of the model's Phi with the true potential (minus the BFS distance) over every free cell:
    how well the model knows the whole map, whichever windows it was fit on."""
    phi = potential_map(model, env)
    ok = ~np.isnan(phi)
    return float(np.corrcoef(phi[ok], -env.dist[ok].astype(float))[0, 1])


def peak_distance(model: RewardModel, env: FourRoomsEnv) -> int:
    """How many steps from the goal the model's Phi is highest (0: at the goal).

    An agent climbs Phi and is paid the goal only once, so a peak a few cells short of the goal is where a
    run that fails stops: in the studies a failed run ends near its peak's distance.
    """
    phi = potential_map(model, env)
    at = np.unravel_index(np.nanargmax(phi), phi.shape)
    return int(env.dist[at])


def local_maxima(model: RewardModel, env: FourRoomsEnv) -> list[tuple[int, int]]:
    """The free cells other than the goal where the model's Phi is at least that of every free neighbour.

    The true potential (minus the BFS distance) has none: every other cell has a neighbour one step closer.
    A learned one that rises toward the goal as the crow flies has them beside walls that face the goal's side,
    and an agent that climbs Phi can stop there even when the highest Phi is at the goal.
    """
    phi = potential_map(model, env)
    out = []
    rows, cols = phi.shape
    for r, c in zip(*np.nonzero(~np.isnan(phi)), strict=True):
        if (r, c) == tuple(env.goal):
            continue
        near = [
            phi[r + dr, c + dc]
            for dr, dc in MOVES
            if 0 <= r + dr < rows and 0 <= c + dc < cols and not np.isnan(phi[r + dr, c + dc])
        ]
        if near and phi[r, c] >= max(near):
            out.append((int(r), int(c)))
    return out


def run(a: MapArgs) -> dict[str, Any]:
    torch.set_num_threads(1)
    env = FourRoomsEnv(layout=a.layout)
    truth = np.where(env.walls, np.nan, -env.dist.astype(float))
    counts = [int(n) for n in a.windows.split(",")] if not a.quick else [10]
    seeds = 1 if a.quick else a.seeds
    scorer = SimulatedScorer("discrete", -10, 10)
    rows, maps = [], {}
    for n in counts:
        for seed in range(seeds):
            labels = LabelSet()
            for w in random_walk_windows(n, seed=1000 + seed, layout=a.layout):
                labels.add(w, scorer.score(w))  # type: ignore[arg-type]
            model = RewardModel(env.observation_space, env.action_space, RewardNetConfig(), seed=seed)
            fit = fit_reward_model(model, *labels.batch(), np.random.default_rng(seed))
            rows.append(
                {
                    "windows": n,
                    "seed": seed,
                    "corr_with_true_potential": map_corr(model, env),
                    "val_loss": fit["val_loss"],
                }
            )
            maps.setdefault(n, potential_map(model, env))
    out = Path(a.out)
    summary = {
        "settings": asdict(a),
        "runs": rows,
        "mean_corr": {
            str(n): float(np.mean([r["corr_with_true_potential"] for r in rows if r["windows"] == n]))
            for n in counts
        },
    }
    write_json(out / "summary.json", summary)
    _plot(out / "maps.png", truth, maps, summary["mean_corr"], env.goal)
    print(json.dumps(summary["mean_corr"]))
    return summary


def _plot(
    path: Path, truth: np.ndarray, maps: dict[int, np.ndarray], corr: dict[str, float], goal: tuple[int, int]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(maps) + 1, figsize=(4 * (len(maps) + 1), 4))
    panels = [("true potential (-BFS distance)", truth)] + [
        (f"learned Phi, {n} windows (corr {corr[str(n)]:.2f})", m) for n, m in maps.items()
    ]
    for ax, (title, img) in zip(np.atleast_1d(axes), panels, strict=True):
        ax.imshow(img, cmap="viridis")
        ax.plot(goal[1], goal[0], "r*", markersize=10)
        ax.set_title(title, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    run(parse_args(MapArgs, doc=__doc__))
