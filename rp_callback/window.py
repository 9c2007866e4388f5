"""Windows of consecutive steps, and the per-sub-env buffer that cuts them out of a vectorised rollout."""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Window:
    """Up to ``W`` consecutive steps of one sub-env, inside one episode, padded to ``W`` with a mask.

    Attributes:
        obs: (W, *obs_shape) the observation each step started from: float32, or uint8 for image
            observations (``image_observations``), in the layout the agent sees them (channel first after
            ``VecTransposeImage``, stacked frames on the channel axis after ``VecFrameStack``).
        actions: (W, *act_shape) the action taken (int64 for discrete spaces, float32 for boxes).
        next_obs: (W, *obs_shape) the observation each step led to (the real last one at an episode's end,
            not the reset observation), of ``obs``' dtype.
        mask: (W,) bool, True for real steps; padded steps are zeros and never count.
        render_states: (W, k) per-step render state, or None where the env gives none.
        truth: (W,) float64 per-step ground truth, or None where unknown.
        env_index: which sub-env the window came from.
        start_step: the callback's global transition counter at the window's first step.
        episode_end: True when the window's last step ended its episode.
        terminated: True when that end was the env's own (``terminated``), not a time limit's truncation
            (``info["TimeLimit.truncated"]``): where the agent reached a goal, or failed.
        context_states: (c, k) render states of the c steps just before the window in its episode (at most
            the buffer's ``context``), or None.
        episode_step: the window's first step within its episode (0: the episode's first step), counted from
            when the buffer began recording; None where unknown.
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
    terminated: bool = False
    context_states: np.ndarray | None = None
    episode_step: int | None = None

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

    def digest(self) -> str:
        """A hash of the window's real steps (obs, actions, next obs): equal for identical windows."""
        return self._digest

    @functools.cached_property
    def _digest(self) -> str:  # computed once: the gate, the callback and the queue each ask for it
        m = self.mask.astype(bool)
        h = hashlib.blake2b(digest_size=16)
        for part in (self.obs[m], self.actions[m], self.next_obs[m]):
            h.update(np.ascontiguousarray(part).tobytes())
        return h.hexdigest()

    def is_finite(self) -> bool:
        """True when no real step holds NaN or inf."""
        parts = [self.obs[self.mask], self.next_obs[self.mask]]
        if np.issubdtype(self.actions.dtype, np.floating):
            parts.append(self.actions[self.mask])
        if self.truth is not None:
            parts.append(self.truth[self.mask])
        return all(bool(np.isfinite(p).all()) for p in parts)


def image_observations(obs: np.ndarray, batch_dims: int) -> bool:
    """Whether ``obs`` (``batch_dims`` leading axes, then one observation) holds uint8 images, which windows
    keep as uint8: an observation of two axes or more (H, W or C, H, W), of dtype uint8."""
    return obs.dtype == np.uint8 and obs.ndim - batch_dims >= 2


def stack_windows(windows: Sequence[Window]) -> dict[str, np.ndarray]:
    """Stacks windows of one length W into batch arrays: obs (B, W, ...), actions, next_obs, mask (B, W)."""
    return {
        "obs": np.stack([w.obs for w in windows]),
        "actions": np.stack([w.actions for w in windows]),
        "next_obs": np.stack([w.next_obs for w in windows]),
        "mask": np.stack([w.mask for w in windows]),
    }


