"""Corners of SB3 a careful user hits: memory-optimised replay, VecNormalize, fresh and resumed runs, the
validation split, tiny buffers, custom on-policy loops, races between scorers and between trainers.

Every test here runs real episodes through a real SB3 algorithm and checks the result against what the env
itself returned.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import PointEnv, fitted_four_rooms_model, random_four_rooms_windows, sac_feedback
from gymnasium import spaces
from stable_baselines3 import A2C, DQN, PPO, SAC, TD3
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

from labeller.scorer import SimulatedScorer
from rp_callback import FeedbackConfig, RewardModel, RewardNetConfig, TrajectoryFeedbackCallback
from rp_callback.queue import FeedbackQueue
from rp_callback.trainer import fit_reward_model


class RewardPointEnv(PointEnv):
    """PointEnv whose env reward is nonzero (-|x| after the move), so reward normalisation shows."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, _, term, trunc, info = super().step(action)
        return obs, -abs(float(obs[0])), term, trunc, info


def _scored_ppo(db, env=None, n_steps=256, **kw):
    """PPO on four rooms (or ``env``) with a callback whose windows the discrete scorer labels in-process."""
    env = env if env is not None else make_vec_env("FourRooms-v0", n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=n_steps, batch_size=128, n_epochs=1, seed=0)
    kw.setdefault("scorer", SimulatedScorer("discrete", -10, 10))
    return model, TrajectoryFeedbackCallback(db=db, truth_key="progress", **kw)


def _point_model(form: str = "potential") -> RewardModel:
    """An untrained (random, prior included) model over PointEnv's spaces, marked trained so it pays."""
    env = PointEnv()
    model = RewardModel(env.observation_space, env.action_space, RewardNetConfig(form=form, ensemble_size=3))
    model.n_labels.fill_(1)
    return model


