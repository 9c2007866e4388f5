"""What the plugin costs: callback overhead on PPO, reward-model costs, queue costs, and how they scale.

    python -m benchmarks.core_bench            # full (a few minutes on 2 cores)
    python -m benchmarks.core_bench --quick    # smoke run
    python -m benchmarks.core_bench --ppo-only 15 --out benchmarks/results/ppo_overhead_15.json
                                               # the PPO overhead alone, over more rounds (about 10 minutes)

Speed figures are ratios against a baseline run in the same process, alternating, same seed. Prints a table
and writes ``benchmarks/results/core.json``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import experiments  # noqa: F401  (registers FourRooms-v0)
from benchmarks.report import _ratio
from experiments.envs import FourRoomsEnv
from experiments.envs import random_walk_windows as random_windows
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig, TrajectoryFeedbackCallback
from rp_callback.config import FeedbackConfig
from rp_callback.fit_worker import FitWorker
from rp_callback.queue import FeedbackQueue
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.uncertainty import UncertaintyGate
from rp_callback.window import stack_windows

ENV = FourRoomsEnv()
# Rounds of the PPO overhead runs: a round's ratio swings by several hundredths with plain PPO's own speed
# on a shared machine, so the median needs more rounds than SAC's steadier one.
PPO_ROUNDS = 7
R = TypeVar("R")
DEFAULT_THREADS = torch.get_num_threads()  # torch's own choice on this machine, before main() pins it to 1


def labelled(n: int, seed: int = 0) -> LabelSet:
    scorer = SimulatedScorer("discrete", -10, 10)
    labels = LabelSet()
    for w in random_windows(n, seed=seed):
        labels.add(w, scorer.score(w))  # type: ignore[arg-type]
    return labels


def timed(fn: Callable[[], Any], repeat: int = 5) -> list[float]:
    """Seconds per call, ``repeat`` calls."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def model(k: int = 5, seed: int = 0) -> RewardModel:
    return RewardModel(ENV.observation_space, ENV.action_space, RewardNetConfig(ensemble_size=k), seed=seed)


def alternate(variants: dict[str, Callable[[int], R]], rounds: int) -> dict[str, list[R]]:
    """What each variant returns (steps/s, say) in each of ``rounds``, run in turn so drift on a shared
    machine hits all alike.

    Each round starts one variant further along, so no variant always runs first, or always right after
    the same other one (what a run leaves behind, in caches or in the allocator, then hits all alike too).
    """
    rates: dict[str, list[R]] = {k: [] for k in variants}
    names = list(variants)
    for i in range(rounds):
        for j in range(len(names)):
            name = names[(i + j) % len(names)]
            rates[name].append(variants[name](i))
    return rates


def ratios(rates: dict[str, list[float]], baseline: str = "plain") -> dict[str, Any]:
    """Per variant: the median over rounds of its steps/s over the baseline's in the same round, and the range.

    Pairing by round takes out most of the machine's drift; the range shows what is left. ``_best`` is the
    best round's steps/s over the baseline's best: another tenant's load only ever slows a run down, so the
    fastest run of each is the least disturbed estimate of its cost.
    """
    out: dict[str, Any] = {
        "steps_per_s": {k: float(np.median(v)) for k, v in rates.items()},
        "rates": {k: [float(x) for x in v] for k, v in rates.items()},
    }
    for name, v in rates.items():
        if name != baseline:
            r = np.asarray(v) / np.asarray(rates[baseline])
            out[f"ratio_{name}"] = float(np.median(r))
            out[f"ratio_{name}_range"] = [float(r.min()), float(r.max())]
            out[f"ratio_{name}_best"] = float(max(v) / max(rates[baseline]))
    return out


