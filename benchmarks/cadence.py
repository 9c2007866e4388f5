"""What learning costs at the cadence users run: whole PPO four-rooms runs, 300K transitions, 200 labels.

    python -m benchmarks.cadence                     # 5 rounds of DEFAULT's variants (about 85 minutes)
    python -m benchmarks.cadence --rounds 1 --steps 20000 --budget 14 --out /tmp/c.json   # smoke run
    python -m benchmarks.cadence --variants plain,callback --out /tmp/c.json     # some of them
    python -m benchmarks.cadence --threads 0 --out /tmp/c.json  # torch's own thread count (a script that never
                                                                # sets it)

Every run is a fresh process, as a user's is: interpreter start, imports, env and agent construction, the
fit worker's start and the whole ``learn`` are charged to it. The variants run in turn, each round starting
one variant further along, and a variant's ratio in a round is plain PPO's seconds over its own in that round
(of the whole process, start-up included, and of ``learn`` alone); the median and range over rounds are
reported. The setting is the studies': PPO with 8 sub-envs, ``n_steps=256``, ``batch_size=256``, one torch
thread (``--threads``), the noise-free discrete scorer, the library's defaults otherwise (on 2+ cores the
fits run in the fit worker). Each callback run also reports where its time went (``benchmarks.callback_profile``'s phases)
and every fit it made: labels, epochs, the fit's own seconds and how long the trainer waited for it.
Writes ``benchmarks/results/cadence.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

# A variant: the callback's keyword arguments (None: plain PPO, no callback).
VARIANTS: dict[str, dict[str, Any] | None] = {
    "plain": None,
    "callback": {},  # the library's defaults
    "inline": {"background_fit": False},  # every fit in the trainer's process
    "growth": {"retrain_growth": 0.2},  # a refit once the label set has grown by a fifth as well
    "overlap": {"fit_overlap": 1},  # each fit joined a rollout later, so it has two rollouts to finish in
    "caller-threads": {"fit_threads": 0},  # fits on the trainer's torch thread count (the default is 1)
    # a frozen reward model (fit beforehand on 200 scored random-walk windows, loaded from its file as a user
    # would) with the gate queueing windows that nobody scores
    "frozen": {"train_reward_model": True, "retrain_every": 10**9},
}
DEFAULT = "plain,callback,growth,overlap,frozen"  # what benchmarks/results/cadence.json holds
FROZEN_FILE = "frozen-rp.pt"  # in the benchmark's directory, written once before the rounds
FIT_KEYS = ("seconds", "epochs", "n_train")  # of each fit's figures (fit_reward_model's)


def child(variant: str, steps: int, budget: int, seed: int, out: Path, threads: int = 1) -> None:
    """One run in this process (``--one``): writes its seconds, phases and fits to ``out``."""
    t_import = time.perf_counter()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    import experiments  # noqa: F401  (registers FourRooms-v0)
    from benchmarks.callback_profile import PHASES, own_time, timed_phases
    from labeller.scorer import SimulatedScorer
    from rp_callback import TrajectoryFeedbackCallback
    from rp_callback.fit_worker import FitWorker

    if threads:
        torch.set_num_threads(threads)  # 1: the studies' setting, one agent per core (0: torch's own choice)
    imports_s = time.perf_counter() - t_import
    kwargs = VARIANTS[variant]
    if variant == "frozen":
        kwargs = {**kwargs, "reward_model": out.parent.parent / FROZEN_FILE}
    t0 = time.perf_counter()
    algo = PPO(
        "MlpPolicy", make_vec_env("FourRooms-v0", n_envs=8, seed=seed), n_steps=256, batch_size=256, seed=seed
    )
    cb = None
    fits: list[dict[str, float]] = []
    if kwargs is not None:
        cb = TrajectoryFeedbackCallback(
            db=out.with_suffix(".sqlite"),
            scorer=None if variant == "frozen" else SimulatedScorer("discrete", -10, 10),
            label_budget=budget,
            run_name=variant,
            seed=seed,
            **kwargs,
        )
    waited: list[float] = []  # the trainer's wait for the worker's fit it is about to take
    result, after_fit = FitWorker.result, TrajectoryFeedbackCallback._after_fit

    def timed_result(self: Any) -> Any:
        w0 = time.perf_counter()
        try:
            return result(self)
        finally:
            waited.append(time.perf_counter() - w0)

    def record_fit(self: Any, figures: dict[str, float], batch: dict[str, np.ndarray]) -> dict[str, float]:
        fit = {"labels": float(len(batch["mask"])), **{k: figures[k] for k in FIT_KEYS}}
        fit["join_wait_s"] = waited.pop() if waited else figures["seconds"]  # inline: the whole fit
        fits.append(fit)
        return after_fit(self, figures, batch)

    FitWorker.result = timed_result  # type: ignore[method-assign]
    TrajectoryFeedbackCallback._after_fit = record_fit  # type: ignore[method-assign]
    phases: dict[str, float] = defaultdict(float)
    with timed_phases(phases, PHASES):
        t1 = time.perf_counter()
        algo.learn(steps, callback=cb)
        learn_s = time.perf_counter() - t1
    summary = {
        "variant": variant,
        "imports_s": imports_s,
        "setup_s": t1 - t0,
        "learn_s": learn_s,
        "callback_own_s": own_time({"phases": phases}),
        "phases": {phase: phases[phase] for _, _, phase in PHASES if phase in phases},  # in PHASES' order
        "fits": fits,
        "labels": len(cb.labels) if cb is not None else 0,
        "torch_threads": torch.get_num_threads(),
        "success": float(np.mean(algo.ep_success_buffer)) if algo.ep_success_buffer else float("nan"),
    }
    out.write_text(json.dumps(summary))


def write_frozen_model(path: Path) -> None:
    """The frozen variant's reward model: ``core_bench``'s, fit on 200 scored random-walk windows."""
    from benchmarks.core_bench import labelled, model
    from rp_callback.trainer import fit_reward_model

    frozen = model()
    fit_reward_model(frozen, *labelled(200).batch(), np.random.default_rng(0))
    frozen.save(path)


def run_one(
    variant: str, steps: int, budget: int, seed: int, tmp: Path, i: int, threads: int = 1
) -> dict[str, Any]:
    """A variant's run in a fresh interpreter; its summary with ``process_s``, the process's wall seconds."""
    run_dir = tmp / f"{variant}-{i}"  # a run's own directory: its queue, and the rp.pt it checkpoints
    run_dir.mkdir()
    out = run_dir / "run.json"
    cmd = [sys.executable, "-m", "benchmarks.cadence", "--one", variant, "--steps", str(steps)]
    cmd += ["--budget", str(budget), "--seed", str(seed), "--threads", str(threads), "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdin=subprocess.DEVNULL)
    r: dict[str, Any] = json.loads(out.read_text())
    r["process_s"] = time.perf_counter() - t0
    return r


def measure(
    variants: list[str], rounds: int, steps: int, budget: int, seed: int, threads: int = 1
) -> dict[str, Any]:
    """Every variant once per round, in turn (each round starts one further along); ratios to plain."""
    from benchmarks.core_bench import alternate

    with tempfile.TemporaryDirectory() as d:
        if "frozen" in variants:
            write_frozen_model(Path(d) / FROZEN_FILE)

        def run(variant: str, i: int) -> dict[str, Any]:
            got = run_one(variant, steps, budget, seed, Path(d), i, threads)
            print(
                f"round {i + 1}/{rounds} {variant}: {got['process_s']:.1f} s (learn {got['learn_s']:.1f} s)"
            )
            return got

        runs = alternate({v: (lambda i, v=v: run(v, i)) for v in variants}, rounds)
    out: dict[str, Any] = {
        "steps": steps,
        "label_budget": budget,
        "rounds": rounds,
        "cpu_count": os.cpu_count(),
        "threads": threads,
        "runs": runs,
        "ratios": {},
    }
    for v in variants:
        if v == "plain":
            continue
        row: dict[str, Any] = {}
        for key in ("process_s", "learn_s"):
            r = np.array([p[key] for p in runs["plain"]]) / np.array([x[key] for x in runs[v]])
            row[key] = {
                "median": float(np.median(r)),
                "range": [float(r.min()), float(r.max())],
                "rounds": r.tolist(),
            }
        out["ratios"][v] = row
    return out


def fit_rows(runs: list[dict[str, Any]]) -> list[dict[str, float]]:
    """Each fit's median over rounds, in order: labels, epochs, the fit's seconds, the trainer's wait."""
    n = min(len(r["fits"]) for r in runs)
    rows = []
    for i in range(n):
        fits = [r["fits"][i] for r in runs]
        rows.append({k: float(np.median([f.get(k, 0.0) for f in fits])) for k in fits[0]})
    return rows


