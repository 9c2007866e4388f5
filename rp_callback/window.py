"""Windows of consecutive steps, and the per-sub-env buffer that cuts them out of a vectorised rollout."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Window:
    """Up to ``W`` consecutive steps of one sub-env, inside one episode, padded to ``W`` with a mask.

    Attributes:
        obs: (W, *obs_shape) float32, the observation each step started from.
        actions: (W, *act_shape) the action taken (int64 for discrete spaces, float32 for boxes).
        next_obs: (W, *obs_shape) float32, the observation each step led to (the real last one at an
            episode's end, not the reset observation).
        mask: (W,) bool, True for real steps; padded steps are zeros and never count.
        render_states: (W, k) per-step render state, or None where the env gives none.
        truth: (W,) float64 per-step ground truth, or None where unknown.
        env_index: which sub-env the window came from.
        start_step: the callback's global transition counter at the window's first step.
        episode_end: True when the window's last step ended its episode.
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    mask: np.ndarray
    render_states: np.ndarray | None = None
    truth: np.ndarray | None = None
    env_index: int = 0
    start_step: int = 0
    episode_end: bool = False

    @property
    def length(self) -> int:
        """Number of real steps."""
        return int(self.mask.sum())

    @property
    def true_return(self) -> float | None:
        """Sum of the per-step truth over the real steps, or None where unknown."""
        if self.truth is None:
            return None
        return float(self.truth[self.mask].sum())

    def is_finite(self) -> bool:
        """True when no real step holds NaN or inf."""
        parts = [self.obs[self.mask], self.next_obs[self.mask]]
        if np.issubdtype(self.actions.dtype, np.floating):
            parts.append(self.actions[self.mask])
        if self.truth is not None:
            parts.append(self.truth[self.mask])
        return all(bool(np.isfinite(p).all()) for p in parts)


def stack_windows(windows: Sequence[Window]) -> dict[str, np.ndarray]:
    """Stacks windows of one length W into batch arrays: obs (B, W, ...), actions, next_obs, mask (B, W)."""
    return {
        "obs": np.stack([w.obs for w in windows]),
        "actions": np.stack([w.actions for w in windows]),
        "next_obs": np.stack([w.next_obs for w in windows]),
        "mask": np.stack([w.mask for w in windows]),
    }


class WindowBuffer:
    """One ring per sub-env; emits a window when it is full or when its episode ends.

    Windows never cross an episode boundary: on ``dones[i]`` the sub-env's ring is flushed with the real last
    observation (``infos[i]["terminal_observation"]``) as the final ``next_obs``.

    Args:
        n_envs: number of sub-envs.
        window_len: steps per full window (W).
        short_windows: "mask" keeps a tail shorter than W (padded, masked); "drop" discards it.
        min_len: tails shorter than this are always discarded.
    """

    def __init__(self, n_envs: int, window_len: int, short_windows: str = "mask", min_len: int = 1) -> None:
        if window_len < 1:
            raise ValueError(f"window_len must be >= 1, got {window_len}")
        self.n_envs = n_envs
        self.window_len = window_len
        self.short_windows = short_windows
        self.min_len = min(min_len, window_len)
        self._steps: list[list[tuple[Any, ...]]] = [[] for _ in range(n_envs)]
        self._start: list[int] = [0] * n_envs
        self.n_steps = 0

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        new_obs: np.ndarray,
        dones: np.ndarray,
        infos: Sequence[dict[str, Any]],
        truth_key: str | None = None,
    ) -> list[Window]:
        """Records one vectorised step and returns the windows it completed (maybe none).

        Args:
            obs: (n_envs, *obs_shape) observations the step started from.
            actions: (n_envs, *act_shape) actions taken.
            new_obs: (n_envs, *obs_shape) what ``VecEnv.step`` returned (reset obs where done).
            dones: (n_envs,) episode ended at this step.
            infos: per-sub-env info dicts (``terminal_observation``, ``render_state``, the truth).
            truth_key: info key holding the per-step truth, or None.
        """
        out: list[Window] = []
        for i in range(self.n_envs):
            info = infos[i]
            done = bool(dones[i])
            nxt = info["terminal_observation"] if done and "terminal_observation" in info else new_obs[i]
            truth = float(info[truth_key]) if truth_key is not None and truth_key in info else None
            ring = self._steps[i]
            if not ring:
                self._start[i] = self.n_steps
            ring.append((obs[i], actions[i], nxt, info.get("render_state"), truth))
            if len(ring) >= self.window_len or done:
                window = self._emit(i, episode_end=done)
                if window is not None:
                    out.append(window)
        self.n_steps += self.n_envs
        return out

    def _emit(self, i: int, episode_end: bool) -> Window | None:
        ring = self._steps[i]
        self._steps[i] = []
        n = len(ring)
        if n < self.min_len or (n < self.window_len and self.short_windows == "drop"):
            return None
        obs, actions, nxt, states, truths = zip(*ring, strict=True)
        mask = np.zeros(self.window_len, dtype=bool)
        mask[:n] = True
        render_states = None if any(s is None for s in states) else _pad(np.asarray(states), self.window_len)
        truth = (
            None
            if any(t is None for t in truths)
            else _pad(np.asarray(truths, dtype=np.float64), self.window_len)
        )
        act = np.asarray(actions)
        act = act.astype(np.int64) if np.issubdtype(act.dtype, np.integer) else act.astype(np.float32)
        return Window(
            obs=_pad(np.asarray(obs, dtype=np.float32), self.window_len),
            actions=_pad(act, self.window_len),
            next_obs=_pad(np.asarray(nxt, dtype=np.float32), self.window_len),
            mask=mask,
            render_states=render_states,
            truth=truth,
            env_index=i,
            start_step=self._start[i],
            episode_end=episode_end,
        )


def _pad(x: np.ndarray, length: int) -> np.ndarray:
    if len(x) == length:
        return x
    pad = np.zeros((length - len(x), *x.shape[1:]), dtype=x.dtype)
    return np.concatenate([x, pad])