# --- 1. callback overhead ---------------------------------------------------------------------------------
def ppo_overhead(steps: int, rounds: int, tmp: Path) -> dict[str, Any]:
    """PPO four rooms, 8 envs: plain vs + callback (frozen RP with gating; retraining at default cadence)."""
    frozen = model()
    fit_reward_model(frozen, *labelled(200).batch(), np.random.default_rng(0))
    # The default cadence of a 300K-transition run with 200 labels, scaled to this run's length.
    budget = max(10, round(200 * steps / 300_000))

    def learn(variant: str, i: int) -> float:
        env = make_vec_env("FourRooms-v0", n_envs=8, seed=0)
        algo = PPO("MlpPolicy", env, n_steps=256, batch_size=256, seed=0)
        cb = None
        if variant == "frozen_gating":
            cb = TrajectoryFeedbackCallback(
                db=tmp / f"f{i}.sqlite",
                reward_model=frozen,
                train_reward_model=True,
                retrain_every=10**9,
                label_budget=budget,
                run_name=f"f{i}",
            )
        elif variant in ("retraining", "retraining_background"):
            cb = TrajectoryFeedbackCallback(
                db=tmp / f"{variant}{i}.sqlite",
                scorer=SimulatedScorer("discrete", -10, 10),
                label_budget=budget,
                run_name=f"r{i}",
                background_fit=variant == "retraining_background",  # the default on 2+ cores
            )
        t0 = time.perf_counter()
        algo.learn(steps, callback=cb)
        return steps / (time.perf_counter() - t0)

    # background_fit uses the process's fit worker; it starts once per process (seconds, on another core)
    # and is started here, so the rounds measure the steady state. Until it is ready, fits run inline.
    t0 = time.perf_counter()
    FitWorker.shared().wait_ready(60)
    start_s = time.perf_counter() - t0
    gc.collect()  # a full collection now (the first in a process takes about 0.13 s), not inside a round
    rates = alternate(
        {
            v: (lambda i, v=v: learn(v, i))
            for v in ("plain", "frozen_gating", "retraining", "retraining_background")
        },
        rounds,
    )
    return {
        "steps_per_run": steps,
        "rounds": rounds,
        **ratios(rates),
        "fit_worker_start_s": start_s,
        "label_budget": budget,
        "goal": {"ratio_frozen_gating": 0.95, "ratio_retraining_background": 0.90},
    }


