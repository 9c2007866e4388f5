"""What the callback costs an agent that sees pixels: PPO with ``CnnPolicy``, plain against the callback with a
frozen CNN reward model and the gate, and against the callback fitting its CNN reward model from scores.

    python -m benchmarks.image_bench                       # pixel four rooms and Breakout, 3 rounds
    python -m benchmarks.image_bench --envs breakout --steps 8192 --variants plain,retraining,overlap \
        --out benchmarks/results/image_overlap.json          # a fit may run on over 3 rollouts
    python -m benchmarks.image_bench --quick               # smoke run (one short round; not written)

A scaled-down run, said plainly: ``--steps`` transitions a run (default 4,096, 8 envs) with the label budget
scaled from 200 labels per 300K transitions (at least 10), so each fit is as small as a whole run's first ones.
The variants run in turn in one process, each round starting one further along (``core_bench.alternate``);
each ratio is against the same round's plain run; the fit worker is started before the rounds. Breakout is
SB3's Atari recipe (``experiments.atari.make_env``: ``AtariWrapper``, 4 stacked 84x84 frames, as
``VecTransposeImage`` hands them to the policy); pixel four rooms is ``FourRooms-v0`` with ``obs="pixels"``
(60x60 RGB). Also states the bytes a queued window takes (observations and next observations, as stored)
against its raw size, over the retraining runs' queues.

Prints the figures and writes ``benchmarks/results/image.json``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sqlalchemy import text
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.preprocessing import is_image_space_channels_first
from stable_baselines3.common.vec_env import VecEnv, VecTransposeImage

import experiments  # noqa: F401  (registers FourRooms-v0)
from benchmarks.core_bench import _machine, alternate, ratios
from benchmarks.report import image_table
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, TrajectoryFeedbackCallback
from rp_callback.fit_worker import FitWorker
from rp_callback.queue import FeedbackQueue

RESULTS = Path(__file__).parent / "results" / "image.json"
GOALS = {"ratio_frozen": 0.9, "ratio_retraining": 0.9, "ratio_overlap": 0.9}
VARIANTS = ("plain", "frozen", "retraining", "overlap")  # overlap: retraining with fit_overlap=--fit-overlap


def four_rooms_pixels(seed: int) -> VecEnv:
    return make_vec_env("FourRooms-v0", n_envs=8, seed=seed, env_kwargs={"obs": "pixels"})


def breakout(seed: int) -> VecEnv:
    from experiments.atari import make_env

    return make_env("BreakoutNoFrameskip-v4", 8, seed)


# name: (the training env, the simulated scorer's range of a window's truth, PPO's settings)
ENVS: dict[str, tuple[Callable[[int], VecEnv], tuple[float, float], dict[str, Any]]] = {
    "four_rooms_pixels": (four_rooms_pixels, (-10.0, 10.0), {"n_steps": 256, "batch_size": 256}),
    "breakout": (breakout, (0.0, 4.0), {"n_steps": 128, "batch_size": 256, "n_epochs": 4}),
}


def window_bytes(db: Path) -> dict[str, float]:
    """Mean bytes a queued window's observations and next observations take as stored, and raw."""
    queue = FeedbackQueue(db, create=False)
    with queue.engine.connect() as conn:
        rows = conn.execute(text("SELECT id, length(obs) + length(next_obs) FROM windows")).all()
    raw = [queue.window(i).obs.nbytes * 2 for i, _ in rows]
    stored = [float(n) for _, n in rows]
    return {"windows": len(rows), "stored_bytes": float(np.mean(stored)), "raw_bytes": float(np.mean(raw))}