class OffPolicySteps(BaseCallback):
    """Per step, before anything is stored: the buffer slot, the pre-step obs SB3 stores, the action SB3
    stores, the env reward SB3 stores, the real next obs (terminal obs at an episode end) and the dones."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        loc, m = self.locals, self.model
        vn = m.get_vec_normalize_env()
        nxt = np.array(loc["new_obs"] if vn is None else vn.get_original_obs(), copy=True)
        for i, d in enumerate(loc["dones"]):
            if d:
                term = loc["infos"][i]["terminal_observation"]
                nxt[i] = term if vn is None else vn.unnormalize_obs(term)
        self.steps.append(
            {
                "pos": m.replay_buffer.pos,
                "obs": np.array(m._last_obs if vn is None else m._last_original_obs, copy=True),
                "actions": np.array(loc["buffer_actions"], copy=True),
                "reward": np.array(loc["rewards"] if vn is None else vn.get_original_reward(), copy=True),
                "next_obs": nxt,
                "dones": np.array(loc["dones"], copy=True),
            }
        )
        return True


def _expected_replay_rewards(model: Any, fb: TrajectoryFeedbackCallback, steps: list[dict[str, Any]]):
    """(rewards the buffer should hold, which of them end an episode), for the steps still stored."""
    rb = model.replay_buffer
    obs = np.concatenate([s["obs"] for s in steps])
    acts = np.concatenate([s["actions"] for s in steps])
    if isinstance(model.action_space, spaces.Box):
        acts = model.policy.unscale_action(acts)
    nxt = np.concatenate([s["next_obs"] for s in steps])
    r_hat = fb.reward_model.agent_reward(obs, acts, nxt, optimism=fb.config.optimism)
    expected = np.concatenate([s["reward"] for s in steps]) + fb.config.reward_scale * r_hat
    stored = np.concatenate([rb.rewards[s["pos"]] for s in steps])
    ends = np.concatenate([s["dones"] for s in steps])
    return stored, expected.astype(np.float32), ends


# --- 1. optimize_memory_usage: an episode's end is shaped against its real last state ------------------------
@pytest.mark.parametrize("algo", ["DQN", "SAC"])
def test_memory_optimised_replay_shapes_episode_ends_against_the_terminal_state_not_the_reset(algo):
    kw: dict[str, Any] = dict(
        buffer_size=5_000,
        learning_starts=100,
        optimize_memory_usage=True,
        replay_buffer_kwargs={"handle_timeout_termination": False},
        policy_kwargs={"net_arch": [16]},
        seed=0,
    )
    if algo == "DQN":  # many episode ends: time-outs every 12 steps
        env = make_vec_env("FourRooms-v0", n_envs=2, seed=0, env_kwargs={"max_steps": 12})
        model, rm = DQN("MlpPolicy", env, **kw), fitted_four_rooms_model()
    else:
        model, rm = SAC("MlpPolicy", make_vec_env(PointEnv, n_envs=2, seed=0), **kw), _point_model()
    fb = TrajectoryFeedbackCallback(db=None, reward_model=rm, reward_scale=1.0)
    rec = OffPolicySteps()
    model.learn(600, callback=CallbackList([fb, rec]))
    stored, expected, ends = _expected_replay_rewards(model, fb, rec.steps)
    assert ends.sum() >= 30
    np.testing.assert_allclose(stored[ends], expected[ends], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(stored, expected, rtol=1e-5, atol=1e-5)


# --- 2. VecNormalize: one space (raw) for the reward model, the env reward as SB3 stores it ------------------
def test_sac_under_vec_normalize_reshapes_raw_env_reward_plus_prediction_on_raw_observations(tmp_path):
    env = VecNormalize(make_vec_env(RewardPointEnv, n_envs=2, seed=0), gamma=0.99)
    model = SAC(
        "MlpPolicy", env, learning_starts=50, batch_size=32, policy_kwargs={"net_arch": [16, 16]}, seed=0
    )
    fb = sac_feedback(tmp_path / "q.sqlite", initial_fraction=0.3)
    rec = OffPolicySteps()
    model.learn(500, callback=CallbackList([fb, rec]))
    assert fb.figures["fits"] >= 2 and fb.figures["windows_queued"] > 0
    stored, expected, _ = _expected_replay_rewards(model, fb, rec.steps)
    np.testing.assert_allclose(stored, expected, rtol=1e-4, atol=1e-4)
    # the queued windows hold raw observations: PointEnv's second feature is exactly t / 20
    q = FeedbackQueue(tmp_path / "q.sqlite")
    for _, w in q.pending(limit=20) + [(0, s.window) for s in q.labels_since(0)][:20]:
        t = w.obs[w.mask][:, 1] * 20
        np.testing.assert_allclose(t, np.round(t), atol=1e-4)
        assert np.abs(w.obs[w.mask][:, 0]).max() <= 2.0 + 1e-6


@pytest.mark.parametrize("algo", ["PPO", "A2C"])
def test_on_policy_under_vec_normalize_adds_the_prediction_on_raw_observations_to_the_stored_reward(algo):
    env = VecNormalize(make_vec_env(lambda: RewardPointEnv(horizon=1000), n_envs=2, seed=0))
    if algo == "PPO":
        model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0)
    else:
        model = A2C("MlpPolicy", env, n_steps=32, seed=0)
    rm = _point_model()

    class Rec(BaseCallback):
        def _on_training_start(self) -> None:
            self.raw = [self.training_env.get_original_obs().copy()]
            self.rewards: list[np.ndarray] = []
            self.buffer_rewards = None

        def _on_step(self) -> bool:
            self.raw.append(self.training_env.get_original_obs().copy())
            self.rewards.append(self.locals["rewards"].copy())  # normalised: what PPO stores
            return True

        def _on_rollout_end(self) -> None:
            if self.buffer_rewards is None:
                self.buffer_rewards = self.model.rollout_buffer.rewards.copy()

    rec = Rec()
    fb = TrajectoryFeedbackCallback(db=None, reward_model=rm, reward_scale=0.5)
    model.learn(32, callback=CallbackList([fb, rec]))
    raw = np.stack(rec.raw[:33])  # no episode ends within the rollout (horizon 1000)
    obs, nxt = raw[:-1].reshape(-1, 2), raw[1:].reshape(-1, 2)
    r_hat = rm.agent_reward(obs, np.zeros((len(obs), 1), np.float32), nxt, optimism=fb.config.optimism)
    expected = np.stack(rec.rewards) + 0.5 * r_hat.reshape(32, 2)
    np.testing.assert_allclose(rec.buffer_rewards, expected, rtol=1e-4, atol=1e-5)


def test_frame_stacked_flat_observations_are_windows_of_the_stacked_vector(tmp_path):
    """VecFrameStack on a flat observation: the model and the windows take the stacked vector the agent sees."""
    model, fb = _scored_ppo(
        tmp_path / "q.sqlite",
        env=VecFrameStack(make_vec_env("FourRooms-v0", n_envs=2, seed=0), n_stack=3),
        label_budget=30,
        max_epochs=5,
    )
    model.learn(2048, callback=fb)
    assert fb.figures["fits"] >= 1 and fb.reward_model.observation_space.shape == (12,)
    for s in FeedbackQueue(tmp_path / "q.sqlite").labels_since(0):
        w = s.window
        assert w.obs.shape == (10, 12)
        steps = w.mask.sum()
        # each step's stack is the previous one shifted by one frame
        np.testing.assert_array_equal(w.next_obs[: steps - 1], w.obs[1:steps])


# --- 3. fresh runs start fresh; resumed runs must match --------------------------------------------------------
def _ppo_four_rooms(db, steps=1024, **kw):
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=256, batch_size=128, n_epochs=1, seed=0)
    fb = TrajectoryFeedbackCallback(db=db, scorer=None, label_budget=20, truth_key=None, **kw)
    model.learn(steps, callback=fb)
    return fb


def test_a_fresh_run_on_a_used_queue_refuses_instead_of_resuming_the_old_run(tmp_path):
    db = tmp_path / "feedback.sqlite"
    first = _ppo_four_rooms(db)
    assert first.figures["windows_queued"] > 0
    with pytest.raises(ValueError, match=r"resume=True.*run_name"):
        _ppo_four_rooms(db)
    other = _ppo_four_rooms(db, run_name="second", checkpoint_path=tmp_path / "second.pt")
    assert other.run_id != first.run_id and other.figures["windows_queued"] > 0  # a budget of its own
    resumed = _ppo_four_rooms(db, resume=True)
    assert resumed.run_id == first.run_id


def test_a_resumed_run_refuses_another_window_length_or_env(tmp_path):
    db = tmp_path / "feedback.sqlite"
    _ppo_four_rooms(db)
    with pytest.raises(ValueError, match="window_len"):
        _ppo_four_rooms(db, resume=True, window_len=5)
    env = make_vec_env(PointEnv, n_envs=2, seed=0)
    fb = TrajectoryFeedbackCallback(db=db, scorer=None, label_budget=20, truth_key=None, resume=True)
    with pytest.raises(ValueError, match="observation space"):
        SAC("MlpPolicy", env, seed=0).learn(10, callback=fb)


# --- 4. the validation split is the run's, not the fit's -------------------------------------------------------
def test_each_window_keeps_its_validation_split_for_the_whole_run(tmp_path, monkeypatch):
    import rp_callback.callback as cb

    seen: list[tuple[list[bytes], np.ndarray]] = []
    real = cb.fit_reward_model

    def spy(model, batch, targets, rng, held_out=None, labellers=None):
        assert held_out is not None, "the callback must pass the run's split"
        seen.append(([o.tobytes() for o in batch["obs"]], held_out.copy()))
        return real(model, batch, targets, rng, held_out, labellers)

    monkeypatch.setattr(cb, "fit_reward_model", spy)
    model, fb = _scored_ppo(
        tmp_path / "q.sqlite", label_budget=60, retrain_every=10, max_epochs=5, background_fit=False
    )
    model.learn(6144, callback=fb)
    assert len(seen) >= 3
    split: dict[bytes, bool] = {}
    for keys, held in seen:
        for key, h in zip(keys, held, strict=True):
            assert split.setdefault(key, bool(h)) == bool(h), "a window changed sides between fits"
    assert 0 < sum(split.values()) < len(split)


def test_restandardising_unbounded_inputs_keeps_the_warm_started_function(rng):
    """A refit's new input statistics are carried into the first layer and the prior: before any update,
    the members compute the same function of the raw observation."""
    env = PointEnv()
    model = RewardModel(env.observation_space, env.action_space, RewardNetConfig(ensemble_size=3, lr=0.0))
    probe = torch.as_tensor(rng.normal(0, 3, size=(50, 2)).astype(np.float32))

    def windows(shift: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
        obs = rng.normal(shift, 1 + shift, size=(20, 5, 2)).astype(np.float32)
        nxt = np.concatenate([obs[:, 1:], obs[:, -1:] + 0.1], axis=1)
        batch = {"obs": obs, "actions": rng.uniform(-1, 1, (20, 5, 1)).astype(np.float32), "next_obs": nxt}
        batch["mask"] = np.ones((20, 5), dtype=bool)
        return batch, rng.uniform(-1, 1, 20).astype(np.float32)

    fit_reward_model(model, *windows(0.0), np.random.default_rng(0))
    with torch.no_grad():
        before = model.f_of(probe).clone()
    center = model.feat.obs_center.clone()
    fit_reward_model(model, *windows(3.0), np.random.default_rng(1))  # lr 0: only the statistics move
    assert not torch.allclose(center, model.feat.obs_center)
    with torch.no_grad():
        torch.testing.assert_close(model.f_of(probe), before, rtol=1e-4, atol=1e-4)


# --- 5. smaller corners ------------------------------------------------------------------------------------------
class ReturnsAfterRolloutEndPPO(PPO):
    """A custom on-policy loop that computes its returns only after the rollout-end hook."""

    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps):
        hooked = rollout_buffer.compute_returns_and_advantage
        args: dict[str, Any] = {}
        rollout_buffer.compute_returns_and_advantage = lambda last_values, dones: args.update(
            last_values=last_values, dones=dones
        )
        try:
            ok = super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        finally:
            rollout_buffer.compute_returns_and_advantage = hooked
        hooked(**args)
        return ok


def test_a_custom_on_policy_loop_is_shaped_once_per_rollout():
    env = make_vec_env(lambda: RewardPointEnv(horizon=1000), n_envs=2, seed=0)
    model = ReturnsAfterRolloutEndPPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, seed=0)
    rm = _point_model()

    class Rec(BaseCallback):
        def _on_training_start(self) -> None:
            self.obs: list[np.ndarray] = []
            self.rewards: list[np.ndarray] = []
            self.nxt: list[np.ndarray] = []

        def _on_step(self) -> bool:
            self.obs.append(self.model._last_obs.copy())
            self.rewards.append(self.locals["rewards"].copy())
            self.nxt.append(self.locals["new_obs"].copy())
            return True

    rec = Rec()
    fb = TrajectoryFeedbackCallback(db=None, reward_model=rm, reward_scale=0.5)
    model.learn(32, callback=CallbackList([fb, rec]))
    obs, nxt = np.stack(rec.obs).reshape(-1, 2), np.stack(rec.nxt).reshape(-1, 2)
    r_hat = rm.agent_reward(obs, np.zeros((64, 1), np.float32), nxt, optimism=fb.config.optimism)
    expected = np.stack(rec.rewards) + 0.5 * r_hat.reshape(32, 2)
    np.testing.assert_allclose(model.rollout_buffer.rewards, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_a_replay_buffer_smaller_than_the_flush_interval_is_shaped_everywhere(algo):
    env = make_vec_env(PointEnv, n_envs=1, seed=0)
    model = algo("MlpPolicy", env, buffer_size=40, learning_starts=20, batch_size=8, seed=0)
    fb = TrajectoryFeedbackCallback(db=None, reward_model=_point_model(), reward_scale=1.0)
    rec = OffPolicySteps()
    model.learn(130, callback=CallbackList([fb, rec]))  # the slots a flush misses are not yet overwritten
    last = {s["pos"]: s for s in rec.steps}  # the step each slot holds now
    stored, expected, _ = _expected_replay_rewards(model, fb, list(last.values()))
    assert len(last) == 40
    np.testing.assert_allclose(stored, expected, rtol=1e-5, atol=1e-5)


def test_a_scorer_that_loses_a_race_for_a_window_labels_the_rest(tmp_path, monkeypatch):
    queue = FeedbackQueue(tmp_path / "q.sqlite")
    run = queue.ensure_run("r")
    ids = queue.enqueue(run, random_four_rooms_windows(5), [0.0] * 5)
    real = FeedbackQueue.pending

    def pending_then_someone_else_labels(self, *a, **kw):
        out = real(self, *a, **kw)
        FeedbackQueue(tmp_path / "q.sqlite").label(ids[2], 7, "alice")  # between the read and the write
        return out

    monkeypatch.setattr(FeedbackQueue, "pending", pending_then_someone_else_labels)
    scorer = SimulatedScorer("discrete", -10, 10)
    assert scorer.label_pending(queue, run) == 4
    monkeypatch.setattr(FeedbackQueue, "pending", real)
    labellers = {queue.label_of(i).labeller for i in ids}
    assert labellers == {"alice", scorer.name} and queue.label_of(ids[2]).score == 7


def test_a_frozen_reward_model_for_other_spaces_is_refused():
    fb = TrajectoryFeedbackCallback(db=None, reward_model=fitted_four_rooms_model(k=2))
    model = SAC("MlpPolicy", make_vec_env(PointEnv, n_envs=1, seed=0), seed=0)
    with pytest.raises(ValueError, match="observation space"):
        model.learn(10, callback=fb)


def test_transitions_stored_before_a_frozen_model_was_attached_are_shaped():
    env = make_vec_env(PointEnv, n_envs=2, seed=0)
    model = SAC("MlpPolicy", env, learning_starts=1000, seed=0)
    model.learn(100)  # plain SAC first: 100 transitions with the env's reward alone
    env_rewards = model.replay_buffer.rewards[:50].copy()
    fb = TrajectoryFeedbackCallback(db=None, reward_model=_point_model(), reward_scale=1.0)
    model.learn(20, callback=fb, reset_num_timesteps=False)
    rb = model.replay_buffer
    obs, nxt = rb.observations[:50].reshape(-1, 2), rb.next_observations[:50].reshape(-1, 2)
    acts = model.policy.unscale_action(rb.actions[:50]).reshape(-1, 1)
    r_hat = fb.reward_model.agent_reward(obs, acts, nxt, optimism=fb.config.optimism).reshape(50, 2)
    np.testing.assert_allclose(rb.rewards[:50], env_rewards + r_hat, rtol=1e-5, atol=1e-5)


class GoalEnv(gym.Env):
    """A minimal goal-conditioned env (Dict observations, ``compute_reward``) for HER."""

    def __init__(self) -> None:
        box = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_space = spaces.Dict({"observation": box, "achieved_goal": box, "desired_goal": box})
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        z = np.zeros(2, dtype=np.float32)
        return {"observation": z, "achieved_goal": z, "desired_goal": z}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        return self._obs(), 0.0, False, False, {}

    def compute_reward(self, achieved_goal, desired_goal, info):
        return -np.linalg.norm(achieved_goal - desired_goal, axis=-1)


def test_her_and_dict_observations_are_refused_without_advice_that_breaks_her(tmp_path):
    from stable_baselines3 import HerReplayBuffer

    model = SAC(
        "MultiInputPolicy",
        GoalEnv(),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 2},
        learning_starts=100,
        seed=0,
    )
    fb = TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", truth_key=None)
    with pytest.raises(ValueError, match="HER") as err:
        model.learn(10, callback=fb)
    assert "FlattenObservation" not in str(err.value)


def test_config_has_no_field_nothing_reads():
    assert "lease_seconds" not in FeedbackConfig.__dataclass_fields__  # the page's lease is webui's setting


# --- 6. two trainers, one run: the budget is the run's, in the queue ----------------------------------------------
TRAINER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    import experiments  # registers FourRooms-v0
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.env_util import make_vec_env
    from rp_callback import TrajectoryFeedbackCallback

    class Together(BaseCallback):
        # both trainers have opened the run before either asks for a window
        def _on_training_start(self):
            Path(sys.argv[1] + sys.argv[2] + ".ready").touch()
            other = Path(sys.argv[1] + str(1 - int(sys.argv[2])) + ".ready")
            deadline = time.time() + 120
            while not other.exists() and time.time() < deadline:
                time.sleep(0.05)
        def _on_step(self):
            return True

    env = make_vec_env("FourRooms-v0", n_envs=2, seed=int(sys.argv[2]))
    fb = TrajectoryFeedbackCallback(db=sys.argv[1], scorer=None, truth_key=None, label_budget=30,
                                    run_name="shared", resume=True, budget_horizon=0.2,
                                    checkpoint_path=sys.argv[1] + sys.argv[2] + ".pt",
                                    background_fit=False)  # no labels, no fits: no fit process to start
    PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, seed=0).learn(3072, callback=CallbackList([fb, Together()]))
    print("asked", fb.figures["windows_queued"])
    """
)


