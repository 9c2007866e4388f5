"""Sparse Hopper study: can scored windows stand in for a dense reward?

Conditions, each for ``--seeds`` seeds of ``--steps`` transitions of SAC (SB3 defaults, one env):

- ``dense``: Hopper's own reward (the ceiling);
- ``sparse``: the report's +1 per 0.23 m of new progress (``experiments.hopper_env``);
- ``rp-<budget>``: sparse, plus the reward learned from a simulated discrete scorer's 1..10 scores of
  ``--window-len``-step windows, asking at most ``budget`` labels;
- ``frozen-<budget>`` (only with ``--rp-from DIR``): sparse, plus the final reward model of the run
  ``DIR/rp-<budget>-s<seed>``, frozen from the first step (offline mode). It separates what the labels taught
  from what the agent did with a reward that changed under it: the same labels, no refits, no relabelling.

Every ``--eval-every`` steps the deterministic policy is run for ``--eval-episodes`` fixed-horizon episodes and
its true (dense) return recorded; the summary gives each condition's final return and its fraction of dense
SAC's. Outputs: ``results/hopper/{results.json,curves.csv,learning_curves.png}`` and one folder per run
under ``runs/hopper/`` (SB3 CSV log, label queue, reward model, policy). Reruns overwrite.

Choices for Hopper, and why (``python -m experiments.hopper --check-forms`` measures the first two: reward
models fitted on 1,000 discrete-scored 25-step windows, compared on 600 held-out ones; per-step correlation
with the true reward, the thing the agent is paid, in ``results/hopper/reward_forms.json``):

- reward form ``sas`` r(s, a, s'), not the library's default potential form: Hopper's observation excludes the
  torso x, so a potential Phi(s) cannot telescope to forward progress, while r(s, a, s') can read the
  velocities in s and s' (per-step correlation 0.87 against 0.26). The potential form's advantage (no
  constant to dawdle for) does not matter here: with a fixed horizon every episode has the same length, so
  a constant per-step offset does not change which policy is best.
- ``prior_scale`` 0 (no random prior functions in the ensemble): with a per-step prior of 0.2 the ``sas`` fit
  stopped early at a training loss 70x higher and a per-step correlation of 0.12 (a per-step prior summed
  over 25 steps is comparable to the labels' whole range; the library's default now divides the per-step
  prior by the window length for the per-step forms). The cost: the members then differ only by
  initialisation and bootstrap, so the gate's variance is smaller and less informed.
- ``reward_scale`` 1.0 (the library's default is 0.1): SAC's entropy bonus is tuned to a target entropy, so
  a learned reward of 0.1 per step would be swamped by it; dense Hopper pays about 1-3 per step.

Usage::

    python -m experiments.hopper                    # the full study (hours on 2 CPU cores)
    python -m experiments.hopper --quick            # a few thousand steps, one seed, one budget: a smoke run
    python -m experiments.hopper --db "$FEEDBACK_DB"  # the rp-<budget> runs' labels in one queue (file or URL)
    python -m experiments.hopper --measure-windows  # the window-length measurement in hopper_env's docstring
    python -m experiments.hopper --check-forms      # the reward-model comparison above (about a minute)
    python -m experiments.hopper --first-seed 2 --seeds 1 --out-dir results/hopper_s2   # seeds apart, then
    python -m experiments.hopper --merge results/hopper results/hopper_s2              # one summary
    python -m experiments.hopper --milestone 1.0 --budget-horizon 0.25 --reset-agent ...  # RESULTS.md's
    # protocol: labels in the first quarter, then fresh SAC networks on the finished reward (the callback's
    # reset_agent; --reset-after N is the same at a fixed step, the experiment's ResetAgent)
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import set_random_seed

from experiments.callbacks import PeriodicEval, make_feedback
from experiments.cli import parse_args
from experiments.core_study import refuse_runs_the_queue_holds
from experiments.hopper_env import MILESTONE, WINDOW_LEN, RewardMode, SparseHopperEnv, score_range
from experiments.outputs import machine, per_condition, plot_curves, write_csv, write_json
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig, TrajectoryFeedbackCallback, Window
from rp_callback.callback import COUNTERS
from rp_callback.db import describe
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.window import WindowBuffer, stack_windows


@dataclass
class Args:
    steps: int = 100_000  # SAC transitions per run
    seeds: int = 3  # runs per condition, seeds first_seed .. first_seed + seeds - 1
    first_seed: int = 0
    budgets: tuple[int, ...] = (250, 500, 1000)  # label budgets of the rp-<budget> conditions
    conditions: tuple[str, ...] = ()  # run only these (e.g. dense sparse rp-250); empty: all
    window_len: int = WINDOW_LEN  # steps per scored window
    scorer: str = "discrete"  # simulated scorer mode: discrete, continuous or noisy
    noise_std: float = 0.0  # score-point noise for the noisy scorer
    form: str = "sas"  # per-step reward form of the reward model (see the module docstring)
    reward_scale: float = 1.0  # the agent sees r_env + reward_scale * normalised r_hat
    prior_scale: float = 0.0  # std of the reward ensemble's random prior functions (see the module docstring)
    ensemble_size: int = 5
    net_arch: tuple[int, ...] = (256, 256)  # SAC's actor and critic widths (SB3 default)
    learning_starts: int = 100  # SB3 default
    max_episode_steps: int = 1000
    milestone: float = MILESTONE  # metres of new progress per sparse +1 (the report's 0.23; larger: sparser)
    budget_horizon: float = 0.5  # share of the run over which the label budget is spent
    retrain_growth: float = 0.0  # refit only once the label set has grown by this share (0.5: fewer refits)
    reset_after: int = (
        0  # re-initialise SAC's networks (not its replay buffer) after this many steps; 0: never
    )
    reset_agent: bool = False  # the callback's reset_agent: fresh SAC once the budget is spent and fit
    rp_from: str = ""  # runs folder whose rp-<budget>-s<seed>/rp.pt the frozen-<budget> conditions use
    dense_from: str = ""  # results.json whose dense runs stand in for running dense SAC (same steps, nets,
    # horizon: the dense reward does not depend on the milestone)
    eval_every: int = 10_000
    eval_episodes: int = 5
    threads: int = 1  # torch threads per run (run seeds in parallel processes to use more cores)
    out_dir: str = "results/hopper"
    runs_dir: str = "runs/hopper"
    # the label queue of every rp-<budget> run: a file or a database URL (postgresql+psycopg://...), each run
    # as rp-<budget>-s<seed>; "": each run's own <run dir>/feedback.sqlite
    db: str = ""
    quick: bool = False  # 2,000 steps, one seed, one budget, small nets: checks the pipeline in a minute
    measure_windows: bool = False  # measure window returns and visibility for W in window_lens instead
    window_lens: tuple[int, ...] = (10, 25, 50)
    measure_steps: int = 15_000  # dense SAC steps whose training windows the measurement uses
    check_forms: bool = False  # fit reward-model variants offline on scored windows and compare them instead
    merge: tuple[str, ...] = ()  # combine the runs of these output folders (seeds run apart) into out_dir

    def __post_init__(self) -> None:
        if self.quick:
            self.steps, self.seeds, self.budgets = 2_000, 1, self.budgets[:1]
            self.net_arch, self.learning_starts = (64, 64), 500
            self.eval_every, self.eval_episodes = 1_000, 1
            self.out_dir, self.runs_dir = f"{self.out_dir}/quick", f"{self.runs_dir}/quick"
        known = {"dense", "sparse"} | {f"rp-{b}" for b in self.budgets}
        if self.rp_from:
            known |= {f"frozen-{b}" for b in self.budgets}
        unknown = set(self.conditions) - known
        if unknown:
            raise SystemExit(f"unknown condition(s) {sorted(unknown)}; choose from {sorted(known)}")


# --- evaluation -------------------------------------------------------------------------------------------
def evaluate(model: SAC, episodes: int, max_episode_steps: int, seed: int) -> dict[str, float]:
    """Mean true (dense) return, milestones and distance of the deterministic policy over fixed-horizon episodes.

    The episode seeds depend only on ``seed``, so every condition is evaluated from the same starts.
    """
    env = SparseHopperEnv(max_episode_steps=max_episode_steps)
    dense, sparse, dist = [], [], []
    for ep in range(episodes):
        obs, info = env.reset(seed=10_000 + 100 * seed + ep)
        x0, d, s = info["x_position"], 0.0, 0.0
        while True:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            d, s = d + info["dense_reward"], s + info["milestones"]
            if terminated or truncated:
                break
        dense.append(d)
        sparse.append(s)
        dist.append(info["x_position"] - x0)
    env.close()
    return {
        "dense_return": float(np.mean(dense)),
        "sparse_return": float(np.mean(sparse)),
        "distance": float(np.mean(dist)),
    }


class ResetAgent(BaseCallback):
    """Re-initialises SAC's actor, critics, target critics, entropy coefficient and optimisers once, at ``at``
    steps, keeping the replay buffer (whose rewards the feedback callback keeps relabelled).

    For a study of what the agent learned while the reward was still being learned: after the label budget is
    spent the reward no longer changes, and a fresh agent learns from the whole (relabelled) buffer.

    The reset itself is the feedback callback's ``reset_agent`` (``--reset-agent``); what differs is when and
    for whom: this one fires at a fixed step, whether or not the budget is spent, without first fitting
    labels that arrived since the last fit, and with no feedback callback at all (the sparse and dense
    controls of RESULTS.md's reset study); it records no ``agent_resets`` figure.
    """

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at, self.done = at, False

    def _on_step(self) -> bool:
        if not self.done and self.num_timesteps >= self.at:
            self.done = True
            assert isinstance(self.model, SAC) and self.model.replay_buffer is not None
            self.model._setup_model()  # SB3 keeps an existing replay buffer
        return True


# --- one run ----------------------------------------------------------------------------------------------
# Args fields the feedback callback takes under the same name.
FEEDBACK_FIELDS = (
    "window_len", "ensemble_size", "form", "reward_scale", "prior_scale", "budget_horizon", "retrain_growth",
    "reset_agent",
)  # fmt: skip


def feedback_callback(
    args: Args, condition: str, seed: int, run_dir: Path
) -> TrajectoryFeedbackCallback | None:
    """``rp-<budget>``: learn from a simulated scorer; ``frozen-<budget>``: an earlier run's final model."""
    if condition.startswith("rp-"):
        low, high = score_range(args.window_len)
        scorer = SimulatedScorer(args.scorer, low, high, noise_std=args.noise_std, seed=seed)  # type: ignore[arg-type]
        budget = int(condition.removeprefix("rp-"))
        name = f"{condition}-s{seed}"
        return make_feedback(
            args,
            FEEDBACK_FIELDS,
            run_dir,
            scorer=scorer,
            label_budget=budget,
            run_name=name,
            seed=seed,
            db=args.db or None,
        )
    if condition.startswith("frozen-"):
        rp_path = Path(args.rp_from) / f"rp-{condition.removeprefix('frozen-')}-s{seed}" / "rp.pt"
        return make_feedback(args, ("reward_scale",), None, reward_model=rp_path, seed=seed)
    return None


def run_one(args: Args, condition: str, seed: int) -> dict[str, Any]:
    """Trains one condition with one seed; returns its curve, final evaluation and timings."""
    set_random_seed(seed)
    torch.set_num_threads(args.threads)
    run_dir = Path(args.runs_dir) / f"{condition}-s{seed}"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # a rerun starts fresh (the label queue would otherwise resume)
    run_dir.mkdir(parents=True)
    reward: RewardMode = "dense" if condition == "dense" else "sparse"
    env = Monitor(
        SparseHopperEnv(max_episode_steps=args.max_episode_steps, reward=reward, milestone=args.milestone)
    )
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=args.learning_starts,
        policy_kwargs={"net_arch": list(args.net_arch)},
        seed=seed,
        verbose=0,
    )
    model.set_logger(configure(str(run_dir), ["csv"]))
    feedback = feedback_callback(args, condition, seed, run_dir)
    recorder = PeriodicEval(
        lambda m: evaluate(m, args.eval_episodes, args.max_episode_steps, seed),  # type: ignore[arg-type]
        args.eval_every,
        step_key="step",
        at_start=True,
        at_end=True,
        dump=True,  # SAC dumps per 4 episodes only; this puts every evaluation in the CSV
    )
    callbacks: list[BaseCallback] = [recorder] if feedback is None else [feedback, recorder]
    if args.reset_after:
        callbacks.append(ResetAgent(args.reset_after))
    t0 = time.perf_counter()
    model.learn(args.steps, callback=CallbackList(callbacks))
    seconds = time.perf_counter() - t0
    model.save(run_dir / "policy.zip")
    train_seconds = seconds - recorder.seconds
    out: dict[str, Any] = {
        "condition": condition,
        "seed": seed,
        "curve": recorder.curve,
        "final": recorder.curve[-1],
        "seconds": seconds,
        "train_seconds": train_seconds,
        "seconds_per_1k_steps": 1000.0 * train_seconds / args.steps,
    }
    if feedback is not None:
        rm = feedback.reward_model
        out["labels"] = (
            len(feedback.labels) if feedback.train_reward_model or rm is None else int(rm.n_labels)
        )
        out["feedback"] = {k: float(feedback.figures[k]) for k in COUNTERS}
        if "agent_reset_step" in feedback.figures:
            out["agent_reset_step"] = int(feedback.figures["agent_reset_step"])
    return out