def sac_hopper_overhead(steps: int, rounds: int) -> dict[str, Any]:
    """SAC on sparse Hopper (64x64 nets, one env): plain vs + callback with a frozen, untrained-weight RP."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    env = gym.make("SparseHopper-v0")
    rm = RewardModel(env.observation_space, env.action_space, RewardNetConfig(form="sas"), window_len=25)  # type: ignore[arg-type]
    rm.n_labels.fill_(1)  # a frozen model that pays a reward (its weights need not be fitted for timing)

    def learn(with_callback: bool) -> float:
        algo = SAC(
            "MlpPolicy",
            gym.make("SparseHopper-v0"),
            learning_starts=100,
            policy_kwargs={"net_arch": [64, 64]},
            seed=0,
        )
        cb = TrajectoryFeedbackCallback(db=None, reward_model=rm, reward_scale=1.0) if with_callback else None
        t0 = time.perf_counter()
        algo.learn(steps, callback=cb)
        return steps / (time.perf_counter() - t0)

    rates = alternate({"plain": lambda _: learn(False), "frozen": lambda _: learn(True)}, rounds)
    return {
        "steps_per_run": steps,
        "rounds": rounds,
        **ratios(rates),
        "goal": 0.97,
    }


# --- 2. reward-model costs ---------------------------------------------------------------------------------
def rp_costs(quick: bool, hopper: bool = True) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for n in (500,) if quick else (500, 2000):
        labels, more = labelled(n, seed=n), labelled(int(n * 1.1), seed=n)  # the same windows, +10%
        fresh, warm = [], []
        for s in range(2 if quick else 3):
            m = model(seed=s)
            fresh.append(fit_reward_model(m, *labels.batch(), np.random.default_rng(0))["seconds"])
            warm.append(fit_reward_model(m, *more.batch(), np.random.default_rng(1))["seconds"])
        out[f"retrain_{n}_windows_s"] = float(np.median(fresh))
        out[f"warm_retrain_{n}_windows_s"] = float(np.median(warm))  # what the callback does: 10% new labels
        out[f"retrain_{n}_windows_s_by_seed"] = fresh
        out[f"warm_retrain_{n}_windows_s_by_seed"] = warm
    m = model()
    fit_reward_model(m, *labelled(200).batch(), np.random.default_rng(0))
    batch = stack_windows(random_windows(5000, seed=7))
    gate = UncertaintyGate(FeedbackConfig(label_budget=10**6), np.random.default_rng(0))

    def gate_5000() -> None:
        _, var = m.predict_windows(batch)
        gate.select(var, 0, 1)

    out["gate_5000_windows_ms"] = 1000 * float(np.median(timed(gate_5000, 5)))
    # Four rooms has 733 cells, so its Phi is evaluated once per distinct state; a continuous buffer (Hopper's
    # 11-D states, every one new) is the case that costs, and the goal is judged on it.
    out["relabel_100k_four_rooms_ms"] = float(np.median([relabel_100k(m) for _ in range(5)]))
    if hopper:
        for form in ("sas", "potential"):
            out[f"relabel_100k_hopper_{form}_ms"] = relabel_100k_hopper(form)
        out["relabel_100k_transitions_ms"] = out["relabel_100k_hopper_sas_ms"]
        # The learner waits while the buffer is relabelled, so the relabel may use every core torch would
        # use by default (SB3 leaves torch's thread count alone). The same values: a test checks every reward.
        if DEFAULT_THREADS > 1:
            torch.set_num_threads(DEFAULT_THREADS)
            try:
                for form in ("sas", "potential"):
                    out[f"relabel_100k_hopper_{form}_ms_{DEFAULT_THREADS}_threads"] = relabel_100k_hopper(
                        form
                    )
            finally:
                torch.set_num_threads(1)
    obs = np.random.default_rng(0).uniform(0, 1, (8, 4)).astype(np.float32)
    acts = np.random.default_rng(1).integers(4, size=8)
    for n_envs in (1, 8):
        o, a = obs[:n_envs], acts[:n_envs]
        per = np.median(timed(lambda: m.agent_reward(o, a, o), 2000))  # noqa: B023
        out[f"step_inference_us_per_subenv_n{n_envs}"] = 1e6 * float(per) / n_envs
    out["goal"] = {
        "retrain_2000_windows_s": 1.0,
        "gate_5000_windows_ms": 50,
        "relabel_100k_transitions_ms": 150,
    }
    return out


def scratch_tradeoff(quick: bool) -> dict[str, Any]:
    """A fit from scratch on 2000 windows: the default early stop against a coarser one, time against accuracy.

    Accuracy is the ensemble-mean window return's MSE (label units^2) on 1000 windows no fit has seen.
    """
    n, seeds = (500, 1) if quick else (2000, 3)
    labels, test = labelled(n, seed=n), labelled(1000, seed=99)
    test_batch, test_targets = test.batch()
    rows = []
    for floor, patience in ((0.0, 10), (0.01, 5)):
        for s in range(seeds):
            cfg = RewardNetConfig(min_rel_improvement=floor, patience=patience)
            m = RewardModel(ENV.observation_space, ENV.action_space, cfg, seed=s)
            fit = fit_reward_model(m, *labels.batch(), np.random.default_rng(0))
            mean, _ = m.predict_windows(test_batch)
            rows.append(
                {
                    "min_rel_improvement": floor,
                    "patience": patience,
                    "seed": s,
                    "seconds": fit["seconds"],
                    "epochs": fit["epochs"],
                    "test_mse": float(((mean - test_targets) ** 2).mean()),
                }
            )
    return {"windows": n, "rows": rows}


def fit_matmul_floor(quick: bool) -> dict[str, Any]:
    """The matmuls alone of one update of a fit (default net, potential form, four-rooms inputs).

    The 20 an update runs, on tensors of its shapes: per end state, the net's three layers and the prior's
    two products forward, and the net's five backward. No saving on the update's other ops removes them.
    """
    cfg = RewardNetConfig()
    k, b, f = cfg.ensemble_size, cfg.batch_size, cfg.prior_features
    dims = [ENV.observation_space.shape[0], *cfg.hidden, 1]
    gen = torch.Generator().manual_seed(0)

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen)

    x = randn(k, b, dims[0])
    weights = [randn(k, i, o) for i, o in zip(dims[:-1], dims[1:], strict=True)]
    biases = [randn(k, 1, o) for o in dims[1:]]
    prior_w, prior_b, prior_a = randn(k, dims[0], f), randn(k, 1, f), randn(k, f, 1)

    def matmuls() -> None:
        for _ in range(2):  # the window's two end states
            kept = [x]
            for w, bias in zip(weights, biases, strict=True):
                kept.append(torch.baddbmm(bias, kept[-1], w))
            torch.bmm(torch.baddbmm(prior_b, x, prior_w), prior_a)
            g = kept.pop()
            for i in range(len(weights) - 1, -1, -1):
                torch.bmm(kept[i].transpose(1, 2), g)
                if i > 0:
                    g = torch.bmm(g, weights[i].transpose(1, 2))

    reps = 50 if quick else 500

    def many() -> None:
        for _ in range(reps):
            matmuls()

    per = [t / reps for t in timed(many, 5)]
    ops = update_ops(b)
    counted = sum(v for op, v in ops.items() if op in ("bmm", "baddbmm", "mm"))
    if counted != 20:
        raise RuntimeError(
            f"a fit's update now runs {counted} matmuls, not the 20 timed here: update matmuls()"
        )
    return {
        "ms_per_update": 1000 * float(np.median(per)),
        "matmuls_per_update": counted,
        "ops_per_update": ops,
    }


VIEW_OPS = {
    "transpose",
    "unsqueeze",
    "squeeze",
    "view",
    "expand",
    "detach",
    "slice",
    "select",
    "_unsafe_view",
}


def update_ops(batch: int) -> dict[str, int]:
    """The torch ops one update of a real fit runs (four rooms, default net), by name, views apart."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from rp_callback.reward_net import _to_tensors, window_endpoints
    from rp_callback.trainer import _Adam, _FlatParameters, _loss_and_gradients, _net_inputs

    class Count(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.ops: dict[str, int] = {}

        def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
            name = str(func.overloadpacket.__name__)
            name = "(views)" if name in VIEW_OPS else name
            self.ops[name] = self.ops.get(name, 0) + 1
            return func(*args, **(kwargs or {}))

    m, (stacked, targets) = model(), labelled(2 * batch, seed=1).batch()
    y = torch.as_tensor(targets)
    t = _to_tensors(stacked)
    t["start"], t["end"] = window_endpoints(t["obs"], t["next_obs"], t["mask"])
    idx = torch.as_tensor(np.random.default_rng(0).integers(len(y), size=(m.config.ensemble_size, batch)))
    with _FlatParameters(m) as flat:
        opt = _Adam(flat.param, lr=m.config.lr, weight_decay=m.config.weight_decay)
        inputs = _net_inputs(m, t)
        with Count() as count:
            _loss_and_gradients(m, inputs, y, idx, flat)
            opt.step()
    return dict(sorted(count.ops.items(), key=lambda kv: -kv[1]))


def relabel_100k_hopper(form: str, repeat: int = 5) -> float:
    """Median milliseconds to relabel a full 100K-transition SAC buffer of Hopper-shaped continuous states."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    from rp_callback.replay import shape_replay_buffer

    env = gym.make("SparseHopper-v0")
    algo = SAC("MlpPolicy", env, buffer_size=100_000, policy_kwargs={"net_arch": [8]}, seed=0)
    rb = algo.replay_buffer
    assert rb is not None
    gen = np.random.default_rng(0)
    steps = gen.normal(0, 0.05, (rb.buffer_size + 1, env.observation_space.shape[0])).astype(np.float32)  # type: ignore[index]
    walk = np.cumsum(steps, axis=0)  # a random walk: states chain like a trajectory's, none repeats
    rb.observations[:, 0], rb.next_observations[:, 0] = walk[:-1], walk[1:]
    rb.actions[:, 0] = gen.uniform(-1, 1, rb.actions[:, 0].shape)
    rb.full, rb.pos = True, 0
    rm = RewardModel(env.observation_space, env.action_space, RewardNetConfig(form=form), window_len=25)  # type: ignore[arg-type]
    rm.n_labels.fill_(1)  # pays a reward; the weights need not be fitted for timing
    return float(
        np.median(
            [
                shape_replay_buffer(algo, np.zeros_like(rb.rewards), rm, FeedbackConfig())
                for _ in range(repeat)
            ]
        )
    )


def relabel_100k(m: RewardModel) -> float:
    """Milliseconds to relabel a full 100K-transition DQN replay buffer of four-rooms random walks."""
    from stable_baselines3 import DQN

    from rp_callback.replay import shape_replay_buffer

    algo = DQN("MlpPolicy", FourRoomsEnv(), buffer_size=100_000, policy_kwargs={"net_arch": [8]}, seed=0)
    rb = algo.replay_buffer
    assert rb is not None
    env, gen = FourRoomsEnv(), np.random.default_rng(0)
    o, _ = env.reset()
    for i in range(rb.buffer_size):
        a = int(gen.integers(4))
        n, _, term, trunc, _ = env.step(a)
        rb.observations[i, 0], rb.next_observations[i, 0], rb.actions[i, 0, 0] = o, n, a
        o = env.reset()[0] if term or trunc else n
    rb.full, rb.pos = True, 0
    return shape_replay_buffer(algo, np.zeros_like(rb.rewards), m, FeedbackConfig())


def subnormal_flush(quick: bool) -> dict[str, Any]:
    """Fits from scratch with the fit's zeroing of subnormals and without it, in turn in this process.

    Per seed: seconds and epochs of each, the subnormal parameters the unzeroed fit leaves, and whether
    the two fitted models give the same window predictions and agent rewards, bit for bit.
    """
    from unittest import mock

    import rp_callback.trainer as trainer

    n = 500 if quick else 2000
    labels = labelled(n, seed=n)
    probe = stack_windows(random_windows(1000, seed=5))
    real = probe["mask"]
    steps = (probe["obs"][real], probe["actions"][real], probe["next_obs"][real])
    rows = []
    for s in range(1 if quick else 3):
        fits: dict[bool, tuple[dict[str, float], RewardModel]] = {}
        for zeroed in (True, False) if s % 2 == 0 else (False, True):
            m = model(seed=s)
            with mock.patch.object(
                trainer, "_flush_subnormals", trainer._flush_subnormals if zeroed else _keep
            ):
                fits[zeroed] = fit_reward_model(m, *labels.batch(), np.random.default_rng(0)), m
        (on, m_on), (off, m_off) = fits[True], fits[False]
        same = all(
            np.array_equal(x, y)
            for x, y in zip(m_on.predict_windows(probe), m_off.predict_windows(probe), strict=True)
        ) and np.array_equal(m_on.agent_reward(*steps), m_off.agent_reward(*steps))
        rows.append(
            {
                "seed": s,
                "seconds_zeroed": on["seconds"],
                "seconds_kept": off["seconds"],
                "epochs": [on["epochs"], off["epochs"]],
                "subnormal_parameters_kept": trainer.subnormal_count(*m_off.parameters()),
                "same_outputs": bool(same),
            }
        )
    return {"windows": n, "rows": rows}


def _keep(*tensors: torch.Tensor) -> None:
    """In place of the fit's zeroing of subnormals: keeps them."""


# --- 3. queue costs ----------------------------------------------------------------------------------------
def queue_costs(tmp: Path, quick: bool) -> dict[str, Any]:
    q = FeedbackQueue(tmp / "bench_queue.sqlite")
    run = q.ensure_run("bench")
    windows = random_windows(200)
    batches = 3 if quick else 10
    secs = timed(lambda: q.enqueue(run, windows, [0.0] * len(windows)), batches)
    ids = [i for i, _ in q.pending(run, limit=400 if quick else 1500)]
    lat = []
    for wid in ids:
        t0 = time.perf_counter()
        q.label(wid, 5, "bench")
        lat.append(time.perf_counter() - t0)
    return {
        "enqueue_windows_per_s": float(len(windows) / np.median(secs)),
        "label_write_ms_p50": 1000 * float(np.percentile(lat, 50)),
        "label_write_ms_p99": 1000 * float(np.percentile(lat, 99)),
        "label_writes": len(lat),
        "durability": "WAL, synchronous=FULL: committed before label() returns",
    }


# --- 4. scaling --------------------------------------------------------------------------------------------
def scaling(quick: bool) -> dict[str, Any]:
    rows = []
    base = labelled(1000, seed=3)
    for k in (1, 5) if quick else (1, 3, 5, 10):
        for n in (250, 1000) if quick else (250, 500, 1000):
            sub = LabelSet()
            for w, t in zip(base.windows[:n], base.targets[:n], strict=True):
                sub.add(w, t * 4.5 + 5.5)
            m = model(k)
            fit = fit_reward_model(m, *sub.batch(), np.random.default_rng(0))
            batch = stack_windows(base.windows[:n])
            gate_ms = 1000 * float(np.median(timed(lambda: m.predict_windows(batch), 3)))  # noqa: B023
            rows.append(
                {
                    "ensemble": k,
                    "windows": n,
                    "fit_s": fit["seconds"],
                    "fit_epochs": fit["epochs"],
                    "gate_ms": gate_ms,
                }
            )
    for n_envs in (1, 8, 32):
        m = model(5)
        fit_reward_model(m, *base.batch(), np.random.default_rng(0))
        o = np.random.default_rng(0).uniform(0, 1, (n_envs, 4)).astype(np.float32)
        a = np.zeros(n_envs, dtype=np.int64)
        per = float(np.median(timed(lambda: m.agent_reward(o, a, o), 1000)))  # noqa: B023
        rows.append({"ensemble": 5, "n_envs": n_envs, "step_inference_us": 1e6 * per})
    return {"rows": rows}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="benchmarks/results/core.json")
    p.add_argument("--no-hopper", action="store_true", help="skip the SAC Hopper overhead (needs mujoco)")
    p.add_argument(
        "--ppo-only",
        type=int,
        metavar="ROUNDS",
        help="only the PPO overhead, over ROUNDS rounds (to --out; core.json's figures stay as they are)",
    )
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    if a.ppo_only:
        if a.out == p.get_default("out"):
            p.error("--ppo-only writes a file of its own: give --out")
        with tempfile.TemporaryDirectory() as d:
            only = {"machine": _machine(), "ppo_overhead": ppo_overhead(61_440, a.ppo_only, Path(d))}
        Path(a.out).write_text(json.dumps(only, indent=2))
        print(f"| PPO frozen RP + gate | {_ratio(only['ppo_overhead'], 'frozen_gating')} |")
        print(f"| PPO retraining, child process | {_ratio(only['ppo_overhead'], 'retraining_background')} |")
        return only
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        results = {
            "machine": _machine(),
            "rp": rp_costs(a.quick, hopper=not a.no_hopper),
            "queue": queue_costs(tmp, a.quick),
            "scaling": scaling(a.quick),
            "scratch_tradeoff": scratch_tradeoff(a.quick),
            "fit_matmul_floor": fit_matmul_floor(a.quick),
            "subnormal_flush": subnormal_flush(a.quick),
            "ppo_overhead": ppo_overhead(4096 if a.quick else 61_440, 1 if a.quick else PPO_ROUNDS, tmp),
        }
        if not a.no_hopper:
            results["sac_hopper_overhead"] = sac_hopper_overhead(
                300 if a.quick else 3000, 1 if a.quick else 3
            )
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(format_report(results))
    return results