def _truth_arrays(truth: Sequence[Sequence[Any]], shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """(rows, n_envs) float64 truth (NaN where unknown) and whether each step has one."""
    if not any(t is None for row in truth for t in row):  # every step has one: a single conversion
        try:
            arr = np.array(truth, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.shape == shape:
            return {"truth": arr, "has_truth": np.ones(shape, dtype=bool)}
    return {
        "truth": np.array([[np.nan if t is None else float(t) for t in row] for row in truth]),
        "has_truth": np.array([[t is not None for t in row] for row in truth], dtype=bool),
    }


def real_next_obs(new_obs: np.ndarray, dones: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
    """The observation each sub-env's step led to, as a copy.

    That is ``terminal_observation`` where the episode ended (a VecEnv returns the reset observation there),
    else ``new_obs``.
    """
    out = np.array(new_obs, copy=True)
    for i in np.asarray(dones).reshape(-1).nonzero()[0].tolist():  # flatnonzero's work, in a third the time
        if "terminal_observation" in infos[i]:
            out[i] = infos[i]["terminal_observation"]
    return out


def terminated_flags(dones: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
    """(n_envs,) bool: the sub-envs whose episode ended at this step by termination, a time limit's
    truncation (``info["TimeLimit.truncated"]``, which SB3's VecEnvs set) not counted."""
    ended = np.array(dones, dtype=bool).reshape(-1)
    for i in ended.nonzero()[0].tolist():  # only the envs that are done: most steps have none
        ended[i] = not infos[i].get("TimeLimit.truncated", False)
    return ended


class WindowBuffer:
    """Cuts the windows out of a vectorised rollout: per sub-env, a window ends when it is full or when its
    episode ends.

    Windows never cross an episode boundary: on ``dones[i]`` the sub-env's window is closed with the real last
    observation (``infos[i]["terminal_observation"]``) as its final ``next_obs``.

    ``record`` keeps a step (a few list appends, so it costs almost nothing inside a training loop) and
    ``windows`` cuts every window completed so far in one vectorised pass; ``add`` does both, one step at a
    time. Steps of windows still open are carried to the next cut.

    Args:
        n_envs: number of sub-envs.
        window_len: steps per full window (W).
        short_windows: "mask" keeps a tail shorter than W (padded, masked); "drop" discards it.
        min_len: tails shorter than this are always discarded.
        context: render states of up to this many steps before each window (same episode) go with it.
    """

    def __init__(
        self, n_envs: int, window_len: int, short_windows: str = "mask", min_len: int = 1, context: int = 0
    ) -> None:
        if window_len < 1:
            raise ValueError(f"window_len must be >= 1, got {window_len}")
        self.n_envs = n_envs
        self.window_len = window_len
        self.short_windows = short_windows
        self.min_len = min(min_len, window_len)
        self.context = max(0, context)
        self._steps: list[
            tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[Any], list[Any]]
        ] = []
        self._carry: dict[str, np.ndarray] | None = (
            None  # the open windows' steps, as arrays (rows, n_envs, ...)
        )
        self._base = 0  # vectorised-step index of the first carried (or recorded) row
        self._open = np.zeros(n_envs, dtype=np.int64)  # row where each sub-env's open window starts
        self._ep_base = np.zeros(n_envs, dtype=np.int64)  # episode step of each sub-env's first carried row

    def record(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        dones: np.ndarray,
        infos: Sequence[dict[str, Any]],
        truth_key: str | None = None,
        render_states: np.ndarray | None = None,
        terminated: np.ndarray | None = None,
    ) -> None:
        """Keeps one vectorised step; ``next_obs`` is the real one (``real_next_obs``), not the reset obs.

        ``render_states`` (n_envs, ...): a render state per sub-env for the steps whose info has none (what
        ``rp_callback.capture.RenderCapture`` recorded); ``info["render_state"]`` wins where present.
        ``terminated`` (n_envs,): ``terminated_flags(dones, infos)`` where the caller has it already.
        """
        truth = [info.get(truth_key) for info in infos] if truth_key is not None else [None] * self.n_envs
        states = [info.get("render_state") for info in infos]
        if render_states is not None:
            states = [s if s is not None else render_states[i] for i, s in enumerate(states)]
        self._steps.append(
            (
                np.array(obs),
                np.array(actions),
                np.asarray(next_obs),
                np.array(dones, dtype=bool),
                terminated_flags(dones, infos) if terminated is None else np.array(terminated, dtype=bool),
                truth,
                states,
            )
        )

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
        self.record(obs, actions, real_next_obs(new_obs, dones, infos), dones, infos, truth_key)
        return self.windows()

    def windows(self) -> list[Window]:
        """Every window completed since the last call, in the order their last steps happened."""
        return self.cut()[0]

    def cut(self) -> tuple[list[Window], np.ndarray]:
        """``windows()``, and for each whether its real steps are free of NaN/inf (``Window.is_finite``)."""
        if not self._steps:
            return [], np.zeros(0, dtype=bool)
        arrays = self._stack_recorded()
        if self._carry is not None:
            carry = self._carry
            for have, lack in ((arrays, carry), (carry, arrays)):  # render states in one part only: zeros
                if "render_states" in have and "render_states" not in lack:
                    x = have["render_states"]
                    lack["render_states"] = np.zeros((len(lack["dones"]), *x.shape[1:]), dtype=x.dtype)
            arrays = {k: np.concatenate([carry[k], v]) for k, v in arrays.items()}
        n_rows, w = len(arrays["dones"]), self.window_len
        rows = np.arange(n_rows)
        ends, lengths, envs = [], [], []
        for e in range(self.n_envs):
            done = arrays["dones"][:, e]
            first = int(self._open[e])
            starts = np.zeros(n_rows, dtype=bool)  # rows where a window may start: the open one, after a done
            starts[first:] = True
            starts[first + 1 :] = done[first:-1]
            segment = np.maximum.accumulate(np.where(starts, rows, -1))
            k = rows - segment  # steps since the segment began
            end = (rows >= first) & (((k + 1) % w == 0) | done)
            t_end = np.flatnonzero(end)
            ends.append(t_end)
            lengths.append(k[t_end] % w + 1)
            envs.append(np.full(len(t_end), e))
            last = n_rows - 1
            self._open[e] = n_rows if end[last] or first > last else last - k[last] % w
        t_end, n, env = np.concatenate(ends), np.concatenate(lengths), np.concatenate(envs)
        order = np.lexsort((env, t_end))
        t_end, n, env = t_end[order], n[order], env[order]
        ep_step = self._episode_steps(arrays["dones"])
        out = self._cut(arrays, t_end, n, env, ep_step)
        keep_from = max(
            0, int(self._open.min()) - self.context
        )  # and the rows a later window's context needs
        if keep_from < n_rows:
            self._ep_base = ep_step[keep_from]
        else:
            self._ep_base = np.where(arrays["dones"][-1], 0, ep_step[-1] + 1)
        self._carry = {k: v[keep_from:] for k, v in arrays.items()}
        self._open -= keep_from
        self._base += keep_from
        return out

    def _episode_steps(self, dones: np.ndarray) -> np.ndarray:
        """(rows, n_envs) each row's step within its sub-env's episode."""
        rows = np.arange(len(dones))[:, None]
        starts = np.zeros(dones.shape, dtype=bool)
        starts[1:] = dones[:-1]
        first = np.maximum.accumulate(np.where(starts, rows, 0), axis=0)  # the row its episode began at
        return rows - first + np.where(first == 0, self._ep_base[None, :], 0)

    def _stack_recorded(self) -> dict[str, np.ndarray]:
        # np.array stacks a list of same-shape arrays as np.stack does (values, dtype; ragged ones raise), in
        # less than half the time: np.stack adds an axis to each array in Python first.
        obs, actions, nxt, dones, terminated, truth, states = zip(*self._steps, strict=True)
        self._steps = []
        act = np.array(actions)
        act = act.astype(np.int64) if np.issubdtype(act.dtype, np.integer) else act.astype(np.float32)
        shape = (len(truth), self.n_envs)
        o, n = np.array(obs), np.array(nxt)
        if not image_observations(o, 2):  # images stay uint8 (a quarter of the bytes); the rest float32
            o, n = o.astype(np.float32, copy=False), n.astype(np.float32, copy=False)
        out = {
            "obs": o,
            "actions": act,
            "next_obs": n,
            "dones": np.array(dones),
            "terminated": np.array(terminated),
            **_truth_arrays(truth, shape),
        }
        if not any(x is None for row in states for x in row):  # every step has one: a single conversion
            rs = np.array(states)
            if rs.shape[:2] == shape:
                out["render_states"], out["has_state"] = rs, np.ones(shape, dtype=bool)
                return out
        out["has_state"] = np.array([[s is not None for s in row] for row in states], dtype=bool)
        present = [s for row in states for s in row if s is not None]
        if present:
            zero = np.zeros_like(np.asarray(present[0]))
            out["render_states"] = np.array([[zero if s is None else s for s in row] for row in states])
        return out

    def _cut(
        self, a: dict[str, np.ndarray], t_end: np.ndarray, n: np.ndarray, env: np.ndarray, ep_step: np.ndarray
    ) -> tuple[list[Window], np.ndarray]:
        w = self.window_len
        keep = (n >= self.min_len) & ((n == w) | (self.short_windows != "drop"))
        t_end, n, env = t_end[keep], n[keep], env[keep]
        if not len(t_end):
            return [], np.zeros(0, dtype=bool)
        t_start = t_end - n + 1
        mask = np.arange(w)[None, :] < n[:, None]
        t_idx = np.minimum(t_start[:, None] + np.arange(w)[None, :], len(a["dones"]) - 1)
        e_idx = env[:, None]

        def take(key: str) -> np.ndarray:
            x = a[key][t_idx, e_idx]
            x[~mask] = 0
            return x

        obs, act, nxt = take("obs"), take("actions"), take("next_obs")
        truth = take("truth")
        has_truth = (a["has_truth"][t_idx, e_idx] | ~mask).all(1)
        states = take("render_states") if "render_states" in a else None
        has_state = (a["has_state"][t_idx, e_idx] | ~mask).all(1)
        flat = (len(n), w, -1)
        bad = np.zeros((len(n), w), dtype=bool)
        if np.issubdtype(obs.dtype, np.floating):  # uint8 images hold no NaN/inf: not scanned
            bad |= ~np.isfinite(obs.reshape(flat)).all(2) | ~np.isfinite(nxt.reshape(flat)).all(2)
        if np.issubdtype(act.dtype, np.floating):
            bad |= ~np.isfinite(act.reshape(flat)).all(2)
        finite = ~(bad & mask).any(1) & ~(has_truth & (~np.isfinite(truth) & mask).any(1))
        episode_end, terminated = a["dones"][t_end, env], a["terminated"][t_end, env]
        first_step = ep_step[t_start, env]
        context = self._context(a, t_start, env, np.minimum(first_step, t_start))
        windows = [
            Window(
                obs=obs[j],
                actions=act[j],
                next_obs=nxt[j],
                mask=mask[j],
                render_states=states[j] if states is not None and has_state[j] else None,
                truth=truth[j] if has_truth[j] else None,
                env_index=int(env[j]),
                start_step=int((self._base + t_start[j]) * self.n_envs),
                episode_end=bool(episode_end[j]),
                terminated=bool(terminated[j]),
                context_states=context[j],
                episode_step=int(first_step[j]),
            )
            for j in range(len(n))
        ]
        return windows, finite

    def _context(
        self, a: dict[str, np.ndarray], t_start: np.ndarray, env: np.ndarray, available: np.ndarray
    ) -> list[np.ndarray | None]:
        """Per window, the render states of the (up to ``context``) steps before it in its episode, or None."""
        c = self.context
        if not c or "render_states" not in a:
            return [None] * len(t_start)
        rows = np.maximum(t_start[:, None] - c + np.arange(c)[None, :], 0)
        states, has = a["render_states"][rows, env[:, None]], a["has_state"][rows, env[:, None]]
        out: list[np.ndarray | None] = []
        for j, m in enumerate(np.minimum(available, c).tolist()):
            out.append(states[j, c - m :] if m and has[j, c - m :].all() else None)
        return out
