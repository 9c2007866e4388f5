"""Recomputing an off-policy replay buffer's rewards after the reward model changed."""

from __future__ import annotations

import time

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from rp_callback.config import FeedbackConfig
from rp_callback.reward_net import RewardModel

# Observations a replay relabelling hands the model at once, in bytes (64 MB: a flat buffer's whole in one go).
CHUNK_BYTES = 1 << 26


def shape_replay_buffer(
    model: OffPolicyAlgorithm,
    env_rewards: np.ndarray,
    reward_model: RewardModel,
    config: FeedbackConfig,
    positions: np.ndarray | None = None,
    terminal_next: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> float:
    """Sets stored rewards to ``env_reward + reward_scale * r_hat(s, a, s')``; returns milliseconds taken.

    Args:
        model: the off-policy algorithm whose ``replay_buffer`` is rewritten in place.
        env_rewards: (buffer_size, n_envs) the env's own rewards, aligned with the buffer's positions.
        reward_model: the current model.
        config: ``reward_scale``, ``normalize_reward`` and ``optimism`` as used for new transitions.
        positions: buffer positions to rewrite; None: every stored transition (after a model update).
        terminal_next: ``optimize_memory_usage`` buffers: for each position where an episode ended, (dones
            (n_envs,) bool, next obs (n_envs, *obs_shape)). Such a buffer keeps a slot's next observation
            only as the next slot's observation, which the reset observation overwrites at an episode's end.
    """
    t0 = time.perf_counter()
    rb = model.replay_buffer
    assert rb is not None
    where: np.ndarray | slice
    if positions is None:  # every stored row: a slice reads the buffer's arrays without copying them
        n = rb.buffer_size if rb.full else rb.pos
        where = slice(0, n)
    else:
        n, where = len(positions), positions
    if n == 0:
        return 0.0
    obs = rb.observations[where]
    if rb.optimize_memory_usage:
        rows = np.arange(n) if positions is None else positions
        next_obs = rb.observations[(rows + 1) % rb.buffer_size]  # a copy: patched below
        if terminal_next:
            ends = np.fromiter(terminal_next, dtype=np.int64, count=len(terminal_next))
            for i in np.flatnonzero(np.isin(rows, ends)).tolist():
                done, real = terminal_next[int(rows[i])]
                next_obs[i][done] = real[done]
    else:
        next_obs = rb.next_observations[where]
    actions = rb.actions[where]
    if isinstance(model.action_space, spaces.Box):
        actions = model.policy.unscale_action(actions)  # the buffer holds actions scaled to [-1, 1]
    flat = n * rb.n_envs
    # Env-major order, so each env's transitions are consecutive and the model can reuse next_obs[i] = obs[i+1].
    obs, next_obs, actions = (x.swapaxes(0, 1).reshape(flat, -1) for x in (obs, next_obs, actions))
    # The model evaluates in cache-sized chunks itself (reward_net.EVAL_CHUNK); a buffer of images is also
    # cut into pieces of about CHUNK_BYTES of observations, so its scaled float copies stay small.
    step = max(1024, CHUNK_BYTES // max(1, obs[:1].nbytes)) if flat else 1
    r_hat = np.concatenate(
        [
            reward_model.agent_reward(
                obs[i : i + step],
                actions[i : i + step],
                next_obs[i : i + step],
                normalize=config.normalize_reward,
                optimism=config.optimism,
            )
            for i in range(0, flat, step)
        ]
        or [np.zeros(0, dtype=np.float32)]
    )
    r_hat[~np.isfinite(r_hat)] = 0.0
    by_position = r_hat.reshape(rb.n_envs, n).T
    rb.rewards[where] = env_rewards[where] + config.reward_scale * by_position
    return (time.perf_counter() - t0) * 1000.0