def format_report(r: dict[str, Any]) -> str:
    """The performance page's tables of these runs (``benchmarks.report``), and where each variant's time went."""
    from benchmarks.report import cadence_fits_table, cadence_table

    lines = [
        f"{r['steps']} transitions, {r['label_budget']} labels, {r['rounds']} rounds, each run a fresh process",
        cadence_table([r], ["this one"]),
    ]
    for v in r["ratios"]:
        if not fit_rows(r["runs"][v]):
            continue
        lines += ["", f"{v}: its fits (medians over rounds)", cadence_fits_table(r, v)]
        phases = {
            k: np.median([x["phases"].get(k, 0.0) for x in r["runs"][v]]) for k in r["runs"][v][0]["phases"]
        }
        lines += ["", f"{v}: where the callback's time went (s, medians)", "| phase | s |", "|---|---|"]
        lines += [f"| {k} | {s:.2f} |" for k, s in phases.items() if s >= 0.005]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any] | None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=300_000)
    p.add_argument("--budget", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch threads of each run (0: torch's own choice)")
    p.add_argument("--variants", default=DEFAULT, help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--one", choices=list(VARIANTS), help=argparse.SUPPRESS)  # a child's run
    p.add_argument("--out", default="benchmarks/results/cadence.json")
    a = p.parse_args(argv)
    if a.one:
        child(a.one, a.steps, a.budget, a.seed, Path(a.out), a.threads)
        return None
    variants = a.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or "plain" not in variants:
        p.error(f"--variants: plain and any of {', '.join(VARIANTS)} (got {a.variants})")
    result = measure(variants, a.rounds, a.steps, a.budget, a.seed, a.threads)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(format_report(result))
    return result


if __name__ == "__main__":
    main()
