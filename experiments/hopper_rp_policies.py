"""Does a Hopper run's final reward model prefer dense SAC's behaviour to its own agent's?

    python -m experiments.hopper_rp_policies          # the committed study's runs (a few minutes)
    python -m experiments.hopper_rp_policies --episodes 2 --out /tmp/x.json runs/hopper_1m/rp-500-s0

``hopper_rp_accuracy`` reads how well the online reward model tracked the truth on the windows the agent
produced while it was still being fitted. This asks the question that matters once the label budget is
spent: for each RP run's final reward model (``rp.pt``), roll out the final policies of the dense, sparse and
RP runs (deterministic, fixed-horizon episodes from the same starts) and compare, policy by policy, the true
(dense) return with the return the reward model pays (its normalised per-step reward summed over the
episode, before ``reward_scale``). If the model pays dense SAC's hopping more than its own agent's
behaviour, the reward model is not what holds the agent back: the optimisation is. If it pays its own agent
as much or more, the model is wrong where the agent went after the last label.

Also reported per reward model: the per-step correlation with the truth on all rolled-out states pooled,
and within each policy. Output: ``results/hopper_1m/rp_policies.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import SAC

from experiments.hopper_env import SparseHopperEnv
from experiments.outputs import write_json
from rp_callback import RewardModel

DEFAULT_RP = ["runs/hopper_1m/rp-500-s0", "runs/hopper_1m/rp-500-s1", "runs/hopper_1m/rp-500-s2"]
DEFAULT_POLICIES = [
    "runs/hopper/dense-s0",
    "runs/hopper_s1/dense-s1",
    "runs/hopper_s2/dense-s2",
    "runs/hopper_1m/sparse-s0",
    "runs/hopper_1m/sparse-s1",
    "runs/hopper_1m/sparse-s2",
]


def rollout(policy_dir: Path, episodes: int, max_steps: int) -> dict[str, np.ndarray]:
    """Transitions of the final deterministic policy over ``episodes`` fixed-horizon episodes."""
    model = SAC.load(policy_dir / "policy.zip", device="cpu")
    env = SparseHopperEnv(max_episode_steps=max_steps)
    obs_l, act_l, nxt_l, truth_l, ep_l = [], [], [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=50_000 + ep)
        while True:
            action, _ = model.predict(obs, deterministic=True)
            nxt, _, terminated, truncated, info = env.step(action)
            obs_l.append(obs)
            act_l.append(action)
            nxt_l.append(nxt)
            truth_l.append(info["dense_reward"])
            ep_l.append(ep)
            obs = nxt
            if terminated or truncated:
                break
    env.close()
    return {
        "obs": np.asarray(obs_l, np.float32),
        "actions": np.asarray(act_l, np.float32),
        "next_obs": np.asarray(nxt_l, np.float32),
        "truth": np.asarray(truth_l, np.float64),
        "episode": np.asarray(ep_l),
    }


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rp_runs", nargs="*", default=DEFAULT_RP, help="run folders holding rp.pt and policy.zip")
    p.add_argument("--policies", nargs="*", default=DEFAULT_POLICIES, help="more run folders to roll out")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--out", default="results/hopper_1m/rp_policies.json")
    args = p.parse_args(argv)

    dirs = list(dict.fromkeys([*args.rp_runs, *args.policies]))
    rolls = {d: rollout(Path(d), args.episodes, args.max_steps) for d in dirs}
    episodes = float(args.episodes)
    out: dict[str, Any] = {"episodes": args.episodes, "max_steps": args.max_steps, "models": {}}
    for rp_dir in args.rp_runs:
        model = RewardModel.load(Path(rp_dir) / "rp.pt")
        rows, pooled_r, pooled_t = {}, [], []
        for d, tr in rolls.items():
            r = model.agent_reward(tr["obs"], tr["actions"], tr["next_obs"]).astype(np.float64)
            pooled_r.append(r)
            pooled_t.append(tr["truth"])
            rows[d] = {
                "true_return": float(tr["truth"].sum() / episodes),
                "rp_return": float(r.sum() / episodes),
                "corr_within": _corr(r, tr["truth"]),
            }
        own = rows[rp_dir]
        dense = [v for k, v in rows.items() if "/dense-" in k]
        true_ret = np.array([v["true_return"] for v in rows.values()])
        rp_ret = np.array([v["rp_return"] for v in rows.values()])
        out["models"][rp_dir] = {
            "policies": rows,
            "corr_pooled": _corr(np.concatenate(pooled_r), np.concatenate(pooled_t)),
            # Spearman: do the policies come in the same order by what the model pays as by the truth?
            "rank_corr_policies": _corr(_ranks(true_ret), _ranks(rp_ret)),
            "own_rp_return": own["rp_return"],
            "dense_rp_return_mean": float(np.mean([v["rp_return"] for v in dense]))
            if dense
            else float("nan"),
            "prefers_dense": bool(dense and min(v["rp_return"] for v in dense) > own["rp_return"]),
        }
    print(f"{'reward model':34s} {'policy':30s} {'true return':>11s} {'RP return':>10s} {'corr':>6s}")
    for rp_dir, m in out["models"].items():
        for d, v in m["policies"].items():
            print(
                f"{rp_dir:34s} {d:30s} {v['true_return']:11.1f} {v['rp_return']:10.1f} {v['corr_within']:6.2f}"
            )
        print(
            f"{rp_dir:34s} pooled per-step corr {m['corr_pooled']:.2f}, rank corr over policies "
            f"{m['rank_corr_policies']:.2f}; pays every dense policy more than its own: {m['prefers_dense']}"
        )
    write_json(Path(args.out), out)
    return out


if __name__ == "__main__":
    main()
