"""Offline: how well each fitting option learns four rooms' potential from labellers who are people.

    python -m experiments.people_offline      # writes results/people_offline/{summary.json,table.md,*.png}

Two parts, each fitting reward models on scored windows (no agent is trained):

1. **Calibration recovers each person.** A panel of six simulated people with known slopes and offsets
   (``labeller.people.Person``) scores 400 random-walk windows spread over the map; the model is fit with
   ``calibration="affine"`` six times in a row (as a run refits when labels arrive), and the estimated
   per-person maps are plotted against the true ones. The pooled scale is the model's own, so estimates
   are compared after one common scale and shift, fitted by least squares, which the figure states.
2. **Options against labellers.** For each labeller (the noise-free discrete scorer; the noisy scorer at 1
   point; the three-person panel; the labeller who scores standing still as bad; the 99 windows scored by eye
   in the browser, ``shared/data``) and each option (plain MSE; Student-t; half ranking; calibration;
   calibration with Student-t, half ranking or each labeller weighed; a learned cost for still steps), the learned
   potential's correlation with minus the BFS distance to the goal over every free cell, over 5 seeds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from experiments.envs import FourRoomsEnv, random_walk_windows
from labeller.people import THREE_PEOPLE, Panel, Person, StuckIsBad
from rp_callback import RewardModel, RewardNetConfig, Window
from rp_callback.config import score_to_target
from rp_callback.trainer import fit_reward_model
from rp_callback.window import stack_windows

OUT = Path("results/people_offline")
BY_EYE = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "by_eye_four_rooms.npz"
OPTIONS: dict[str, dict[str, Any]] = {
    "mse": {},
    "student_t": {"loss": "student_t"},
    "rank_0.5": {"rank_weight": 0.5},
    "calibrated": {"calibration": "affine"},
    "calibrated_student_t": {"calibration": "affine", "loss": "student_t"},
    "calibrated_rank_0.5": {"calibration": "affine", "rank_weight": 0.5},
    "calibrated_weighed": {"calibration": "affine", "weigh_labellers": True},
    "still_cost": {"still_cost": True},
}
SIX_PEOPLE = (
    Person("harsh", 1.0, 5.5, noise_std=0.5),
    Person("generous", 5.5, 10.0, noise_std=0.5),
    Person("middle", 3.0, 8.0, noise_std=0.5),
    Person("wide", noise_std=0.5),
    Person("low-half", 1.0, 7.0, noise_std=0.5),
    Person("top", 4.0, 10.0, noise_std=0.5),
)


@dataclass
class Args:
    seeds: int = 5
    windows: int = 200  # scored windows per fit (part 2), as a run's label budget
    refits: int = 6  # fits in a row (calibration alternates with each)


def potential_correlation(model: RewardModel, layout: int = 0) -> float:
    """Correlation of the ensemble-mean Phi with -BFS distance to the goal over every free cell of ``layout``."""
    env = FourRoomsEnv(layout=layout)
    cells, obs = env.free_cells()
    with torch.no_grad():
        phi = model.f_of(torch.as_tensor(obs)).mean(0).numpy()
    return float(np.corrcoef(phi, -env.dist[cells[:, 0], cells[:, 1]])[0, 1])


def _model(seed: int, **options: Any) -> RewardModel:
    env = FourRoomsEnv()
    return RewardModel(env.observation_space, env.action_space, RewardNetConfig(**options), seed=seed)


def _fit(
    model: RewardModel, windows: list[Window], targets: np.ndarray, names: list[str], seed: int, refits: int
):
    rng = np.random.default_rng(seed)
    held_out = np.random.default_rng([seed, 1]).random(len(targets)) < 0.2
    for _ in range(refits):
        fit_reward_model(model, stack_windows(windows), targets, rng, held_out, names)


def _panel_labels(people, windows: list[Window], seed: int) -> tuple[np.ndarray, list[str]]:
    panel = Panel(people, -10, 10, seed=seed)
    rng = np.random.default_rng(seed)
    names, targets = [], []
    for w in windows:
        p = people[int(rng.integers(len(people)))]
        names.append(p.name)
        targets.append(score_to_target(p.score(panel.perfect_score(w), panel.rng)))
    return np.array(targets, dtype=np.float32), names


def _by_eye() -> tuple[list[Window], np.ndarray]:
    d = np.load(BY_EYE, allow_pickle=False)
    windows = [
        Window(d["obs"][i], d["actions"][i], d["next_obs"][i], d["mask"][i], truth=d["truth"][i])
        for i in range(len(d["score"]))
    ]
    return windows, np.array([score_to_target(s) for s in d["score"]], dtype=np.float32)


def calibration_part(a: Args) -> dict[str, Any]:
    windows = random_walk_windows(400, seed=100)
    targets, names = _panel_labels(SIX_PEOPLE, windows, seed=0)
    model = _model(0, calibration="affine")
    _fit(model, windows, targets, names, 0, a.refits)
    true = np.array([p.slope_offset for p in SIX_PEOPLE])
    est = np.array([model.calibration[p.name] for p in SIX_PEOPLE])
    # the model's pooled scale: est_a = true_a / c and est_b = true_b - est_a * d for one c, d
    c = float(true[:, 0] @ true[:, 0] / (true[:, 0] @ est[:, 0]))
    d = float(np.mean((true[:, 1] - est[:, 1]) / est[:, 0]))
    return {
        "people": [p.name for p in SIX_PEOPLE],
        "true_slope": true[:, 0].tolist(),
        "true_offset": true[:, 1].tolist(),
        "estimated_slope": est[:, 0].tolist(),
        "estimated_offset": est[:, 1].tolist(),
        "common_scale": c,
        "common_shift": d,
        "slope_on_true_scale": (est[:, 0] * c).tolist(),
        "offset_on_true_scale": (est[:, 1] + est[:, 0] * d).tolist(),
    }


def options_part(a: Args) -> dict[str, dict[str, list[float]]]:
    eye_windows, eye_targets = _by_eye()
    out: dict[str, dict[str, list[float]]] = {}
    for labeller in ("discrete", "noisy_1", "panel", "stuck_is_bad", "by_eye"):
        out[labeller] = {}
        for option, cfg in OPTIONS.items():
            corr = []
            for seed in range(a.seeds):
                if labeller == "by_eye":
                    windows, targets, names = eye_windows, eye_targets, ["eye"] * len(eye_targets)
                elif labeller == "stuck_is_bad":
                    windows = random_walk_windows(a.windows, seed=1000 + seed)
                    targets = np.array([score_to_target(StuckIsBad().score(w)) for w in windows], np.float32)
                    names = ["stuck-is-bad"] * len(windows)
                else:
                    windows = random_walk_windows(a.windows, seed=1000 + seed)
                    people = {"discrete": (Person("discrete"),), "noisy_1": (Person("noisy", noise_std=1.0),)}
                    targets, names = _panel_labels(people.get(labeller, THREE_PEOPLE), windows, seed)
                model = _model(seed, **cfg)
                _fit(model, windows, targets, names, seed, a.refits)
                corr.append(potential_correlation(model))
            out[labeller][option] = corr
            print(f"{labeller:9s} {option:22s} corr {np.mean(corr):.3f} (min {np.min(corr):.3f})", flush=True)
    return out


def plot(cal: dict[str, Any], opts: dict[str, dict[str, list[float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, key, label in ((axes[0], "slope", "slope a"), (axes[1], "offset", "offset b")):
        true, est = np.array(cal[f"true_{key}"]), np.array(cal[f"{key}_on_true_scale"])
        ax.scatter(true, est)
        for name, x, y in zip(cal["people"], true, est, strict=True):
            ax.annotate(name, (x, y), fontsize=8)
        lo, hi = min(true.min(), est.min()) - 0.1, max(true.max(), est.max()) + 0.1
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set(
            xlabel=f"true {label}",
            ylabel=f"estimated {label}",
            title=f"per-person {label} (one common scale)",
        )
    ax = axes[2]
    labellers, options = list(opts), list(OPTIONS)
    width = 0.8 / len(options)
    for j, option in enumerate(options):
        means = [np.mean(opts[lab][option]) for lab in labellers]
        ax.bar(np.arange(len(labellers)) + j * width, means, width, label=option)
    ax.set_xticks(np.arange(len(labellers)) + 0.4 - width / 2, labellers)
    ax.set(ylabel="corr(Phi, -BFS distance)", title="learned potential over the map", ylim=(0, 1))
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(OUT / "people_offline.png", dpi=110)


def table(summary: dict[str, Any]) -> str:
    """The markdown table of the learned potential's correlation, mean (min) over seeds, per labeller."""
    corr = summary["potential_correlation"]
    labellers = list(corr)
    lines = ["| option | " + " | ".join(labellers) + " |", "|---" * (len(labellers) + 1) + "|"]
    for option in OPTIONS:
        cells = [f"{np.mean(corr[lab][option]):.2f} ({np.min(corr[lab][option]):.2f})" for lab in labellers]
        lines.append(f"| {option} | " + " | ".join(cells) + " |")
    cal = summary["calibration"]
    lines += ["", "| person | true slope | estimated | true offset | estimated |", "|---|---|---|---|---|"]
    for i, name in enumerate(cal["people"]):
        lines.append(
            f"| {name} | {cal['true_slope'][i]:.2f} | {cal['slope_on_true_scale'][i]:.2f} | "
            f"{cal['true_offset'][i]:.2f} | {cal['offset_on_true_scale'][i]:.2f} |"
        )
    return "\n".join(lines) + "\n"


def main(a: Args | None = None) -> None:
    a = a or Args()
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    cal = calibration_part(a)
    print(json.dumps(cal))
    opts = options_part(a)
    summary = {
        "command": "python -m experiments.people_offline",
        "calibration": cal,
        "potential_correlation": opts,
        "potential_correlation_mean": {
            lab: {o: float(np.mean(v)) for o, v in d.items()} for lab, d in opts.items()
        },
    }
    (OUT / "summary.json").write_text(json.dumps(summary, indent=1))
    (OUT / "table.md").write_text(table(summary))
    plot(cal, opts)


if __name__ == "__main__":
    main()