def _machine() -> dict[str, Any]:
    return {"torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count()}


def format_report(r: dict[str, Any]) -> str:
    rp, q, ppo = r["rp"], r["queue"], r["ppo_overhead"]
    lines = ["| figure | value | goal |", "|---|---|---|"]
    lines.append(
        f"| PPO four rooms + callback, frozen RP + gating (ratio of steps/s) | {_ratio(ppo, 'frozen_gating')} | >= 0.95 |"
    )
    lines.append(
        f"| PPO four rooms + callback, retraining, fit inline (ratio of steps/s) | {_ratio(ppo, 'retraining')} | |"
    )
    lines.append(
        f"| the same, fit in the child process (the default with 2+ cores) | {_ratio(ppo, 'retraining_background')} | >= 0.90 |"
    )
    if "sac_hopper_overhead" in r:
        lines.append(
            f"| SAC sparse Hopper + callback, frozen RP (ratio of steps/s) | {_ratio(r['sac_hopper_overhead'], 'frozen')} | >= 0.97 |"
        )
    lines.append(f"| fit worker start, once per process (s) | {ppo['fit_worker_start_s']:.1f} | |")
    for k, v in rp.items():
        if k != "goal" and not isinstance(v, list):  # per-seed lists: in the JSON only
            goal = rp["goal"].get(k, "")
            lines.append(f"| {k} | {v:.3g} | {'<= ' + str(goal) if goal != '' else ''} |")
    if "fit_matmul_floor" in r:
        lines.append(
            f"| a fit update's {r['fit_matmul_floor']['matmuls_per_update']} matmuls alone (ms) | {r['fit_matmul_floor']['ms_per_update']:.2f} | |"
        )
    lines.append(f"| queue enqueue (windows/s) | {q['enqueue_windows_per_s']:.0f} | |")
    lines.append(
        f"| label write p50 / p99 (ms) | {q['label_write_ms_p50']:.2f} / {q['label_write_ms_p99']:.2f} | |"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
