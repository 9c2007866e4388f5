"""Agent checkpoints and resume for any SB3 algorithm (here SAC): atomic, and a resumed run keeps its
labels, reward model, replay buffer and the env's own rewards."""

import json

import numpy as np
import pytest
from conftest import PointEnv, sac_feedback
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

import rp_callback.checkpoint as ckpt
from rp_callback.checkpoint import AgentCheckpoint, latest_checkpoint, load_agent, save_agent
from rp_callback.queue import FeedbackQueue


class PaidPointEnv(PointEnv):
    """PointEnv whose env reward is -|x'|, so the env's own reward can be recomputed from a transition."""

    def step(self, action):
        obs, _, term, trunc, info = super().step(action)
        return obs, -abs(float(obs[0])), term, trunc, info


def _sac(env):
    return SAC("MlpPolicy", env, learning_starts=50, batch_size=32, policy_kwargs={"net_arch": [16]}, seed=0)


def test_a_resumed_sac_run_keeps_labels_model_replay_buffer_and_env_rewards(tmp_path):
    env = make_vec_env(PaidPointEnv, n_envs=2, seed=0)
    model = _sac(env)
    fb = sac_feedback(tmp_path / "feedback.sqlite")
    model.learn(600, callback=[fb, AgentCheckpoint(tmp_path, every=200, feedback=fb)])
    labels_before = len(fb.labels)
    assert labels_before > 0 and latest_checkpoint(tmp_path).name == "agent-600"

    # A fresh process would do exactly this: load the agent, resume the callback from the run directory.
    resumed = load_agent(SAC, tmp_path, make_vec_env(PaidPointEnv, n_envs=2, seed=1))
    assert resumed.num_timesteps == 600 and resumed.replay_buffer.pos == model.replay_buffer.pos
    fb2 = sac_feedback(tmp_path / "feedback.sqlite", resume=True)
    assert fb2.reward_model is not None and fb2.reward_model.trained
    ckpt_cb = AgentCheckpoint(tmp_path, every=200, feedback=fb2)
    resumed.learn(300, callback=[fb2, ckpt_cb], reset_num_timesteps=False)

    queue = FeedbackQueue(tmp_path / "feedback.sqlite", create=False)
    assert len(fb2.labels) == queue.counts()["labels"] >= labels_before  # every stored label was read back
    assert sum(v for k, v in queue.counts().items() if k != "labels") <= 40  # the budget was not spent twice
    rb, n = resumed.replay_buffer, resumed.replay_buffer.pos
    # The env's own rewards survived the restart (a fresh copy of the shaped buffer would not match).
    np.testing.assert_allclose(fb2.env_rewards[:n], -np.abs(rb.next_observations[:n, :, 0]), atol=1e-6)
    obs, nxt = rb.observations[:n].reshape(-1, 2), rb.next_observations[:n].reshape(-1, 2)
    acts = resumed.policy.unscale_action(rb.actions[:n]).reshape(-1, 1)
    r_hat = fb2.reward_model.agent_reward(obs, acts, nxt, optimism=fb2.config.optimism)
    np.testing.assert_allclose(rb.rewards[:n], fb2.env_rewards[:n] + 0.3 * r_hat.reshape(n, 2), atol=1e-4)
    assert latest_checkpoint(tmp_path).name == "agent-900"
    assert [p.name for p in tmp_path.glob("agent-*")] == ["agent-900"]  # older checkpoints were removed


def test_a_crash_while_saving_leaves_the_previous_checkpoint_whole(tmp_path, monkeypatch):
    env = make_vec_env(PaidPointEnv, n_envs=1, seed=0)
    model = _sac(env)
    model.learn(100)
    save_agent(model, tmp_path)
    model.learn(100, reset_num_timesteps=False)

    def crash(name):
        raise KeyboardInterrupt(name)  # stands in for SIGKILL between the write and the rename

    monkeypatch.setattr(ckpt, "crash_point", crash)
    with pytest.raises(KeyboardInterrupt):
        save_agent(model, tmp_path)
    assert latest_checkpoint(tmp_path).name == "agent-100"
    assert load_agent(SAC, tmp_path, env).num_timesteps == 100


def test_a_pointer_to_a_missing_checkpoint_is_a_clear_error(tmp_path):
    (tmp_path / "agent.json").write_text(json.dumps({"checkpoint": "agent-5"}))
    with pytest.raises(FileNotFoundError, match="agent-5"):
        latest_checkpoint(tmp_path)
    assert load_agent(SAC, tmp_path / "empty", None) is None  # no checkpoint yet: start fresh
