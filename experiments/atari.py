"""Atari with PPO's CnnPolicy and the feedback callback, through SB3's own Atari wrappers.

    python -m experiments.atari --seed 0                          # headless: a simulated scorer scores windows
    python -m experiments.atari --scorer human                    # people score in the browser
    python -m experiments.atari --reward game                     # baseline: the game's clipped reward
    python -m experiments.atari --game PongNoFrameskip-v4 --score-low -2 --score-high 2

The agent sees what SB3's Atari recipe gives it (``AtariWrapper``: 84x84 grey frames, 4 frames a step, a life
lost ends an episode; ``VecFrameStack`` of 4), and with ``--reward feedback`` is paid only the learned reward,
as in Christiano et al. (2017): the game's score reaches the simulated scorer through ``info["dense_reward"]``
(the points each step scored) and never the agent. The page replays a window from the agent's own frames
(``labeller.fallback.ObservationFrames``).

Needs the ``atari`` extra (``pip install -e '.[atari]'``: ale-py, whose wheel carries the game ROMs, and
OpenCV, which ``AtariWrapper`` resizes with). Writes ``runs/<name>/``: the queue ``feedback.sqlite``, the
reward model ``rp.pt``, SB3's ``progress.csv`` as ``metrics.csv``, ``eval.csv`` (game score vs transitions)
and ``summary.json``. On a CPU, PPO's CNN costs most of a run: a study of millions of frames wants a GPU.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.atari_wrappers import AtariWrapper
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack

from experiments.callbacks import PeriodicEval, make_feedback
from experiments.cli import parse_args
from experiments.outputs import write_csv, write_json
from labeller.people import make_scorer
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.db import describe

TASKS = {
    "Breakout": "Break as many bricks as you can: keep the ball in play and hit it into the wall.",
    "Pong": "Win points: return the ball past the other paddle, and do not let it past yours.",
}


@dataclass
class Args:
    game: str = "BreakoutNoFrameskip-v4"  # an ALE id SB3's AtariWrapper takes (NoFrameskip-v4)
    reward: Literal["feedback", "game"] = "feedback"  # the learned reward alone, or the game's clipped reward
    scorer: Literal["discrete", "continuous", "noisy", "panel", "human"] = "discrete"
    # a window's points mapped onto 1 and 10: Breakout scores 1-7 a brick, Pong -1 or +1 a point
    score_low: float = 0.0
    score_high: float = 4.0
    noise_std: float = 1.0  # score points, for --scorer noisy
    seed: int = 0
    steps: int = 200_000  # agent steps (4 frames each), all sub-envs together
    budget: int = 200  # label budget
    window_len: int = 10
    ensemble_size: int = 3
    budget_horizon: float = 0.5  # spend the label budget over this fraction of the run
    reward_scale: float = 0.1
    n_envs: int = 8
    n_steps: int = 128  # PPO rollout length per sub-env (SB3 zoo's Atari settings)
    batch_size: int = 256
    n_epochs: int = 4
    ent_coef: float = 0.01
    learning_rate: float = 2.5e-4
    clip_range: float = 0.1
    eval_every: int = 50_000  # agent steps between evaluations (0: only at the end)
    eval_episodes: int = 5  # whole games (every life), the policy sampled as it trains
    eval_max_frames: int = 18_000  # an evaluation game ends after this many frames (5 minutes of play)
    name: str = ""  # run directory name under --runs (default from the settings)
    runs: str = "runs"
    db: str = ""  # the label queue: a file or a database URL; "": <run dir>/feedback.sqlite
    progress_bar: bool = True
    fresh: bool = False  # delete an existing run directory first


class GameScore(gym.Wrapper[Any, Any, Any, Any]):
    """Puts the points a step scored in ``info["dense_reward"]`` (what a simulated scorer sums) and pays the
    agent their sign when ``pay`` (SB3's reward clipping), else nothing (it learns from the scores alone)."""

    def __init__(self, env: gym.Env[Any, Any], pay: bool) -> None:
        super().__init__(env)
        self.pay = pay

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, points, terminated, truncated, info = self.env.step(action)
        info["dense_reward"] = float(points)
        return obs, float(np.sign(float(points))) if self.pay else 0.0, terminated, truncated, info


def make_env(
    game: str, n_envs: int, seed: int, pay: bool = False, frame_stack: int = 4, max_frames: int | None = None
) -> VecEnv:
    """SB3's Atari recipe (``make_atari_env``'s ``AtariWrapper``, then ``VecFrameStack``), with the game's
    points in ``info["dense_reward"]``; ``pay``: the agent is paid their sign, else nothing. ``max_frames``:
    a game ends after this many frames (None: the game's own limit)."""
    import ale_py

    gym.register_envs(ale_py)

    def wrap(env: gym.Env[Any, Any]) -> gym.Env[Any, Any]:
        return GameScore(AtariWrapper(env, clip_reward=False), pay)

    kwargs = {} if max_frames is None else {"max_num_frames_per_episode": max_frames}
    venv = make_vec_env(game, n_envs=n_envs, seed=seed, wrapper_class=wrap, env_kwargs=kwargs)
    return VecFrameStack(venv, frame_stack)


def run_name(a: Args) -> str:
    """A default run name from the settings that differ between runs."""
    game = a.game.split("NoFrameskip")[0].lower()
    if a.reward == "game":
        return f"atari-{game}-game-s{a.seed}"
    return f"atari-{game}-{a.scorer}-b{a.budget}-w{a.window_len}-s{a.seed}"


def feedback_callback(a: Args, out: Path) -> TrajectoryFeedbackCallback | None:
    """The run's feedback callback (None for the game-reward baseline)."""
    if a.reward != "feedback":
        return None
    low, high = a.score_low, a.score_high
    scorer = (
        None
        if a.scorer == "human"
        else make_scorer(a.scorer, low=low, high=high, noise_std=a.noise_std, seed=a.seed)
    )
    fields = ("window_len", "ensemble_size", "budget_horizon", "reward_scale", "seed")
    game = a.game.split("NoFrameskip")[0]
    return make_feedback(
        a,
        fields,
        out,
        scorer=scorer,
        label_budget=a.budget,
        run_name=out.name,
        db=a.db or None,
        task=TASKS.get(game, f"Score as many points in {game} as you can."),
    )


def main(a: Args, extra_callbacks: tuple[BaseCallback, ...] = ()) -> dict[str, Any]:
    """Trains one agent and writes the run directory; returns the summary."""
    out = Path(a.runs) / (a.name or run_name(a))
    if a.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)  # studies run one agent per core

    env = make_env(a.game, a.n_envs, a.seed, pay=a.reward == "game")
    model = PPO(
        "CnnPolicy",
        env,
        n_steps=a.n_steps,
        batch_size=a.batch_size,
        n_epochs=a.n_epochs,
        ent_coef=a.ent_coef,
        learning_rate=a.learning_rate,
        clip_range=a.clip_range,
        seed=a.seed,
        verbose=0,
    )
    model.set_logger(configure(str(out), ["csv"]))
    feedback = feedback_callback(a, out)
    eval_env = make_env(a.game, 1, 10_000 + a.seed, max_frames=a.eval_max_frames)

    def evaluate(m: Any) -> dict[str, float]:
        # The Monitor under AtariWrapper counts whole games and their unclipped points. The policy is sampled:
        # a deterministic one that never serves the ball would play each game to its frame limit.
        scores, _ = evaluate_policy(
            m, eval_env, n_eval_episodes=a.eval_episodes, deterministic=False, return_episode_rewards=True
        )
        labels = float(len(feedback.labels)) if feedback is not None else 0.0
        return {"game_score": float(np.mean(scores)), "labels": labels}

    evaluator = PeriodicEval(evaluate, a.eval_every)
    callbacks: list[BaseCallback] = [evaluator, *extra_callbacks]
    if feedback is not None:
        callbacks.append(feedback)

    t0 = time.perf_counter()
    model.learn(a.steps, callback=CallbackList(callbacks), progress_bar=a.progress_bar)
    seconds = time.perf_counter() - t0

    final = evaluate(model)
    curve = evaluator.curve
    if not curve or curve[-1]["transitions"] < model.num_timesteps:
        curve.append({"transitions": float(model.num_timesteps), **final})
    write_csv(out / "eval.csv", curve, fmt=lambda v: f"{v:g}")
    progress = out / "progress.csv"
    if progress.exists():
        progress.replace(out / "metrics.csv")
    summary = {
        "args": {**dataclasses.asdict(a), "db": describe(a.db)},
        "game_score": final["game_score"],
        "eval_episodes": a.eval_episodes,
        "transitions": int(model.num_timesteps),
        "labels_used": int(final["labels"]),
        "windows_queued": int(feedback.figures.get("windows_queued", 0)) if feedback is not None else 0,
        "seconds": seconds,
        "curve": curve,
    }
    write_json(out / "summary.json", summary)
    env.close()
    eval_env.close()
    return summary


if __name__ == "__main__":
    gym.logger.min_level = 40
    s = main(parse_args(Args, doc=__doc__))
    print(json.dumps({k: v for k, v in s.items() if k not in ("curve", "args")}, indent=2))
