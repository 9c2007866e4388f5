"""The report's sparse Hopper: gymnasium's ``Hopper-v5`` paying +1 per 0.23 m of new forward progress.

Reward. +1 each time the torso's x position passes the next milestone, milestones being 0.23 m apart and
counted from where the episode started; a milestone is paid once per episode (going back and forth pays
nothing new), so the episode's sparse return is ``floor(max forward distance / 0.23)``.

Horizon. ``fixed_horizon=True`` (the default) switches off Hopper's early termination when it is unhealthy
(fallen, or tilted past 0.2 rad), so every episode lasts exactly ``max_episode_steps`` steps and ends with
``truncated``. Why: with termination, the episode's length itself carries reward information. A learned
reward that is positive on average pays the agent to stay alive and one that is negative pays it to fall
early, whatever the labels said; with a sparse env reward the learned reward is almost all the agent sees, so
this bias dominates. With a fixed horizon the agent is paid only for what happens in the steps, and a fallen
Hopper is simply seen (and scored) lying on the floor. ``fixed_horizon=False`` gives Hopper's usual
termination, for comparison with published numbers.

Truth. ``info["dense_reward"]`` is Hopper's standard reward for the step, ``forward + healthy - ctrl_cost``
(``info["reward_forward"] + info["reward_survive"] + info["reward_ctrl"]``; v5 pays the healthy bonus only
while healthy, so a fallen Hopper earns about 0 per step, not 1). ``info["render_state"]`` is
``concatenate([qpos, qvel])`` (float64, shape (12,)), from which ``labeller.render_hopper`` redraws a window.

Window length. The default recommended for Hopper is **W = 25** steps (0.2 s of motion), not the four-rooms 10.
A label is only as useful as the agreement between the window's true return and what a person can see, and
a person sees the torso's displacement. Measured with ``python -m experiments.hopper --measure-windows``
(``results/hopper/window_len.json``; non-overlapping windows of a random policy and of dense SAC's first 15K
training steps; a person modelled as seeing the displacement plus Gaussian noise; the 320-pixel frame spans
about 3.3 m, a floor square is 0.33 m):

====  =====================  ============================================  =========================
W     displacement std (m)   corr(dense window return, seen displacement)  candidate windows per
      random / SAC           SAC windows, noise 3 / 6 / 10 cm              100K steps
====  =====================  ============================================  =========================
10    0.040 / 0.048          0.81 / 0.60 / 0.42                            10,000
25    0.093 / 0.114          0.92 / 0.85 / 0.72                            4,000
50    0.172 / 0.212          0.95 / 0.92 / 0.87                            2,000
====  =====================  ============================================  =========================

(Random-policy windows: 0.75 / 0.54 / 0.35, 0.90 / 0.79 / 0.63, 0.94 / 0.90 / 0.82.) Progress explains about
80 % of the window return's variance at every W (the rest is the healthy bonus and control cost), so the
difference is visibility: in 10 steps the torso moves about as much as a person's judgement errs, and the
labels would mostly record noise. W = 25 recovers most of the gain; W = 50 adds a little more at half the
candidates, so that a budget of 1,000 labels over the first half of a 100K-step run would label every window
and leave the uncertainty gate nothing to choose, and each label says less about which steps were good. A
25-step window plays as a one-second GIF (40 ms a frame, 5x slow motion). If people find 25-step windows
hard to judge, W = 50 is the next thing to try.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import gymnasium as gym
import numpy as np

MILESTONE = 0.23  # metres of new forward progress per +1 (the report's value)
MAX_EPISODE_STEPS = 1000  # Hopper-v5's time limit
WINDOW_LEN = 25  # recommended feedback window for Hopper: 0.2 s of motion (see the module docstring)
# Simulated-scorer range for 25-step windows of the dense truth, mapped onto 1..10. A window's dense return is
# about 25 * (healthy + speed * 1 s/m) - ctrl: 0 for a Hopper lying still (score 2), 25 for one standing still
# (score 5), 75 for one hopping forward at 2 m/s (score 10; faster windows clip to 10), negative for one
# sliding back on the floor. Measured 25-step returns (results/hopper/window_len.json): random policy
# 5th..95th percentile -15..19, dense SAC's first 15K training steps -8..42.
SCORE_LOW, SCORE_HIGH = -10.0, 75.0

RewardMode = Literal["sparse", "dense"]
ENTRY_POINT = "experiments.hopper_env:SparseHopperEnv"


def score_range(window_len: int) -> tuple[float, float]:
    """The dense window-return range ``(low, high)`` a simulated scorer maps onto 1..10, for W-step windows."""
    return SCORE_LOW * window_len / WINDOW_LEN, SCORE_HIGH * window_len / WINDOW_LEN


class SparseHopperEnv(gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray]):
    """Hopper-v5 with the report's milestone reward, optionally a fixed horizon, and a render state.

    Observation and action spaces are Hopper-v5's: (11,) float64 observation (x excluded), (3,) torques in
    [-1, 1].

    Args:
        fixed_horizon: no early termination; episodes are always ``max_episode_steps`` long (see the module
            docstring for why this is the default).
        max_episode_steps: steps before ``truncated`` (the env counts them itself, so it also holds when the
            class is built directly rather than through ``gym.make``).
        milestone: metres of new forward progress per +1.
        reward: ``"sparse"`` (the milestones, default) or ``"dense"`` (Hopper's own reward, the baseline the
            studies compare against); the truth and the milestones are in ``info`` either way.
        **hopper_kwargs: passed on to gymnasium's ``HopperEnv`` (e.g. ``render_mode``, ``reset_noise_scale``).
    """

    def __init__(
        self,
        fixed_horizon: bool = True,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        milestone: float = MILESTONE,
        reward: RewardMode = "sparse",
        **hopper_kwargs: Any,
    ) -> None:
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if not milestone > 0:
            raise ValueError(f"milestone must be > 0 metres, got {milestone}")
        if reward not in ("sparse", "dense"):
            raise ValueError(f"reward must be 'sparse' or 'dense', got {reward!r}")
        if "terminate_when_unhealthy" in hopper_kwargs:
            raise TypeError("use fixed_horizon=True/False instead of terminate_when_unhealthy")
        # imported here so that registering the env does not import mujoco, which fixes its GL backend
        # (MUJOCO_GL) on first import
        from gymnasium.envs.mujoco.hopper_v5 import HopperEnv

        super().__init__(HopperEnv(terminate_when_unhealthy=not fixed_horizon, **hopper_kwargs))
        if self.env.unwrapped.spec is None:  # built directly: give it the id the page finds its renderer by
            kwargs = dict(
                fixed_horizon=fixed_horizon, max_episode_steps=max_episode_steps, milestone=milestone
            )
            self.env.unwrapped.spec = gym.envs.registration.EnvSpec(
                "SparseHopper-v0", ENTRY_POINT, kwargs={**kwargs, "reward": reward, **hopper_kwargs}
            )
        self.fixed_horizon = fixed_horizon
        self.max_episode_steps = max_episode_steps
        self.milestone = milestone
        self.reward_mode = reward
        self._steps = 0
        self._next_milestone = 0.0

    def _state(self) -> np.ndarray:
        data = self.env.unwrapped.data  # type: ignore[attr-defined]
        return np.concatenate([data.qpos, data.qvel]).astype(np.float64)  # a copy

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._steps = 0
        self._next_milestone = float(info["x_position"]) + self.milestone
        info = dict(info, dense_reward=0.0, milestones=0, render_state=self._state())
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, dense, terminated, _, info = self.env.step(action)
        self._steps += 1
        x = float(info["x_position"])
        passed = 0
        if x >= self._next_milestone:  # more than one per step would need 29 m/s, but count them anyway
            passed = 1 + math.floor((x - self._next_milestone) / self.milestone)
            self._next_milestone += passed * self.milestone
        truncated = not terminated and self._steps >= self.max_episode_steps
        info["dense_reward"] = float(dense)
        info["milestones"] = passed
        info["render_state"] = self._state()
        reward = float(dense) if self.reward_mode == "dense" else float(passed)
        return obs, reward, bool(terminated), truncated, info


def register_hopper() -> None:
    """Registers ``SparseHopper-v0`` (kwargs: ``fixed_horizon``, ``max_episode_steps``, ``milestone``, ...).

    ``gym.make("SparseHopper-v0", max_episode_steps=200)`` also works (gymnasium adds its ``TimeLimit``, which
    ends the episode first); for longer than 1000 steps build ``SparseHopperEnv(max_episode_steps=...)``.
    """
    if "SparseHopper-v0" not in gym.registry:
        gym.register(
            id="SparseHopper-v0",
            entry_point=ENTRY_POINT,
            max_episode_steps=MAX_EPISODE_STEPS,
        )
