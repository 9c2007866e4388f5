"""Four-rooms PPO: sparse reward, dense shaping, or sparse + a reward learned from window scores.

    python -m experiments.four_rooms --scorer discrete --seed 0           # headless, simulated scorer
    python -m experiments.four_rooms --scorer human                       # people score in the browser
    python -m experiments.four_rooms --reward sparse --seed 1             # baseline
    python -m experiments.four_rooms --reward dense --truth progress      # baseline with the true shaping
    python -m experiments.four_rooms --reward-model runs/x/rp.pt          # offline: sparse + frozen RP
    python -m experiments.four_rooms --layout 101                         # a generated map (0: the report's)

Writes ``runs/<name>/``: the queue ``feedback.sqlite``, the reward model ``rp.pt``, SB3's ``progress.csv`` as
``metrics.csv``, ``eval.csv`` (success vs transitions) and ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from experiments import four_rooms_rubric as rubric
from experiments.callbacks import PeriodicEval, make_feedback
from experiments.cli import parse_args
from experiments.envs import DenseShaping, FourRoomsEnv, ObsKind, Truth
from experiments.outputs import machine, write_csv, write_json
from labeller.people import make_scorer
from labeller.scorer import SimulatedScorer
from rp_callback import TrajectoryFeedbackCallback, Window
from rp_callback.checkpoint import AgentCheckpoint, load_agent
from rp_callback.db import describe
from rp_callback.examples import LabelExample
from rp_callback.scoring import Scorer


@dataclass
class Args:
    reward: Literal["feedback", "sparse", "dense"] = "feedback"  # what the agent is paid
    # who scores windows (feedback): a simulated scorer of labeller.people.SCORERS ("panel": three people who
    # use the scale differently), "human" (the page), or "report-mean", the report's discrete user
    scorer: Literal["discrete", "continuous", "noisy", "panel", "stuck-is-bad", "human", "report-mean"] = (
        "discrete"
    )
    truth: Truth = "progress"  # the per-step truth the scorer sums and the dense baseline adds
    layout: int = 0  # the four-rooms map: 0 the report's, n > 0 generated (tune on 0-9; 100-104 are held out)
    obs: ObsKind = (
        "vector"  # "pixels": the 60x60 RGB map from above, PPO's CnnPolicy and the CNN reward model
    )
    seed: int = 0
    steps: int = 300_000  # environment transitions (all sub-envs together)
    budget: int = 100  # label budget
    window_len: int = 10
    ensemble_size: int = 5
    form: Literal["potential", "free", "sas"] = "potential"  # per-step reward form
    gate: Literal["budget", "threshold"] = "budget"
    threshold: float = 0.01  # variance threshold for --gate threshold (label units^2)
    uniform_fraction: float = 0.25
    return_fraction: float = (
        0.0  # share of the gate's picks by highest predicted return (where the agent goes)
    )
    terminal_fraction: float = 0.0  # share of the gate's picks kept for windows that reach the goal
    terminal_first: int = (
        0  # the first this many windows that reach the goal are asked whatever their variance
    )
    budget_horizon: float = 0.8  # spend the label budget over this fraction of the run
    noise_std: float = 1.0  # score points, for --scorer noisy
    score_range: float = 0.0  # the window return mapped onto 1 and 10 is -R..R (progress); 0: the whole -W..W
    reward_scale: float = 0.1  # feedback: r_env + reward_scale * r_hat / sigma
    optimism: float = 0.5  # potential form: pay for moving toward states the ensemble disagrees on
    success_top: bool = False  # a step that reaches the goal is paid as if the goal's Phi were the highest
    fit_examples: bool = False  # the page's examples, and one that walks into the goal, are labels too
    goal_sides: bool = False  # with fit_examples: one walk into the goal from each open side, not only one
    goal_last: int = 0  # with goal_sides: also the last this-many steps into the goal from each side
    prior_scale: float = -1.0  # std of the ensemble's random prior per member; < 0: the library's default
    prior_gain: float = 5.0  # the prior's length scale is ~1/gain in scaled observation units
    calibration: Literal["none", "affine"] = "none"  # per-labeller calibration of the reward-model fit
    loss: Literal["mse", "student_t"] = "mse"  # the fit's per-window loss
    rank_weight: float = 0.0  # share of the fit's pairwise ranking loss within each labeller
    reset_agent: bool = False  # re-initialise the agent once the budget is spent and fitted
    weigh_labellers: bool = False  # weigh each labeller by how well the model explains their scores
    optimism_floor: float = 0.0  # optimism pays only the spread above this quantile of it on labelled states
    still_cost: bool = False  # potential form: learn a cost for steps that change nothing (wall bumps)
    explore: float = 0.0  # a novelty bonus, learned-reward units per step, fading over explore_horizon
    explore_horizon: float = 0.5  # share of the run over which the novelty bonus falls to 0
    fit_overlap: int = (
        0  # rollouts a fit may run on in the child process before it is joined (library default)
    )
    potential_discount: bool = False  # pay gamma * Phi(s') - Phi(s), Phi from its top, 0 after the goal
    reward_fade: float = 0.0  # the learned reward falls linearly to 0 over this share of the run at its end
    patience: int = 10  # the reward-model fit's early stop: epochs without improvement (library default)
    min_rel_improvement: float = 0.0  # ... and the share an epoch must improve by (library default)
    dense_scale: float = 0.1  # dense baseline: r_env + dense_scale * truth
    n_envs: int = 8
    n_steps: int = 256  # PPO rollout length per sub-env
    batch_size: int = 256
    n_epochs: int = 10
    ent_coef: float = 0.01
    learning_rate: float = 3e-4
    gamma: float = 0.99
    eval_every: int = 20_000  # transitions between evaluations (0: only at the end)
    eval_episodes: int = 20
    reward_model: str = ""  # path to a frozen rp.pt: offline mode
    name: str = ""  # run directory name under --runs (default from the settings)
    runs: str = "runs"
    db: str = ""  # the label queue: a file or a database URL (postgresql+psycopg://...); "": <run dir>/feedback.sqlite
    progress_bar: bool = True
    fresh: bool = False  # delete an existing run directory first
    resume: bool = False  # continue runs/<name>/: its PPO checkpoint, label queue and reward model
    checkpoint_every: int = (
        50_000  # transitions between agent checkpoints (agent-<step>/, written atomically)
    )


class ReportMeanScorer(SimulatedScorer):
    """The report's "discrete" simulated user, on the 1..10 scale: the window's *mean* per-step truth, rounded
    to steps of 0.2 of the truth's per-step range, while the "perfect" user gave the sum.

    Put on the 1..10 scale the way the continuous scorer puts the sum (``low..high`` onto 1..10), the mean
    spans a W-times narrower band around the middle, so its targets are ~W x smaller and the ensemble's
    variance ~W^2 x smaller: under a fixed variance threshold such a user is asked far fewer windows. This
    scorer exists to test that reading of the report's unexplained drop in windows asked; the product's
    scorers all share one scale.
    """

    def __init__(self, low: float, high: float) -> None:
        super().__init__("continuous", low, high)
        self.name = "sim:report-mean"

    def score(self, window: Window) -> float | None:
        r = window.true_return
        if r is None:
            return super().score(window)  # the clear error
        half = (self.high - self.low) / 2 / window.mask.size  # per-step half range (1 for progress)
        mid = (self.high + self.low) / 2 / window.mask.size
        mean = (r / max(window.length, 1) - mid) / half  # in [-1, 1]
        level = round(mean / 0.2) * 0.2  # the report's rounding
        return 5.5 + 4.5 * level / window.mask.size


FIT_FIGURES = ("rp_val_loss", "rp_train_loss", "rp_truth_corr", "candidate_var_mean")


class VectorPart(BaseFeaturesExtractor):
    """The first four entries of an observation, (row, col, goal row, goal col) / size: what a vector agent
    sees, so that an agent on ``obs="graph"`` is the vector agent and only its reward model reads more."""

    def __init__(self, observation_space: spaces.Box) -> None:
        super().__init__(observation_space, features_dim=4)

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        return observations[:, :4]


def evaluate(
    model: Any,
    truth: Truth,
    episodes: int,
    seed: int,
    deterministic: bool = False,
    layout: int = 0,
    obs_kind: ObsKind = "vector",
) -> dict[str, float]:
    """Runs ``episodes`` episodes in lockstep; success rate, final BFS distance and true return (means)."""
    envs = [FourRoomsEnv(truth=truth, layout=layout, obs=obs_kind) for _ in range(episodes)]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    alive = np.ones(episodes, dtype=bool)
    success = np.zeros(episodes)
    dist = np.zeros(episodes)
    ret = np.zeros(episodes)
    while alive.any():
        actions, _ = model.predict(obs, deterministic=deterministic)
        for i in np.flatnonzero(alive):
            o, _, term, trunc, info = envs[i].step(int(actions[i]))
            obs[i] = o
            ret[i] += info["dense_reward"]
            if term or trunc:
                alive[i] = False
                success[i] = float(term)
                dist[i] = info["distance"]
    return {
        "success": float(success.mean()),
        "final_distance": float(dist.mean()),
        "true_return": float(ret.mean()),
    }


def run_name(a: Args) -> str:
    """A default run name from the settings that differ between studies."""
    if a.layout:
        return f"layout{a.layout}-{run_name(dataclasses.replace(a, layout=0))}"
    if a.obs != "vector":
        return f"{a.obs}-{run_name(dataclasses.replace(a, obs='vector'))}"
    if a.reward_model:
        return f"offline-{a.truth}-s{a.seed}"
    if a.reward != "feedback":
        return f"{a.reward}-{a.truth}-s{a.seed}"
    return f"{a.scorer}-{a.form}-b{a.budget}-w{a.window_len}-{a.truth}-s{a.seed}"


# Args fields the feedback callback takes under the same name.
FEEDBACK_FIELDS = (
    "window_len", "ensemble_size", "form", "gate", "threshold", "uniform_fraction", "budget_horizon",
    "prior_gain", "patience", "min_rel_improvement", "reward_scale", "optimism", "seed",
    "calibration", "loss", "rank_weight", "still_cost", "optimism_floor",
    "weigh_labellers", "reset_agent", "explore", "explore_horizon", "return_fraction", "fit_overlap",
    "potential_discount", "terminal_fraction", "reward_fade", "terminal_first", "success_top", "fit_examples",
)  # fmt: skip


def feedback_callback(a: Args, out: Path) -> TrajectoryFeedbackCallback | None:
    """The feedback callback of the run: learning from scores, or a frozen reward model; None for baselines."""
    if a.reward_model:
        return make_feedback(
            a,
            ("reward_scale", "optimism", "explore", "explore_horizon", "reward_fade"),
            None,
            reward_model=a.reward_model,
        )
    if a.reward != "feedback":
        return None
    # A window's true return spans [-W, W] for progress and [-W, 0] for dijkstra: mapped onto 1..10.
    bounds: dict[str, tuple[float, float]] = {
        "progress": (-a.window_len, a.window_len),
        "dijkstra": (-a.window_len, 0.0),
    }
    low, high = bounds[a.truth]
    if a.score_range > 0:
        low, high = (-a.score_range, a.score_range) if a.truth == "progress" else (-a.score_range, 0.0)
    scorer: Scorer | None = None
    if a.scorer == "report-mean":
        scorer = ReportMeanScorer(low=low, high=high)
    elif a.scorer != "human":
        scorer = make_scorer(a.scorer, low=low, high=high, noise_std=a.noise_std, seed=a.seed)
    return make_feedback(
        a,
        FEEDBACK_FIELDS,
        out,
        scorer=scorer,
        resume=a.resume,
        label_budget=a.budget,
        run_name=out.name,
        db=a.db or None,
        prior_scale=None if a.prior_scale < 0 else a.prior_scale,
        task=rubric.task(a.layout),  # what the page tells the people scoring, with its examples
        rubric=rubric.RUBRIC,
        # fit_examples: the examples are labels as well, and the budget's first ones; the last steps into the
        # goal show the model what the best window is before any agent of the run has found the goal
        examples=rubric.examples(a.window_len, a.layout) + goal_examples(a),
    )


def goal_examples(a: Args) -> list[LabelExample]:
    """The examples that walk into the goal, for ``fit_examples``: from each open side with ``goal_sides``, else
    the last steps of the shortest way."""
    if a.goal_sides and not a.fit_examples:
        raise ValueError("goal_sides chooses the goal examples fit_examples fits: set fit_examples as well")
    if not a.fit_examples:
        return []
    if a.goal_last and not a.goal_sides:
        raise ValueError("goal_last adds to the examples goal_sides gives: set goal_sides as well")
    if not 0 <= a.goal_last < a.window_len:
        raise ValueError(
            f"goal_last must be 0 (none) or fewer steps than a window ({a.window_len}), got {a.goal_last}"
        )
    if a.goal_sides:
        last = rubric.goal_examples(a.window_len, a.layout, a.goal_last) if a.goal_last else []
        return rubric.goal_examples(a.window_len, a.layout) + last
    return [rubric.goal_example(a.window_len, a.layout)]


def main(a: Args, extra_callbacks: Sequence[BaseCallback] = ()) -> dict[str, Any]:
    """Trains one agent and writes the run directory; returns the summary.

    ``extra_callbacks`` run beside the run's own (an offline study's window collector, say).
    """
    out = Path(a.runs) / (a.name or run_name(a))
    if a.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)  # studies run one agent per core

    # The agent: PPO, or the one a resumed run checkpointed.
    env_kwargs = {"truth": a.truth, "layout": a.layout, "obs": a.obs}
    wrapper = (lambda e: DenseShaping(e, a.dense_scale)) if a.reward == "dense" else None
    env = make_vec_env(
        "FourRooms-v0", n_envs=a.n_envs, seed=a.seed, env_kwargs=env_kwargs, wrapper_class=wrapper
    )
    model = PPO(
        "CnnPolicy" if a.obs == "pixels" else "MlpPolicy",
        env,
        n_steps=a.n_steps,
        batch_size=a.batch_size,
        n_epochs=a.n_epochs,
        ent_coef=a.ent_coef,
        learning_rate=a.learning_rate,
        gamma=a.gamma,
        seed=a.seed,
        verbose=0,
        # obs="graph": the agent reads the vector observation only; the graph features are for the reward model
        policy_kwargs={"features_extractor_class": VectorPart} if a.obs == "graph" else None,
    )
    resumed = False
    if a.resume:
        loaded = load_agent(PPO, out, env, device="cpu")
        if loaded is not None:
            model, resumed = loaded, True
    model.set_logger(configure(str(out), ["csv"]))

    # The callbacks: evaluation (success vs transitions and labels), feedback, the agent's checkpoints.
    feedback = feedback_callback(a, out)
    learner = feedback if feedback is not None and feedback.train_reward_model else None

    def labels() -> int:
        return len(learner.labels) if learner is not None else 0

    evaluator = PeriodicEval(
        lambda m: {
            **evaluate(m, a.truth, a.eval_episodes, 10_000 + a.seed, layout=a.layout, obs_kind=a.obs),
            "labels": float(labels()),
        },
        a.eval_every,
    )
    callbacks: list[BaseCallback] = [evaluator, *extra_callbacks]
    if feedback is not None:
        callbacks.append(feedback)
    callbacks.append(AgentCheckpoint(out, a.checkpoint_every, feedback))  # last: sees the step complete

    # Training.
    t0 = time.perf_counter()
    remaining = max(0, a.steps - model.num_timesteps) if resumed else a.steps
    model.learn(
        remaining,
        callback=CallbackList(callbacks),
        progress_bar=a.progress_bar,
        reset_num_timesteps=not resumed,
    )
    seconds = time.perf_counter() - t0

    # The final evaluation, on more episodes, and the run directory's files.
    episodes = max(a.eval_episodes, 20)
    final = evaluate(model, a.truth, episodes, seed=20_000 + a.seed, layout=a.layout, obs_kind=a.obs)
    final_det = evaluate(model, a.truth, 1, seed=0, deterministic=True, layout=a.layout, obs_kind=a.obs)
    curve = evaluator.curve
    if not curve or curve[-1]["transitions"] < model.num_timesteps:
        curve.append({"transitions": float(model.num_timesteps), **final, "labels": labels()})
    write_csv(out / "eval.csv", curve, fmt=lambda v: f"{v:g}")
    progress = out / "progress.csv"
    if progress.exists():
        progress.replace(out / "metrics.csv")
    summary = {
        "args": {**dataclasses.asdict(a), "db": describe(a.db)},  # a URL's password is never written
        "machine": machine(),
        "layout": a.layout,
        "success": final["success"],
        "final_distance": final["final_distance"],
        "true_return": final["true_return"],
        "deterministic_success": final_det["success"],
        "eval_episodes": episodes,
        "transitions": int(model.num_timesteps),
        "labels_used": labels(),
        "windows_queued": int(learner.figures["windows_queued"]) if learner is not None else 0,
        "seconds": seconds,
        # The reward model's last fit: held-out loss (label units^2) and per-step correlation with the truth.
        **{k: feedback.figures.get(k, float("nan")) for k in FIT_FIGURES if feedback is not None},
        "curve": curve,
    }
    write_json(out / "summary.json", summary)
    return summary


if __name__ == "__main__":
    gym.logger.min_level = 40
    s = main(parse_args(Args, doc=__doc__))
    print(json.dumps({k: v for k, v in s.items() if k not in ("curve", "args")}, indent=2))