def test_two_trainers_on_one_run_ask_for_one_budget_between_them(tmp_path):
    db = str(tmp_path / "feedback.sqlite")
    procs = [
        subprocess.Popen([sys.executable, "-c", TRAINER, db, str(seed)], stdout=subprocess.PIPE, text=True)
        for seed in (0, 1)
    ]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    queue = FeedbackQueue(db)
    (run,) = queue.runs()
    counts = queue.counts(run.id)
    asked = sum(v for k, v in counts.items() if k != "labels")
    assert asked == 30, (counts, outs)


def test_subprocess_envs_carry_the_truth_and_render_states_into_the_windows(tmp_path):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    def make() -> gym.Env:  # runs in the child, which must register the env itself
        import experiments  # noqa: F401

        return gym.make("FourRooms-v0")

    env = make_vec_env(make, n_envs=2, seed=0, vec_env_cls=SubprocVecEnv)
    try:
        model = PPO("MlpPolicy", env, n_steps=256, batch_size=128, n_epochs=1, seed=0)
        fb = TrajectoryFeedbackCallback(
            db=tmp_path / "q.sqlite", scorer=SimulatedScorer("discrete", -10, 10), truth_key="progress",
            label_budget=20, max_epochs=5,
        )  # fmt: skip
        model.learn(1024, callback=fb)
    finally:
        env.close()
    scored = FeedbackQueue(tmp_path / "q.sqlite").labels_since(0)
    assert len(scored) >= 5 and fb.figures["fits"] >= 1
    for s in scored:
        assert s.window.truth is not None and s.window.render_states is not None
        cells = np.rint(s.window.next_obs[s.window.mask][:, :2] * 30)  # (row, col) / 30 in the obs
        np.testing.assert_array_equal(s.window.render_states[s.window.mask], cells)


