import numpy as np
import pytest
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env

from rp_callback import RewardModel, TrajectoryFeedbackCallback
from rp_callback.config import FeedbackConfig
from rp_callback.explore import NoveltyBonus, explore_weight, knn_distance


def test_knn_distance_is_the_kth_neighbour_after_scaling_each_dimension():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50, 3)) * np.array([1.0, 100.0, 0.01])  # one large, one tiny coordinate
    k = 3
    scaled = x / x.std(axis=0)
    d = np.linalg.norm(scaled[:, None] - scaled[None], axis=-1)
    expected = np.sort(d, axis=1)[:, k]  # column 0 is the row itself
    np.testing.assert_allclose(knn_distance(x, k), expected, rtol=1e-5, atol=1e-6)
    ref = rng.normal(size=(20, 3))
    dr = np.linalg.norm((x / ref.std(0))[:, None] - (ref / ref.std(0))[None], axis=-1)
    np.testing.assert_allclose(knn_distance(x, 2, ref), np.sort(dr, axis=1)[:, 1], rtol=1e-5, atol=1e-6)


def test_rare_states_pay_more_than_crowded_ones():
    crowd = np.zeros((100, 2), dtype=np.float32)
    crowd[:, 0] = np.arange(100) % 3  # three cells visited over and over
    lone = np.array([[10.0, 5.0]], dtype=np.float32)  # one cell visited once
    bonus = NoveltyBonus(1.0, 0.5, k=5)(np.concatenate([crowd, lone]), progress=0.0)
    assert bonus is not None and bonus[-1] > 10 * bonus[:-1].max()
    assert bonus.mean() == pytest.approx(1.0, rel=1e-5)  # about `scale` per step on average


def test_weight_falls_linearly_to_zero_at_the_horizon():
    assert explore_weight(2.0, 0.5, 0.0) == 2.0
    assert explore_weight(2.0, 0.5, 0.25) == pytest.approx(1.0)
    assert explore_weight(2.0, 0.5, 0.5) == 0.0 and explore_weight(2.0, 0.5, 0.9) == 0.0
    assert NoveltyBonus(1.0, 0.5)(np.random.rand(10, 2), progress=0.6) is None
    assert explore_weight(0.0, 0.5, 0.0) == 0.0


class _Rewards(BaseCallback):
    """The env's rewards of the first rollout, and the buffer's rewards once the rollout is shaped."""

    def __init__(self) -> None:
        super().__init__()
        self.env, self.next_obs, self.buffer = [], [], None

    def _on_step(self) -> bool:
        loc = self.locals
        nxt = loc["new_obs"].copy()
        for i, d in enumerate(loc["dones"]):
            if d:
                nxt[i] = loc["infos"][i]["terminal_observation"]
        self.env.append(loc["rewards"].copy())
        self.next_obs.append(nxt)
        return True

    def _on_rollout_end(self) -> None:
        if self.buffer is None:
            self.buffer = self.model.rollout_buffer.rewards.copy()


def test_ppo_rollout_holds_env_reward_plus_scaled_bonus_before_any_label():
    """With no trained model yet the learner sees r_env + reward_scale * bonus, the bonus computed over the
    whole rollout's next states (env by env), at the weight of the rollout's end."""
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0, env_kwargs={"max_steps": 1000})
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0)
    rm = RewardModel(model.observation_space, model.action_space)  # what a run starts with: nothing learned
    rec = _Rewards()
    fb = TrajectoryFeedbackCallback(
        db=None, reward_model=rm, explore=2.0, explore_horizon=0.5, reward_scale=0.5
    )
    model.learn(256, callback=CallbackList([fb, rec]))
    nxt = np.stack(rec.next_obs[:32])  # (n_steps, n_envs, 4)
    bonus = NoveltyBonus(2.0, 0.5)(nxt.swapaxes(0, 1).reshape(-1, 4), progress=64 / 256)
    expected = np.stack(rec.env[:32]) + 0.5 * bonus.reshape(2, 32).T
    np.testing.assert_allclose(rec.buffer, expected, rtol=1e-5, atol=1e-6)
    assert rec.buffer.std() > 0


def test_explore_is_off_by_default_and_bad_values_are_refused(tmp_path):
    assert FeedbackConfig().explore == 0.0
    for bad in ({"explore": -1.0}, {"explore_horizon": 0.0}, {"explore_k": 0}):
        with pytest.raises(ValueError, match="explore"):
            FeedbackConfig(**bad)
    sac = SAC("MlpPolicy", "Pendulum-v1", learning_starts=10, buffer_size=100, seed=0)
    fb = TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", explore=1.0)
    with pytest.raises(ValueError, match="on-policy"):
        sac.learn(20, callback=fb)
