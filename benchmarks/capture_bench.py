"""What recording windows for the page costs the trainer, and what replaying one costs the page.

    python -m benchmarks.capture_bench            # about 5 minutes on 2 cores
    python -m benchmarks.capture_bench --quick    # smoke run

1. Trainer steps/s with the callback (people scoring: no scorer, so no fits) and ``capture="state"`` (MuJoCo and
   classic-control states, the default) against ``capture="off"``: PPO on ``CartPole-v1`` and SAC on
   ``Walker2d-v5``. Frames are recorded only for envs with no state to record, so ``capture="frames"`` is
   measured on ``FramedCartPole``, CartPole's dynamics and drawing outside gymnasium's classic-control
   package (``render_mode="rgb_array"``: a 600x400 frame a step, kept at 120x80). Rounds alternate (``core_bench.alternate``) in one process, same
   seed; a ratio is the median over rounds of a variant's steps/s over the baseline's in the same round.
2. GIF build: 25-step ``Walker2d-v5`` windows at 320x240 through the page's zero-code replay (restore, render,
   encode), each window new to the renderer; the first build, which makes the env and its GL context, is
   reported apart.

Prints the figures and writes ``benchmarks/results/capture.json``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.core_bench import alternate, ratios
from benchmarks.web_bench import save, summary
from labeller.render import RenderRequest
from labeller.replay import GymReplay
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.capture import MUJOCO

RESULTS = Path(__file__).parent / "results" / "capture.json"
FRAMED = "FramedCartPole-v0"


class FramedCartPole(CartPoleEnv):
    """CartPole as an env of the user's own: no state the callback knows how to record, but a render mode."""


def env_for(env_id: str, capture: str) -> str:
    return FRAMED if capture == "frames" else env_id


GOALS = {"steps_ratio": 0.97, "gif_build_median_ms": 150.0}


def trainer_rate(algo: str, env_id: str, capture: str, steps: int, seed: int = 0) -> float:
    """Steps/s of ``algo`` on ``env_id`` over ``steps`` steps with the callback recording ``capture``."""
    with tempfile.TemporaryDirectory() as d:
        kwargs = {"render_mode": "rgb_array"} if capture == "frames" else None
        env = make_vec_env(
            env_for(env_id, capture), n_envs=4 if algo == "ppo" else 1, seed=seed, env_kwargs=kwargs
        )
        cb = TrajectoryFeedbackCallback(
            db=Path(d) / "q.sqlite", scorer=None, window_len=25 if algo == "sac" else 10, label_budget=100,
            capture=capture, seed=seed,  # type: ignore[arg-type]
        )  # fmt: skip
        if algo == "ppo":
            model: Any = PPO("MlpPolicy", env, n_steps=256, batch_size=256, n_epochs=2, seed=seed)
        else:
            model = SAC("MlpPolicy", env, learning_starts=100, batch_size=64, seed=seed)
        t0 = time.perf_counter()
        model.learn(steps, callback=cb)
        rate = steps / (time.perf_counter() - t0)
        env.close()
        return rate


def bench_trainer(algo: str, env_id: str, variants: list[str], steps: int, rounds: int) -> dict[str, Any]:
    runs = {v: (lambda _i, v=v: trainer_rate(algo, env_id, v, steps)) for v in variants}
    trainer_rate(algo, env_id, "off", steps // 4)  # warm imports and caches
    out = ratios(alternate(runs, rounds), baseline="off")
    return {"algo": algo, "env": env_id, "steps_per_round": steps, "rounds": rounds, **out}


def walker_windows(n: int, window_len: int = 25, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` windows of random actions: (pre-step states (W, 18), actions (W, 6)), as the trainer records them."""
    import gymnasium as gym

    env = gym.make("Walker2d-v5")
    env.reset(seed=seed)
    u: Any = env.unwrapped
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        states, actions = [], []
        for _ in range(window_len):
            states.append(np.concatenate([u.data.qpos, u.data.qvel]))
            a = rng.uniform(-1, 1, 6)
            actions.append(a)
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        out.append((np.array(states), np.array(actions)))
    return out


def bench_gif(n: int) -> dict[str, Any]:
    replay = GymReplay()
    spec = {"id": "Walker2d-v5", "kwargs": {}}
    times = []
    for states, actions in walker_windows(n + 1):
        request = RenderRequest(
            states, np.ones(len(states), dtype=bool), "Walker2d-v5", spec, MUJOCO, actions=actions
        )
        t0 = time.perf_counter()
        replay(request).to_gif(300, 1200)
        times.append(1000 * (time.perf_counter() - t0))
    return {
        "window_len": 25,
        "size": [replay.width, replay.height],
        "first_build_ms": round(times[0], 1),
        "build_ms": summary(times[1:]),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a smoke run: few steps and rounds")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args()
    torch.set_num_threads(1)
    if FRAMED not in gym.registry:
        gym.register(FRAMED, entry_point=FramedCartPole, max_episode_steps=500)
    os.environ.setdefault("MUJOCO_GL", "egl")
    ppo_steps, sac_steps, rounds, gifs = (1024, 200, 2, 3) if a.quick else (8192, 500, 7, 20)
    result: dict[str, Any] = {
        "scaled_down": f"rounds of {ppo_steps} PPO / {sac_steps} SAC steps, {rounds} rounds each (not full runs)",
        "machine": {"cpus": os.cpu_count(), "mujoco_gl": os.environ.get("MUJOCO_GL")},
        "goals": GOALS,
        "ppo_cartpole": bench_trainer("ppo", "CartPole-v1", ["off", "state", "frames"], ppo_steps, rounds),
        "sac_walker2d": bench_trainer("sac", "Walker2d-v5", ["off", "state"], sac_steps, rounds),
        "gif_walker2d": bench_gif(gifs),
    }
    state_ratios = [result[k]["ratio_state"] for k in ("ppo_cartpole", "sac_walker2d")]
    result["meets_goals"] = {
        "steps_ratio": bool(min(state_ratios) >= GOALS["steps_ratio"]),
        "gif_build_median_ms": bool(
            result["gif_walker2d"]["build_ms"]["median"] <= GOALS["gif_build_median_ms"]
        ),
    }
    save(a.out, result)


if __name__ == "__main__":
    main()