def overhead(
    name: str,
    steps: int,
    rounds: int,
    tmp: Path,
    variants: tuple[str, ...] = ("plain", "frozen", "retraining"),
    fit_overlap: int = 3,
) -> dict[str, Any]:
    """Plain PPO with CnnPolicy against the callback frozen and retraining (``overlap``: with
    ``fit_overlap``), on one env, alternating."""
    make, (low, high), ppo = ENVS[name]
    probe = make(0)
    space = probe.observation_space  # as the policy sees it: channels first (SB3's VecTransposeImage)
    if not is_image_space_channels_first(space):  # type: ignore[arg-type]
        space = VecTransposeImage.transpose_space(space)  # type: ignore[arg-type]
    frozen = RewardModel(space, probe.action_space)  # type: ignore[arg-type]
    frozen.n_labels.fill_(1)  # a frozen model that pays a reward (its weights need not be fitted for timing)
    probe.close()
    budget = max(10, round(200 * steps / 300_000))
    dbs: list[Path] = []

    def learn(variant: str, i: int) -> float:
        env = make(0)
        algo = PPO("CnnPolicy", env, seed=0, **ppo)
        run_dir = tmp / f"{name}-{variant}-{i}"  # each run's queue and reward model in a folder of its own
        run_dir.mkdir()
        cb = None
        if variant == "frozen":
            cb = TrajectoryFeedbackCallback(
                db=run_dir / "feedback.sqlite", reward_model=frozen, train_reward_model=True,
                retrain_every=10**9, label_budget=budget, run_name=f"f{i}",
            )  # fmt: skip
        elif variant == "retraining":
            dbs.append(run_dir / "feedback.sqlite")
            cb = TrajectoryFeedbackCallback(
                db=dbs[-1],
                scorer=SimulatedScorer("discrete", low, high),
                label_budget=budget,
                run_name=f"r{i}",
            )
        t0 = time.perf_counter()
        algo.learn(steps, callback=cb)
        rate = steps / (time.perf_counter() - t0)
        env.close()
        return rate

    rates = alternate({v: (lambda i, v=v: learn(v, i)) for v in variants}, rounds)
    sizes = [window_bytes(db) for db in dbs]
    stored = float(np.mean([s["stored_bytes"] for s in sizes]))
    raw = float(np.mean([s["raw_bytes"] for s in sizes]))
    return {
        "env": name,
        "steps_per_run": steps,
        "rounds": rounds,
        "label_budget": budget,
        **ratios(rates),
        "window_stored_bytes": stored,
        "window_raw_bytes": raw,
        "windows_measured": int(sum(s["windows"] for s in sizes)),
        "fit_overlap": fit_overlap if "overlap" in variants else 0,
        "goal": {k: v for k, v in GOALS.items() if k.removeprefix("ratio_") in variants},
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="four_rooms_pixels,breakout", help=f"comma-separated, of {sorted(ENVS)}")
    p.add_argument("--steps", type=int, default=4096)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--variants", default="plain,frozen,retraining", help=f"comma-separated, of {VARIANTS}")
    p.add_argument("--fit-overlap", type=int, default=3, help="the overlap variant's fit_overlap")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=str(RESULTS))
    a = p.parse_args(argv)
    names = [n for n in a.envs.split(",") if n]
    unknown = sorted(set(names) - set(ENVS))
    if unknown:
        p.error(f"unknown --envs {unknown}: choose from {sorted(ENVS)}")
    variants = tuple(v for v in a.variants.split(",") if v)
    if variants[:1] != ("plain",) or not set(variants) <= set(VARIANTS):
        p.error(f"--variants starts with plain and names some of {VARIANTS}, got {a.variants!r}")
    torch.set_num_threads(1)
    FitWorker.shared().wait_ready(60)  # started once per process, before the rounds
    steps, rounds = (1024, 1) if a.quick else (a.steps, a.rounds)
    with tempfile.TemporaryDirectory() as d:
        results = {
            "machine": _machine(),
            "scaled_down": True,
            "envs": [overhead(n, steps, rounds, Path(d), variants, a.fit_overlap) for n in names],
        }
    out = Path(tempfile.mkdtemp()) / "image.json" if a.quick else Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(image_table([results]))
    print(f"written: {out}")
    return results


if __name__ == "__main__":
    main()