class HalfwayScorer:
    """A scorer as the docs define one (a name and ``score``), nothing else: the truth's sign, as 3 or 8."""

    name = "halfway"

    def score(self, window):
        return 8.0 if window.true_return > 0 else 3.0


def test_a_scorer_with_only_name_and_score_labels_the_run(tmp_path):
    model, fb = _scored_ppo(tmp_path / "q.sqlite", scorer=HalfwayScorer(), label_budget=20, max_epochs=5)
    model.learn(1024, callback=fb)
    scored = FeedbackQueue(tmp_path / "q.sqlite").labels_since(0)
    assert len(scored) >= 5 and fb.figures["fits"] >= 1
    assert {s.labeller for s in scored} == {"halfway"} and {s.score for s in scored} <= {3.0, 8.0}


class StandStill(gym.Wrapper):
    """Four rooms with one action, up: the agent walks up to the wall, then every window is the same clip."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.action_space = spaces.Discrete(1)

    def step(self, action):
        return self.env.step(0)


def test_an_identical_window_is_never_asked_twice(tmp_path):
    model, fb = _scored_ppo(
        tmp_path / "q.sqlite",
        env=make_vec_env(lambda: StandStill(gym.make("FourRooms-v0")), n_envs=2, seed=0),
        label_budget=50,
        max_epochs=5,
    )
    model.learn(2048, callback=fb)
    queue = FeedbackQueue(tmp_path / "q.sqlite")
    digests = [s.window.digest() for s in queue.labels_since(0)] + [w.digest() for _, w in queue.pending()]
    assert len(digests) == len(set(digests)) and fb.figures["duplicates_dropped"] > 100
    assert 0 < fb.figures["windows_queued"] < 30  # a handful of distinct clips, not the budget


def test_the_truth_diagnostic_is_measured_on_a_sample_of_the_whole_run(tmp_path):
    model, fb = _scored_ppo(tmp_path / "q.sqlite", label_budget=40, max_epochs=5)
    model.learn(4096, callback=fb)
    assert "rp_truth_corr_all" in fb.figures and -1 <= fb.figures["rp_truth_corr_all"] <= 1
    assert fb._truth_seen == fb.figures["windows_seen"] > 300
    assert len(fb._reservoir) == min(500, fb._truth_seen)  # all of them, or a sample of 500


def test_with_people_scoring_the_trainer_waits_for_labels_and_uses_every_one(tmp_path):
    """A person (a thread scoring through its own queue connection, slowly) never falls behind: the trainer
    holds at a sync while too many asked windows are unanswered; once training ends the run offers no more
    windows, and every label given while it was live was fit."""
    import threading
    import time

    db = tmp_path / "q.sqlite"
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, seed=0)
    fb = TrajectoryFeedbackCallback(
        db=db, scorer=None, truth_key="progress", label_budget=24, label_lag=2, max_label_wait=20,
        retrain_every=5, max_epochs=5, budget_horizon=0.5,
    )  # fmt: skip
    assert fb.config.wait_for_labels is None  # on, since people score
    given: list[float] = []
    done = threading.Event()

    def person() -> None:
        queue, scorer = FeedbackQueue(db), SimulatedScorer("discrete", -10, 10)
        while not done.is_set():
            wid = queue.next_window("ann", lease_seconds=30)
            if wid is None:
                time.sleep(0.05)
                continue
            time.sleep(0.1)  # looking at the window
            queue.label(wid, scorer.score(queue.window(wid)), "ann")
            given.append(time.time())

    t = threading.Thread(target=person, daemon=True)
    t.start()
    model.learn(4096, callback=fb)
    time.sleep(0.5)  # the person would go on if windows were still offered
    done.set()
    t.join(5)
    queue = FeedbackQueue(db)
    finished = queue.runs()[0].finished_at
    assert finished is not None and queue.next_window("bob") is None
    assert fb.figures["label_wait_seconds"] > 0.5 and fb.figures["windows_queued"] == 24
    live = [g for g in given if g <= finished]
    assert len(fb.labels) == len(live) == len(given) == 24  # every label, and all of them fit
    assert fb.reward_model.n_labels == 24


def test_a_simulated_scorer_does_not_wait_and_a_later_learn_reopens_the_run(tmp_path):
    model, fb = _scored_ppo(tmp_path / "q.sqlite", n_steps=128, label_budget=10, max_epochs=3)
    model.learn(512, callback=fb)
    assert "label_wait_seconds" not in fb.figures
    queue = FeedbackQueue(tmp_path / "q.sqlite")
    assert queue.runs()[0].finished_at is not None

    class Look(BaseCallback):
        def _on_step(self) -> bool:
            self.live = queue.runs()[0].finished_at is None
            return True

    look = Look()
    model.learn(256, callback=CallbackList([fb, look]), reset_num_timesteps=False)
    assert look.live and queue.runs()[0].finished_at is not None  # live while it trains, finished again
