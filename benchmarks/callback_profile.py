"""Where the callback's time goes inside a PPO four-rooms run: seconds per phase, beside plain PPO's total.

    python -m benchmarks.callback_profile            # frozen RP + gate, and retraining (about 4 minutes)
    python -m benchmarks.callback_profile --quick    # smoke run

Each phase is timed by wrapping the method that does it (the wrappers cost about a microsecond a call, so the
shares are what to read). The callback's own time, the sum of its hooks, beside plain PPO's run time is the
steadiest estimate of its cost: unlike a ratio of two runs' speeds, it does not move with the other run's luck
on a shared machine.

A second part (``split``) runs plain PPO and the frozen-RP variant in turn over several rounds and splits each
run into SB3's own phases (collecting rollouts, with the policy's forward and the envs' steps in it, and
training), the callback's hooks and garbage collection: where a run with the callback spends its extra
time, the hooks' own and what they leave behind. Writes ``benchmarks/results/callback_profile.json``.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import DummyVecEnv

import experiments  # noqa: F401  (registers FourRooms-v0)
from benchmarks.core_bench import alternate, labelled, model
from labeller.scorer import SimulatedScorer
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.callback import TrajectoryFeedbackCallback as Callback
from rp_callback.fit_worker import FitWorker
from rp_callback.queue import FeedbackQueue
from rp_callback.reward_net import RewardModel
from rp_callback.trainer import fit_reward_model
from rp_callback.window import WindowBuffer

# (owner, method, phase): the phases a PPO run with the callback spends time in.
PHASES: list[tuple[Any, str, str]] = [
    (Callback, "_init_callback", "start: open the queue, register the run"),
    (Callback, "_on_step", "per step: record the step"),
    (Callback, "_before_returns", "rollout complete, before SB3's returns: join a fit, shape"),
    (Callback, "_finish_fit", "  of which joining the worker's fit"),
    (FitWorker, "result", "    of which waiting for the worker's reply"),
    (Callback, "_shape_rollout", "  of which shaping the rollout"),
    (RewardModel, "agent_reward", "    of which the reward model's forward"),
    (RolloutBuffer, "compute_returns_and_advantage", "returns/advantages (SB3's own, once a rollout)"),
    (Callback, "_on_rollout_end", "rollout end: the sync"),
    (WindowBuffer, "cut", "  sync: cut the windows"),
    (Callback, "_gate_candidates", "  sync: gate the candidates"),
    (FeedbackQueue, "enqueue", "    of which the queue's enqueue"),
    (SimulatedScorer, "label_pending", "  sync: the simulated scorer labels"),
    (FeedbackQueue, "latest_label_id", "  sync: check for new labels"),
    (FeedbackQueue, "labels_since", "  sync: read new labels"),
    (Callback, "update_reward_model", "  sync: fit inline"),
    (Callback, "_start_fit", "  sync: hand the fit to the worker"),
    (FeedbackQueue, "record_figures", "  sync: record the figures in the queue"),
    (Callback, "sync", "sync, all of it (rollout end's, and training end's)"),
    (Callback, "_on_training_end", "training end: the last sync"),
]
# The callback's hooks, none inside another: their sum is all the time the learner spends in the callback.
OWN = (
    "start: open the queue, register the run",
    "per step: record the step",
    "rollout complete, before SB3's returns: join a fit, shape",
    "rollout end: the sync",
    "training end: the last sync",
)


# SB3's own phases of a PPO run; the policy's forward and the envs' steps happen while it collects rollouts.
SB3_PHASES: list[tuple[Any, str, str]] = [
    (OnPolicyAlgorithm, "collect_rollouts", "collecting rollouts"),
    (ActorCriticPolicy, "forward", "  of which the policy's forward"),
    (DummyVecEnv, "step_wait", "  of which the envs' steps"),
    (PPO, "train", "training (PPO.train)"),
]
HOOKS = "  of which the callback's hooks"
GC = "garbage collection (inside the phases above)"
SPLIT_ROUNDS = 5


def own_time(run: dict[str, Any]) -> float:
    """Seconds a profiled run spent inside the callback: the sum of its outermost hooks (``OWN``)."""
    return float(sum(run["phases"].get(k, 0.0) for k in OWN))


@contextmanager
def timed_phases(acc: dict[str, float], phases: list[tuple[Any, str, str]] = PHASES) -> Iterator[None]:
    """Wraps every method of ``phases`` so its calls add their seconds to ``acc[phase]``."""
    originals = []
    for owner, name, phase in phases:
        if not hasattr(owner, name):  # an older version of the callback (a before/after comparison)
            continue
        fn = getattr(owner, name)
        originals.append((owner, name, fn))

        def wrapper(*a: Any, _fn: Callable[..., Any] = fn, _phase: str = phase, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                acc[_phase] += time.perf_counter() - t0

        setattr(owner, name, functools.wraps(fn)(wrapper))
    try:
        yield
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)


@contextmanager
def timed_gc(acc: dict[str, float]) -> Iterator[None]:
    """Adds the seconds of every garbage collection to ``acc[GC]``."""

    started = [0.0]

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            started[0] = time.perf_counter()
        else:
            acc[GC] += time.perf_counter() - started[0]

    gc.callbacks.append(on_gc)
    try:
        yield
    finally:
        gc.callbacks.remove(on_gc)


def profile(steps: int, tmp: Path, split_rounds: int = SPLIT_ROUNDS) -> dict[str, Any]:
    frozen = model()
    fit_reward_model(frozen, *labelled(200).batch(), np.random.default_rng(0))
    budget = max(10, round(200 * steps / 300_000))
    FitWorker.shared().wait_ready(60)

    made = iter(range(10**6))

    def run(variant: str, phases: list[tuple[Any, str, str]] = PHASES) -> tuple[float, dict[str, float]]:
        db = (
            tmp / f"{variant}-{next(made)}.sqlite"
        )  # a fresh queue each run: a reused one keeps its spent budget
        env = make_vec_env("FourRooms-v0", n_envs=8, seed=0)
        algo = PPO("MlpPolicy", env, n_steps=256, batch_size=256, seed=0)
        cb = None
        if variant == "frozen_gating":
            cb = TrajectoryFeedbackCallback(
                db=db, reward_model=frozen, train_reward_model=True, retrain_every=10**9,
                label_budget=budget, run_name="f",
            )  # fmt: skip
        elif variant.startswith("retraining"):
            cb = TrajectoryFeedbackCallback(
                db=db, scorer=SimulatedScorer("discrete", -10, 10),
                label_budget=budget, run_name=variant, background_fit=variant == "retraining_background",
            )  # fmt: skip
        acc: dict[str, float] = defaultdict(float)
        with timed_phases(acc, phases), timed_gc(acc):
            t0 = time.perf_counter()
            algo.learn(steps, callback=cb)
            total = time.perf_counter() - t0
        return total, dict(acc)

    run("frozen_gating")  # unmeasured: a first run in a process pays one-off costs (imports, caches)
    # ... and so does the process's first full garbage collection (about 0.13 s, over everything torch and
    # SB3 import), which would otherwise land in whichever phase of a measured run crosses its threshold.
    gc.collect()
    out: dict[str, Any] = {"steps": steps, "runs": {}}
    for variant in ("plain", "frozen_gating", "retraining", "retraining_background"):
        total, phases = run(variant)
        out["runs"][variant] = {"seconds": total, "phases": phases}
    out["split"] = split(lambda v: run(v, SB3_PHASES + _hooks()), split_rounds)
    return out


def _hooks() -> list[tuple[Any, str, str]]:
    """The callback's hooks that run inside ``collect_rollouts`` (all of ``OWN`` but start and training end),
    timed into one phase."""
    inside = ("_on_step", "_before_returns", "_on_rollout_end")
    return [(owner, name, HOOKS) for owner, name, _ in PHASES if owner is Callback and name in inside]


def split(run: Callable[[str], tuple[float, dict[str, float]]], rounds: int) -> dict[str, Any]:
    """Plain PPO and the frozen-RP variant in turn (each round starts with the other), split into phases.

    Returns, per variant, each phase's seconds in every round (``"run"`` is the whole ``learn``) and their
    medians.
    """
    phases = ["run", *(p for _, _, p in SB3_PHASES), HOOKS, GC]

    def variant(v: str) -> Callable[[int], tuple[float, dict[str, float]]]:
        return lambda _: run(v)

    runs = alternate({v: variant(v) for v in ("plain", "frozen_gating")}, rounds)
    rounds_ = {
        v: {k: [total if k == "run" else got.get(k, 0.0) for total, got in r] for k in phases}
        for v, r in runs.items()
    }
    return {
        "rounds": rounds,
        "seconds": {v: dict(r) for v, r in rounds_.items()},
        "median": {v: {k: float(np.median(x)) for k, x in r.items()} for v, r in rounds_.items()},
    }


def split_rows(split: dict[str, Any]) -> list[tuple[str, float, float]]:
    """(phase, plain's median, the frozen-RP variant's median) in table order, nested phases indented."""
    med = split["median"]
    order = ["run", SB3_PHASES[0][2], HOOKS, *(p for _, _, p in SB3_PHASES[1:]), GC]
    return [(k, med["plain"][k], med["frozen_gating"][k]) for k in order]


def format_report(r: dict[str, Any]) -> str:
    runs = r["runs"]
    names = [v for v in runs if v != "plain"]
    lines = [
        f"{r['steps']} transitions; plain PPO took {runs['plain']['seconds']:.2f} s",
        "| phase | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for _, _, phase in PHASES:
        cells = [f"{runs[v]['phases'].get(phase, 0.0):.3f}" for v in names]
        if any(c != "0.000" for c in cells):
            lines.append(f"| {phase} | " + " | ".join(cells) + " |")
    own = [own_time(runs[v]) for v in names]
    lines.append("| the callback's own time, all hooks (s) | " + " | ".join(f"{x:.3f}" for x in own) + " |")
    plain = runs["plain"]["seconds"]
    lines.append(
        "| plain PPO's time over plain + the callback's own time | "
        + " | ".join(f"{plain / (plain + x):.3f}" for x in own)
        + " |"
    )
    extra = [f"{runs[v]['seconds'] - plain:+.2f}" for v in names]
    lines.append("| run time beside plain PPO (s) | " + " | ".join(extra) + " |")
    if "split" in r:
        lines += [
            "",
            f"medians of {r['split']['rounds']} rounds, in turn",
            "| phase | plain | frozen_gating | difference |",
        ]
        lines.append("|---|---|---|---|")
        lines += [f"| {k} | {a:.3f} | {b:.3f} | {b - a:+.3f} |" for k, a, b in split_rows(r["split"])]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="benchmarks/results/callback_profile.json")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        result = profile(4096 if a.quick else 61_440, Path(d), 1 if a.quick else SPLIT_ROUNDS)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(format_report(result))
    return result


if __name__ == "__main__":
    main()