# --- summary, files, figure -------------------------------------------------------------------------------
def summarize(runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per condition: mean and std of the final dense return, its fraction of dense SAC's, mean labels."""
    dense = [r["final"]["dense_return"] for r in runs if r["condition"] == "dense"]
    dense_mean = float(np.mean(dense)) if dense else float("nan")

    def figures(rs: list[dict[str, Any]]) -> dict[str, float]:
        finals = np.array([r["final"]["dense_return"] for r in rs])
        return {
            "final_dense_return_mean": float(finals.mean()),
            "final_dense_return_std": float(finals.std()),
            "fraction_of_dense": float(finals.mean() / dense_mean) if dense else float("nan"),
            "final_distance_mean": float(np.mean([r["final"]["distance"] for r in rs])),
            "seconds_per_1k_steps": float(np.mean([r["seconds_per_1k_steps"] for r in rs])),
            "labels_mean": float(np.mean([r.get("labels", 0) for r in rs])),
            "seeds": len(rs),
        }

    return per_condition(runs, figures)


# The settings every run of one study shares; merged studies must agree on them.
RUN_SETTINGS = (
    "steps", "net_arch", "max_episode_steps", "learning_starts", "eval_every", "eval_episodes", "window_len",
    "scorer", "noise_std", "form", "reward_scale", "prior_scale", "ensemble_size", "milestone",
    "budget_horizon", "retrain_growth", "reset_after", "reset_agent",
)  # fmt: skip


def merged_settings(args: Args, studies: list[dict[str, Any]]) -> dict[str, Any]:
    """The run settings of the studies being merged (not the merge command's defaults), checked to agree."""
    ran = [d["args"] for d in studies if not d["args"].get("merge")] or [d["args"] for d in studies]
    for d in ran[1:]:
        for key in RUN_SETTINGS:
            a, b = ran[0].get(key, getattr(Args, key, None)), d.get(key, getattr(Args, key, None))
            if a != b:
                raise ValueError(f"the merged studies differ in {key}: {a} vs {b}")
    return {**ran[0], "merge": list(args.merge), "out_dir": args.out_dir}


CURVE_COLUMNS = ("condition", "seed", "step", "dense_return", "sparse_return", "distance")


def write_outputs(
    args: Args, runs: list[dict[str, Any]], summary: dict[str, Any], settings: dict[str, Any] | None = None
) -> Path:
    """``results.json`` (settings, summary, runs), ``curves.csv`` and ``learning_curves.png`` in ``out_dir``."""
    out = Path(args.out_dir)
    if settings is None:
        settings = {k: v for k, v in dataclasses.asdict(args).items() if k != "extra"}
    if settings.get("db"):
        settings = {**settings, "db": describe(settings["db"])}  # a URL's password is never written
    write_json(
        out / "results.json", {"args": settings, "machine": machine(), "summary": summary, "runs": runs}
    )
    rows = [
        {"condition": r["condition"], "seed": r["seed"], **row, "step": int(row["step"])}
        for r in runs
        for row in r["curve"]
    ]
    # csv's own line end, which the committed curves.csv files have
    write_csv(out / "curves.csv", rows, CURVE_COLUMNS, line_end="\r\n")
    plot_curves(
        out / "learning_curves.png",
        runs,
        "Sparse Hopper: SAC dense, sparse, sparse + reward from scored windows",
        y="dense_return",
        x="step",
        band="std",
        xlabel="SAC transitions",
        ylabel=f"true (dense) return, {args.max_episode_steps}-step episodes",
    )
    return out


# --- the window-length measurement ------------------------------------------------------------------------
PERCEPTION_NOISE_CM = (3, 6, 10)


class StepRecorder(BaseCallback):
    """Keeps every training step's dense truth, x position before and after, and episode ends."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[float, float, float, bool]] = []

    def _on_step(self) -> bool:
        self.rows.append(_step_row(self.locals["infos"][0], bool(self.locals["dones"][0])))
        return True


def _step_row(info: dict[str, Any], done: bool) -> tuple[float, float, float, bool]:
    """(dense truth, x before, x after, episode ended) of one step; Hopper's x_velocity is dx / 0.008 s."""
    x = float(info["x_position"])
    return float(info["dense_reward"]), x - float(info["x_velocity"]) * 0.008, x, done


def window_stats(
    rows: list[tuple[float, float, float, bool]], w: int, rng: np.random.Generator
) -> dict[str, float]:
    """Statistics of non-overlapping W-step windows (inside episodes) of recorded steps.

    ``seen_corr_<n>cm`` is the correlation of the window's dense return with what a person is modelled to see:
    the torso's displacement plus Gaussian noise of n cm (the 320-pixel frame spans about 3.3 m, so 3 cm is
    3 pixels; a floor square is 33 cm).
    """
    returns, dxs = [], []
    i = 0
    while i < len(rows):
        chunk: list[tuple[float, float, float, bool]] = []
        while i < len(rows) and len(chunk) < w:
            chunk.append(rows[i])
            i += 1
            if chunk[-1][3]:
                break
        if len(chunk) == w:
            returns.append(sum(c[0] for c in chunk))
            dxs.append(chunk[-1][2] - chunk[0][1])
    r, dx = np.array(returns), np.array(dxs)
    seen = {
        cm: np.mean([np.corrcoef(r, dx + rng.normal(0, cm / 100, len(dx)))[0, 1] for _ in range(20)])
        for cm in PERCEPTION_NOISE_CM
    }
    low, high = score_range(w)
    scores = SimulatedScorer("discrete", low, high)
    levels = np.array([scores.score_return(float(v)) for v in r])
    _, counts = np.unique(levels, return_counts=True)
    p = counts / counts.sum()
    return {
        "windows": len(r),
        "return_mean": float(r.mean()),
        "return_std": float(r.std()),
        "return_p5": float(np.percentile(r, 5)),
        "return_p95": float(np.percentile(r, 95)),
        "dx_std_m": float(dx.std()),
        "dx_abs_mean_m": float(np.abs(dx).mean()),
        "progress_share_of_return_var": float(np.var(dx / 0.008) / max(np.var(r), 1e-12)),
        **{f"seen_corr_{cm}cm": float(v) for cm, v in seen.items()},
        "discrete_levels_used": len(counts),
        "discrete_entropy_bits": float(-(p * np.log2(p)).sum()),
    }


def measure_windows(args: Args) -> dict[str, Any]:
    """Window returns and visibility for each W, on random-policy and dense-SAC training steps."""
    set_random_seed(args.first_seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.first_seed)
    env = SparseHopperEnv(max_episode_steps=args.max_episode_steps, reward="dense")
    random_rows: list[tuple[float, float, float, bool]] = []
    for ep in range(3):
        env.reset(seed=args.first_seed + ep)
        while True:
            _, _, term, trunc, info = env.step(rng.uniform(-1, 1, 3))
            random_rows.append(_step_row(info, term or trunc))
            if term or trunc:
                break
    rec = StepRecorder()
    model = SAC(
        "MlpPolicy",
        Monitor(env),
        learning_starts=1000,
        policy_kwargs={"net_arch": [64, 64]},
        seed=args.first_seed,
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(args.measure_steps, callback=rec)
    sac_seconds = time.perf_counter() - t0
    steps_file = (
        Path(args.runs_dir) / "window_len_steps.npy"
    )  # (dense, x before, x after, done), to re-analyse
    steps_file.parent.mkdir(parents=True, exist_ok=True)
    np.save(steps_file, np.array(rec.rows + random_rows))
    late = rec.rows[len(rec.rows) // 2 :]  # the second half of training: a policy that has begun to move
    final = evaluate(model, 2, args.max_episode_steps, args.first_seed)
    out: dict[str, Any] = {
        "sac_steps": args.measure_steps,
        "sac_seconds": sac_seconds,
        "final_policy": final,
        "perception_noise_cm": list(PERCEPTION_NOISE_CM),
        "by_window_len": {},
    }
    for w in args.window_lens:
        out["by_window_len"][str(w)] = {
            "random": window_stats(random_rows, w, rng),
            "sac_training_all": window_stats(rec.rows, w, rng),
            "sac_training_second_half": window_stats(late, w, rng),
        }
    return out


# --- the reward-model check ------------------------------------------------------------------------------
def scored_windows(n: int, window_len: int, seed: int) -> list[Window]:
    """``n`` windows of 300-step episodes of random actions around a per-episode bias (some move, some fall)."""
    env = SparseHopperEnv(max_episode_steps=300)
    rng = np.random.default_rng(seed)
    buf = WindowBuffer(1, window_len)
    out: list[Window] = []
    episode = 0
    while len(out) < n:
        obs, _ = env.reset(seed=seed + episode)
        episode += 1
        bias = rng.uniform(-0.7, 0.7, 3)
        while True:
            action = np.clip(bias + rng.normal(0, 0.5, 3), -1, 1).astype(np.float32)
            nxt, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            info = dict(info, terminal_observation=nxt) if done else info
            out += buf.add(
                obs[None], action[None], nxt[None], np.array([done]), [info], truth_key="dense_reward"
            )
            obs = nxt
            if done:
                break
    return out[:n]


def check_forms(args: Args, n_train: int = 1000, n_test: int = 600) -> dict[str, Any]:
    """Held-out agreement of reward models fitted on discrete scores, per form and prior scale.

    ``window_corr``: predicted vs true window return; ``step_corr``: predicted vs true per-step reward, the
    thing the agent is paid.
    """
    torch.set_num_threads(args.threads)
    windows = scored_windows(n_train + n_test, args.window_len, args.first_seed)
    train, test = windows[:n_train], windows[n_train:]
    scorer = SimulatedScorer(args.scorer, *score_range(args.window_len), noise_std=args.noise_std)  # type: ignore[arg-type]
    labels = LabelSet()
    for w in train:
        labels.add(w, scorer.score_return(w.true_return or 0.0))
    batch = stack_windows(test)
    mask = batch["mask"]
    truth = np.stack([w.truth for w in test])  # type: ignore[misc]
    env = SparseHopperEnv()
    default_prior = RewardNetConfig().prior_scale
    rows = []
    for form in ("potential", "sas"):
        for prior in (default_prior, 0.0):
            cfg = RewardNetConfig(form=form, ensemble_size=args.ensemble_size, prior_scale=prior)
            spaces = env.observation_space, env.action_space
            model = RewardModel(*spaces, cfg, seed=args.first_seed, window_len=args.window_len)  # type: ignore[arg-type]
            metrics = fit_reward_model(model, *labels.batch(), np.random.default_rng(args.first_seed))
            pred_w, _ = model.predict_windows(batch)
            pred_s, _ = model.predict_steps(
                batch["obs"][mask], batch["actions"][mask], batch["next_obs"][mask]
            )
            rows.append(
                {
                    "form": form,
                    "prior_scale": prior,
                    "window_corr": float(np.corrcoef(pred_w, truth.sum(1))[0, 1]),
                    "step_corr": float(np.corrcoef(pred_s, truth[mask])[0, 1]),
                    **{f"fit_{k}": float(v) for k, v in metrics.items()},
                }
            )
            print({k: round(v, 3) if isinstance(v, float) else v for k, v in rows[-1].items()}, flush=True)
    return {
        "n_train": n_train,
        "n_test": n_test,
        "window_len": args.window_len,
        "scorer": args.scorer,
        "fits": rows,
    }


def dense_runs_from(args: Args) -> list[dict[str, Any]]:
    """The dense SAC runs of an earlier study, checked to have been run with this study's settings."""
    path = Path(args.dense_from)
    if not path.is_file():
        raise FileNotFoundError(
            f"--dense-from {path}: no such results.json (a finished hopper study writes one)"
        )
    done = json.loads(path.read_text())
    for key in ("steps", "net_arch", "max_episode_steps", "learning_starts", "eval_episodes"):
        mine, theirs = getattr(args, key), done["args"][key]
        if (list(mine) if isinstance(mine, tuple) else mine) != theirs:
            raise ValueError(f"--dense-from {path} was run with {key}={theirs}, this study has {mine}")
    runs = [dict(r, dense_from=str(path)) for r in done["runs"] if r["condition"] == "dense"]
    if not runs:
        raise ValueError(f"--dense-from {path} has no dense runs")
    return runs


def main(argv: list[str] | None = None) -> None:
    args = parse_args(Args, argv, doc=__doc__)
    if args.measure_windows or args.check_forms:
        result = measure_windows(args) if args.measure_windows else check_forms(args)
        name = "window_len.json" if args.measure_windows else "reward_forms.json"
        write_json(Path(args.out_dir) / name, result)
        print(json.dumps(result, indent=2))
        return
    if args.merge:
        found = [Path(d) / "results.json" for d in args.merge if (Path(d) / "results.json").is_file()]
        for d in args.merge:
            if not (Path(d) / "results.json").is_file():
                print(f"skipping {d}: no results.json (its run has not finished)")
        studies = [json.loads(f.read_text()) for f in found]
        runs = [r for d in studies for r in d["runs"]]
        keep = {(r["condition"], r["seed"]): r for r in runs}  # a run found twice: the later folder's
        out = write_outputs(
            args, list(keep.values()), summarize(list(keep.values())), merged_settings(args, studies)
        )
        print(json.dumps(summarize(list(keep.values())), indent=2))
        print(f"merged {len(keep)} runs from {', '.join(args.merge)} into {out}/")
        return
    conditions = list(args.conditions) or ["dense", "sparse", *(f"rp-{b}" for b in args.budgets)]
    runs = dense_runs_from(args) if args.dense_from else []
    if args.dense_from:
        conditions = [c for c in conditions if c != "dense"]
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.db:
        refuse_runs_the_queue_holds(
            args.db, [f"{c}-s{s}" for c in conditions if c.startswith("rp-") for s in seeds]
        )
    for seed in seeds:
        for cond in conditions:
            r = run_one(args, cond, seed)
            runs.append(r)
            print(
                f"{cond:>8} seed {seed}: final dense return {r['final']['dense_return']:8.1f}, "
                f"distance {r['final']['distance']:6.2f} m, {r['seconds_per_1k_steps']:.1f} s per 1K steps"
                + (f", {r['labels']} labels" if "labels" in r else ""),
                flush=True,
            )
            write_outputs(args, runs, summarize(runs))  # after every run, so a stopped study keeps its seeds
    summary = summarize(runs)
    out = write_outputs(args, runs, summary)
    print(json.dumps(summary, indent=2))
    print(f"wrote {out}/results.json, curves.csv, learning_curves.png; runs under {args.runs_dir}/")


if __name__ == "__main__":
    main()
