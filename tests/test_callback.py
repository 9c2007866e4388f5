import copy
import os

import numpy as np
import pytest
import torch
from conftest import (
    ImageEnv,
    NoTruthEnv,
    PointEnv,
    fitted_four_rooms_model,
    random_four_rooms_windows,
    sac_feedback,
)
from stable_baselines3 import DQN, PPO, SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env

from experiments.envs import FourRoomsEnv
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig, TrajectoryFeedbackCallback
from rp_callback.config import FeedbackConfig, score_to_target
from rp_callback.queue import FeedbackQueue
from rp_callback.replay import shape_replay_buffer
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.uncertainty import UncertaintyGate


class Recorder(BaseCallback):
    """Copies what the env returned at each step, before the feedback callback touches the reward."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[dict] = []
        self.buffer_rewards = None
        self.values = None

    def _on_step(self) -> bool:
        loc = self.locals
        self.steps.append(
            {
                "obs": self.model._last_obs.copy(),
                "actions": np.array(loc["actions"]),
                "rewards": loc["rewards"].copy(),
                "new_obs": loc["new_obs"].copy(),
                "dones": loc["dones"].copy(),
                "infos": [dict(i) for i in loc["infos"]],
            }
        )
        return True

    def _on_rollout_end(self) -> None:
        if self.buffer_rewards is None:  # first rollout, before the policy is trained on it
            rb = self.model.rollout_buffer
            self.buffer_rewards = rb.rewards.copy()
            # the advantages PPO will use are those of the shaped rewards
            fresh = copy.deepcopy(rb)
            fresh.compute_returns_and_advantage(last_values=self.locals["values"], dones=self.locals["dones"])
            self.advantages_consistent = np.allclose(fresh.advantages, rb.advantages) and np.allclose(
                fresh.returns, rb.returns
            )
            self._terminal_values()

    def _terminal_values(self) -> None:
        """Each recorded step's V(terminal_obs) per sub-env that ended, as SB3's time-out bootstrap uses it."""
        for step in self.steps:
            step["terminal_values"] = {}
            for i, info in enumerate(step["infos"]):
                if "terminal_observation" in info:
                    with torch.no_grad():
                        obs = self.model.policy.obs_to_tensor(info["terminal_observation"])[0]
                        step["terminal_values"][i] = float(self.model.policy.predict_values(obs))


def test_ppo_rollout_buffer_holds_env_reward_plus_scaled_prediction_and_keeps_timeout_bootstrap():
    rm = fitted_four_rooms_model()
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0, env_kwargs={"max_steps": 6})  # many time-outs
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, gamma=0.9, seed=0)
    rec = Recorder()
    fb = TrajectoryFeedbackCallback(db=None, reward_model=rm, reward_scale=0.5)
    model.learn(64, callback=CallbackList([fb, rec]))
    assert rec.advantages_consistent and fb.config.optimism == 0.5
    n_timeouts = 0
    for t, step in enumerate(rec.steps[:32]):
        nxt = step["new_obs"].copy()
        for i, d in enumerate(step["dones"]):
            if d:
                nxt[i] = step["infos"][i]["terminal_observation"]
        # the potential-form reward computed by hand from the members' Phi
        with torch.no_grad():

            def phi(x):  # the members' mean potential plus 0.5 (the default optimism) of their spread
                members = rm.f(rm.feat.obs(torch.as_tensor(x))) - rm.phi_center[:, None]
                return members.mean(0) + fb.config.optimism * members.std(0, unbiased=False)

            r_hat = ((phi(nxt) - phi(step["obs"])) / rm.r_std).numpy()
        expected = step["rewards"] + 0.5 * r_hat
        for i, d in enumerate(step["dones"]):
            if d and step["infos"][i].get("TimeLimit.truncated"):
                n_timeouts += 1
                expected[i] += 0.9 * step["terminal_values"][i]
        np.testing.assert_allclose(
            rec.buffer_rewards[t],
            expected,
            rtol=1e-4,
            atol=1e-5,
            err_msg=f"step {t} {step['dones']} {step['rewards']}",
        )
    assert n_timeouts >= 8
    assert np.abs(rec.buffer_rewards).sum() > 0


class EndsPastHalf(PointEnv):
    """PointEnv whose episode ends (terminated, not truncated) once the point passes x = 0.5."""

    def step(self, action):
        obs, r, _, trunc, info = super().step(action)
        ended = self._x > 0.5
        return obs, r, ended, trunc and not ended, info


class LastRollout(Recorder):
    """The steps and shaped rewards of the latest rollout, and the model and top that shaped it (this
    callback runs before the feedback callback's rollout end, where a fit may change them)."""

    def __init__(self, fb) -> None:
        super().__init__()
        self.fb = fb

    def _on_rollout_start(self) -> None:
        self.steps = []

    def _on_rollout_end(self) -> None:
        self.buffer_rewards = self.model.rollout_buffer.rewards.copy()
        self.shaped_by = (copy.deepcopy(self.fb.reward_model), self.fb._phi_top)
        self._terminal_values()


def _last_rollout_of(tmp_path, env_class, **options):
    """Four PPO rollouts (gamma 0.9) of two ``env_class`` envs with the feedback callback fitting inline under
    ``options``; returns the callback and the last rollout's recording."""
    env = make_vec_env(lambda: env_class(horizon=12), n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, gamma=0.9, seed=0)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("discrete", -5, 0),
        window_len=5,
        label_budget=40,
        retrain_every=5,
        reward_scale=0.5,
        background_fit=False,
        **options,
    )
    rec = LastRollout(fb)
    model.learn(64 * 2 * 4, callback=CallbackList([rec, fb]))
    return fb, rec


def _real_next_and_terminated(step):
    """A recorded step's real next observations (the terminal one where an episode ended) and which envs'
    episodes ended by termination, a time limit's truncation not counted."""
    nxt, ended = step["new_obs"].copy(), np.zeros(len(step["dones"]), dtype=bool)
    for i, d in enumerate(step["dones"]):
        if d:
            nxt[i] = step["infos"][i]["terminal_observation"]
            ended[i] = not step["infos"][i].get("TimeLimit.truncated", False)
    return nxt, ended


def test_potential_discount_pays_gamma_phi_next_minus_phi_from_the_top_and_zero_after_the_end(tmp_path):
    fb, rec = _last_rollout_of(tmp_path, EndsPastHalf, potential_discount=True)
    rm, top = rec.shaped_by
    assert rm.trained and top != 0.0 and fb.figures["potential_top"] == fb._phi_top
    ends = truncations = 0
    for t, step in enumerate(rec.steps):
        nxt, ended = _real_next_and_terminated(step)
        phi_s = rm.potential(step["obs"], 0.5) - top
        phi_n = np.where(ended, 0.0, rm.potential(nxt, 0.5) - top)
        expected = step["rewards"] + 0.5 * (0.9 * phi_n - phi_s) / float(rm.r_std)
        truncated = [i for i in step["terminal_values"] if step["infos"][i].get("TimeLimit.truncated")]
        for i in truncated:
            expected[i] += 0.9 * step["terminal_values"][i]  # SB3's time-out bootstrap, kept
        np.testing.assert_allclose(rec.buffer_rewards[t], expected, rtol=1e-4, atol=1e-5, err_msg=f"step {t}")
        ends, truncations = ends + int(ended.sum()), truncations + len(truncated)
    assert ends > 0 and truncations > 0


class SucceedsPastHalf(EndsPastHalf):
    """EndsPastHalf whose even episodes end in success (``info["is_success"]``) and odd ones in failure."""

    def reset(self, *, seed=None, options=None):
        self._episodes = getattr(self, "_episodes", -1) + 1
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, r, ended, trunc, info = super().step(action)
        if ended:
            info = {**info, "is_success": self._episodes % 2 == 0}
        return obs, r, ended, trunc, info


def test_success_top_pays_a_successful_end_up_to_the_top_phi_and_nothing_else_changes(tmp_path):
    fb, rec = _last_rollout_of(tmp_path, SucceedsPastHalf, success_top=True)
    rm, top = rec.shaped_by
    assert rm.trained and fb.figures["potential_top"] == fb._phi_top
    wins = losses = 0
    for t, step in enumerate(rec.steps):
        nxt, ended = _real_next_and_terminated(step)
        success = np.array([bool(info.get("is_success")) for info in step["infos"]])
        won = ended & success
        losses += int((ended & ~success).sum())
        phi_n = rm.potential(nxt, 0.5)
        phi_n = np.where(won, np.maximum(phi_n, top), phi_n)
        expected = step["rewards"] + 0.5 * (phi_n - rm.potential(step["obs"], 0.5)) / float(rm.r_std)
        for i in step["terminal_values"]:
            if step["infos"][i].get("TimeLimit.truncated"):
                expected[i] += 0.9 * step["terminal_values"][i]  # SB3's time-out bootstrap, kept
        np.testing.assert_allclose(rec.buffer_rewards[t], expected, rtol=1e-4, atol=1e-5, err_msg=f"step {t}")
        wins += int(won.sum())
    assert wins > 0 and losses > 0  # a failed end is paid its own Phi, as without the option


class EveryRollout(Recorder):
    """Each rollout's steps, as the env returned them, and its rewards once the feedback callback shaped them."""

    def __init__(self) -> None:
        super().__init__()
        self.rollouts: list[tuple[list[dict], np.ndarray]] = []

    def _on_rollout_start(self) -> None:
        self.steps = []

    def _on_rollout_end(self) -> None:
        self._terminal_values()
        self.rollouts.append((self.steps, self.model.rollout_buffer.rewards.copy()))


def test_reward_fade_lowers_the_learned_reward_linearly_to_zero_over_the_end_of_the_run():
    """n_steps=32 over 2 envs: rollouts end at 64, 128, 192 and 256 of 256 transitions, so with
    reward_fade=0.5 the learned reward is paid at 1, 1, 0.5 and 0 of reward_scale; the last rollout's learner
    sees the env's reward alone (with SB3's time-out bootstrap)."""
    rm = fitted_four_rooms_model()
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0, env_kwargs={"max_steps": 6})
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=32, n_epochs=1, gamma=0.9, seed=0)
    rec = EveryRollout()
    fb = TrajectoryFeedbackCallback(db=None, reward_model=rm, reward_scale=0.5, reward_fade=0.5)
    model.learn(256, callback=CallbackList([rec, fb]))
    assert len(rec.rollouts) == 4
    for (steps, shaped), fade in zip(rec.rollouts, (1.0, 1.0, 0.5, 0.0), strict=True):
        for t, step in enumerate(steps):
            nxt = step["new_obs"].copy()
            for i, d in enumerate(step["dones"]):
                if d:
                    nxt[i] = step["infos"][i]["terminal_observation"]
            expected = step["rewards"] + 0.5 * fade * rm.agent_reward(
                step["obs"], step["actions"], nxt, optimism=0.5
            )
            for i, v in step["terminal_values"].items():
                if step["infos"][i].get("TimeLimit.truncated"):
                    expected[i] += 0.9 * v
            np.testing.assert_allclose(
                shaped[t], expected, rtol=1e-4, atol=1e-5, err_msg=f"fade {fade}, step {t}"
            )
    assert fb.fade() == 0.0 and FeedbackConfig().reward_fade == 0.0


def test_reward_fade_is_refused_off_policy_and_outside_zero_to_one(tmp_path):
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="reward_fade must be in"):
            FeedbackConfig(reward_fade=bad)
    sac = SAC("MlpPolicy", make_vec_env(PointEnv, n_envs=1, seed=0), learning_starts=0)
    fb = TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", reward_fade=0.3)
    with pytest.raises(ValueError, match="set reward_fade=0"):
        sac.learn(10, callback=fb)


def _run_ending_past_half(tmp_path, **options):
    """PPO on EndsPastHalf (terminated past x = 0.5, truncated at 30 steps) with a 24-label budget spent over
    the whole run and no uniform picks; returns the callback and every window its run queued."""
    env = make_vec_env(lambda: EndsPastHalf(horizon=30), n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("discrete", -5, 0),
        window_len=5,
        label_budget=24,
        budget_horizon=1.0,
        uniform_fraction=0.0,
        background_fit=False,
        **options,
    )
    model.learn(64 * 2 * 6, callback=fb)
    queue = FeedbackQueue(tmp_path / "q.sqlite")
    return fb, [w for _, w in queue.labelled(fb.run_id)] + [w for _, w in queue.pending(fb.run_id)]


def test_terminal_share_queues_first_the_windows_whose_episode_terminated(tmp_path, monkeypatch):
    gates = []  # per gate: how many picks, and how many candidates had terminated their episode
    select = UncertaintyGate.select

    def recording(self, variances, step, total_steps, returns=None, terminal=None):
        decision = select(self, variances, step, total_steps, returns, terminal)
        gates.append((len(decision.picked), int(np.sum(terminal))))
        return decision

    monkeypatch.setattr(UncertaintyGate, "select", recording)
    fb, windows = _run_ending_past_half(tmp_path, terminal_fraction=1.0)
    # EndsPastHalf terminates past x = 0.5 (the observation's first entry) and is truncated at 30 steps
    terminated = sum(bool(w.episode_end and w.next_obs[w.mask][-1, 0] > 0.5) for w in windows)
    assert len(windows) == 24 and sum(k for k, _ in gates) == 24
    assert sum(n for _, n in gates) >= terminated > 0
    assert terminated == sum(min(k, n) for k, n in gates)  # every gate took them first, as many as it could


def test_terminal_first_queues_the_first_windows_whose_episode_terminated(tmp_path, monkeypatch):
    """The first three windows that end their episode by termination are queued, at the top of their batch,
    and never traded for the repeats that repeat_fraction shows again."""
    forced = []  # the windows each gate took for ending their episode, and the priorities they were queued at
    with_repeats = TrajectoryFeedbackCallback._with_repeats

    def recording(self, picked, priorities, n_forced=0):
        top = max(priorities, default=0.0)
        forced.extend(
            (w.digest(), p == top) for w, p in zip(picked[:n_forced], priorities[:n_forced], strict=True)
        )
        return with_repeats(self, picked, priorities, n_forced)

    monkeypatch.setattr(TrajectoryFeedbackCallback, "_with_repeats", recording)
    fb, windows = _run_ending_past_half(tmp_path, terminal_first=3, repeat_fraction=0.5, repeat_min_delay=0)
    queued = {w.digest() for w in windows}
    assert fb.gate.terminal_asked == 3 and len(forced) == 3 and fb.figures.get("repeats_queued", 0) > 0
    assert all(d in queued for d, _ in forced) and all(top for _, top in forced)


@pytest.mark.parametrize("option", ["potential_discount", "success_top"])
def test_options_that_measure_phi_from_its_top_are_refused_where_they_do_not_apply(tmp_path, option):
    sac = SAC("MlpPolicy", make_vec_env(PointEnv, n_envs=1, seed=0), learning_starts=0)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite", scorer=SimulatedScorer("discrete", -5, 0), **{option: True}
    )
    with pytest.raises(ValueError, match="on-policy agent"):
        sac.learn(10, callback=fb)
    ppo = PPO("MlpPolicy", make_vec_env("FourRooms-v0", n_envs=2, seed=0), n_steps=64, batch_size=64)
    frozen = TrajectoryFeedbackCallback(
        reward_model=RewardModel(ppo.observation_space, ppo.action_space), **{option: True}
    )
    with pytest.raises(ValueError, match=f"{option}=False"):
        ppo.learn(64, callback=frozen)


def test_ppo_returns_are_computed_once_per_rollout_from_the_shaped_rewards(monkeypatch):
    """The rollout is shaped inside SB3's call to compute its returns, so they are computed once; the hook
    is gone after learn(), and one left by a run that raised never shapes a later run's rollout twice."""
    from stable_baselines3.common.buffers import RolloutBuffer

    calls = {"returns": 0, "shaped": 0}
    sb3_compute = RolloutBuffer.compute_returns_and_advantage

    def counted(buffer, last_values, dones):
        calls["returns"] += 1
        sb3_compute(buffer, last_values=last_values, dones=dones)

    monkeypatch.setattr(RolloutBuffer, "compute_returns_and_advantage", counted)
    shape = TrajectoryFeedbackCallback._shape_rollout

    def counted_shape(cb, recompute):
        calls["shaped"] += 1
        shape(cb, recompute)

    monkeypatch.setattr(TrajectoryFeedbackCallback, "_shape_rollout", counted_shape)
    rm = fitted_four_rooms_model()
    model = PPO(
        "MlpPolicy", make_vec_env("FourRooms-v0", n_envs=2, seed=0), n_steps=32, batch_size=32, seed=0
    )

    class Boom(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps > 80:
                raise RuntimeError("boom")
            return True

    with pytest.raises(RuntimeError):
        model.learn(
            640, callback=CallbackList([TrajectoryFeedbackCallback(db=None, reward_model=rm), Boom()])
        )
    assert "compute_returns_and_advantage" in vars(model.rollout_buffer)  # the interrupted run's hook
    calls.update(returns=0, shaped=0)
    rec = Recorder()
    model.learn(128, callback=CallbackList([TrajectoryFeedbackCallback(db=None, reward_model=rm), rec]))
    # two 64-transition rollouts, each shaped once and computed once by SB3 (+1: the recorder's own check,
    # on a copy of the buffer, which is not shaped again)
    assert calls == {"returns": 3, "shaped": 2}
    assert rec.advantages_consistent  # returns and advantages are those of the shaped rewards
    assert "compute_returns_and_advantage" not in vars(model.rollout_buffer)


def _sac(env, **kw):
    return SAC(
        "MlpPolicy",
        env,
        learning_starts=50,
        batch_size=32,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs={"net_arch": [16, 16]},
        seed=0,
        **kw,
    )


def test_off_policy_replay_buffer_is_reshaped_after_each_update(tmp_path):
    env = make_vec_env(PointEnv, n_envs=2, seed=0)
    model = _sac(env)
    fb = sac_feedback(tmp_path / "q.sqlite", initial_fraction=0.3)
    model.learn(600, callback=fb)
    assert fb.figures["fits"] >= 2
    rb = model.replay_buffer
    n = rb.pos
    obs, nxt = rb.observations[:n].reshape(-1, 2), rb.next_observations[:n].reshape(-1, 2)
    acts = model.policy.unscale_action(rb.actions[:n]).reshape(-1, 1)
    r_hat = fb.reward_model.agent_reward(obs, acts, nxt, optimism=fb.config.optimism)
    expected = fb._env_rewards[:n] + 0.3 * r_hat.reshape(n, 2)
    # the first transitions were stored before any label, yet carry the latest model's reward
    np.testing.assert_allclose(rb.rewards[:n], expected, rtol=1e-4, atol=1e-5)
    assert np.abs(rb.rewards[:50]).sum() > 0 and (fb._env_rewards[:n] == 0).all()
    # a second learn() keeps the env's own rewards of the stored transitions (marked here as 1)
    fb._env_rewards[:n] = 1.0
    model.learn(200, callback=fb, reset_num_timesteps=False)
    assert (fb._env_rewards[:n] == 1.0).all()


@pytest.mark.parametrize("n_envs", [1, 2])
@pytest.mark.parametrize("optimize_memory_usage", [False, True])
@pytest.mark.parametrize("full", [False, True])
def test_reshaping_every_row_rewrites_rewards_only(n_envs, optimize_memory_usage, full):
    """A full re-shaping reads the buffer without copying it: same rewards as by position, nothing else moved."""
    kw = {"optimize_memory_usage": True, "replay_buffer_kwargs": {"handle_timeout_termination": False}}
    env = make_vec_env(PointEnv, n_envs=n_envs, seed=0)
    model = _sac(env, buffer_size=64, **(kw if optimize_memory_usage else {}))
    rb, rng = model.replay_buffer, np.random.default_rng(0)
    for key in ("observations", "next_observations", "actions"):
        x = getattr(rb, key, None)  # no next_observations with optimize_memory_usage
        if x is not None:
            x[:] = rng.uniform(-1, 1, x.shape)
    n = rb.buffer_size if full else rb.buffer_size - 7  # SB3 splits buffer_size over the envs
    rb.full, rb.pos = full, 13 if full else n
    rm = RewardModel(model.observation_space, model.action_space, RewardNetConfig(form="sas"))
    rm.n_labels.fill_(1)
    config, env_rewards = FeedbackConfig(), rng.normal(size=(rb.buffer_size, n_envs)).astype(np.float32)
    keys = ("observations", "next_observations", "actions")
    stored = {k: copy.deepcopy(getattr(rb, k, None)) for k in keys}
    shape_replay_buffer(model, env_rewards, rm, config)
    every = rb.rewards.copy()
    rb.rewards[:] = 0.0
    shape_replay_buffer(model, env_rewards, rm, config, positions=np.arange(n))
    np.testing.assert_array_equal(rb.rewards, every)
    assert (every[n:] == 0).all() and np.abs(every[:n]).sum() > 0
    rows = np.arange(n)
    nxt = rb.observations[(rows + 1) % rb.buffer_size] if optimize_memory_usage else rb.next_observations[:n]
    steps = (rb.observations[:n], model.policy.unscale_action(rb.actions[:n]), nxt)
    r_hat = rm.agent_reward(*(x.swapaxes(0, 1).reshape(n * n_envs, -1) for x in steps))
    expected = env_rewards[:n] + config.reward_scale * r_hat.reshape(n_envs, n).T
    np.testing.assert_allclose(every[:n], expected, rtol=1e-5, atol=1e-6)
    for k, v in stored.items():
        np.testing.assert_array_equal(getattr(rb, k, None), v)


class _PolicySpy(BaseCallback):
    """Records which policy object acted at each step."""

    def __init__(self):
        super().__init__()
        self.policies = []

    def _on_step(self):
        if not self.policies or self.policies[-1][1] is not self.model.policy:
            self.policies.append((self.num_timesteps, self.model.policy))
        return True


def _capture_setups(model):
    """Wraps SB3's ``_setup_model`` to record the policy it builds (and SAC's entropy coefficient) each time."""
    captured, setup = [], model._setup_model

    def setup_and_capture():
        setup()
        ent = float(model.log_ent_coef) if hasattr(model, "log_ent_coef") else None
        captured.append((copy.deepcopy(model.policy.state_dict()), ent))

    model._setup_model = setup_and_capture
    return captured


def test_reset_agent_starts_sac_over_once_every_label_is_fitted_and_keeps_the_buffer(tmp_path):
    env = make_vec_env(PointEnv, n_envs=2, seed=0)
    model, fresh = _sac(env), _sac(make_vec_env(PointEnv, n_envs=2, seed=0))
    buffer, captured = model.replay_buffer, _capture_setups(model)
    # retrain_every=15 of a 20-label budget: without the reset's own fit the last labels would never be fit
    settings = dict(label_budget=20, retrain_every=15, initial_fraction=0.5, budget_horizon=0.3)
    fb, spy = sac_feedback(tmp_path / "feedback.sqlite", reset_agent=True, **settings), _PolicySpy()
    model.learn(1000, callback=[fb, spy])
    assert fb.figures["agent_resets"] == 1 and len(spy.policies) == 2
    reset_step = fb.queue.latest_figures(fb.run_id)["agent_reset_step"]
    assert spy.policies[1][0] == reset_step + 2 and reset_step < 1000  # the next step acts with the new one
    assert fb._labels_at_fit == len(fb.labels) == 20  # the budget was spent and its last labels fit first
    assert model.replay_buffer is buffer and buffer.pos == 500
    # the networks it starts over with are the seed's fresh ones (SB3 re-seeds in _setup_model), as is the
    # entropy coefficient; the trained ones are gone
    at_reset, log_ent_coef = captured[0]
    for k, v in fresh.policy.state_dict().items():
        assert torch.equal(at_reset[k], v), k
    assert any(not torch.equal(spy.policies[0][1].state_dict()[k], v) for k, v in at_reset.items())
    assert log_ent_coef == float(fresh.log_ent_coef)
    # a resumed run that has reset already does not reset again
    fb2, spy2 = (
        sac_feedback(tmp_path / "feedback.sqlite", reset_agent=True, resume=True, **settings),
        _PolicySpy(),
    )
    model.learn(300, callback=[fb2, spy2], reset_num_timesteps=False)
    assert fb2.figures["agent_resets"] == 1 and len(spy2.policies) == 1


def test_reset_agent_is_refused_where_it_cannot_help(tmp_path):
    with pytest.raises(ValueError, match="label_budget"):
        TrajectoryFeedbackCallback(
            db=tmp_path / "q.sqlite", label_budget=None, gate="threshold", reset_agent=True
        )
    ppo = PPO("MlpPolicy", make_vec_env("FourRooms-v0", n_envs=2, seed=0), n_steps=64, batch_size=64)
    rm = RewardModel(ppo.observation_space, ppo.action_space)
    fb = TrajectoryFeedbackCallback(reward_model=rm, reset_agent=True)
    with pytest.raises(ValueError, match="frozen model never changes"):
        ppo.learn(64, callback=fb)


def test_reset_agent_starts_ppo_over_at_the_rollout_after_every_label_is_fitted(tmp_path):
    """On-policy: the rollout collected before the reset trains the old policy; the next one is collected by
    a fresh policy (the seed's), into the same rollout buffer."""
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0)
    fresh = PPO("MlpPolicy", make_vec_env("FourRooms-v0", n_envs=2, seed=0), n_steps=64, seed=0)
    buffer, captured = model.rollout_buffer, _capture_setups(model)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("discrete", -10, 10),
        label_budget=12,
        initial_fraction=0.5,
        budget_horizon=0.3,
        retrain_every=5,
        reset_agent=True,
    )
    spy = _PolicySpy()
    model.learn(2048, callback=[fb, spy])
    assert fb.figures["agent_resets"] == 1 and len(spy.policies) == 2
    latest = fb.queue.latest_figures(fb.run_id)
    assert (
        0.9 < latest["progress"] <= 1.0 and latest["seconds_left"] >= 0.0
    )  # what the page's Trainer line says
    reset_step = latest["agent_reset_step"]
    assert reset_step % 128 == 0 and spy.policies[1][0] == reset_step + 2  # the next rollout's first step
    assert fb._labels_at_fit == len(fb.labels) == 12
    assert model.rollout_buffer is buffer
    for k, v in fresh.policy.state_dict().items():  # SB3 re-seeds in _setup_model: the seed's fresh policy
        assert torch.equal(captured[0][0][k], v), k
    assert any(not torch.equal(spy.policies[0][1].state_dict()[k], v) for k, v in captured[0][0].items())


def test_dqn_discrete_off_policy_works(tmp_path):
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0)
    model = DQN(
        "MlpPolicy", env, learning_starts=100, buffer_size=5000, policy_kwargs={"net_arch": [16]}, seed=0
    )
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("discrete", -10, 10),
        label_budget=30,
        sync_every=400,
        initial_fraction=0.5,
        max_epochs=10,
    )
    model.learn(1600, callback=fb)
    assert fb.figures["fits"] >= 1 and 0 < len(fb.labels) <= 30


def _ppo_run(db, seed=0, steps=4096, **kw):
    env = make_vec_env("FourRooms-v0", n_envs=4, seed=seed)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=2, seed=seed)
    fb = TrajectoryFeedbackCallback(
        db=db,
        scorer=SimulatedScorer("noisy", -10, 10, noise_std=1.0, seed=seed),
        label_budget=40,
        seed=seed,
        max_epochs=20,
        **kw,
    )
    model.learn(steps, callback=fb)
    return model, fb


def test_same_seed_same_labels_and_reward_model(tmp_path):
    runs = [_ppo_run(tmp_path / f"{i}" / "q.sqlite") for i in range(2)]  # each its own rp.pt
    labels = [
        [(s.score, s.window.start_step, s.window.env_index) for s in fb.queue.labels_since(0)]
        for _, fb in runs
    ]
    assert labels[0] == labels[1] and len(labels[0]) > 10
    sd = [fb.reward_model.state_dict() for _, fb in runs]
    for k in sd[0]:
        torch.testing.assert_close(sd[0][k], sd[1][k])
    other = _ppo_run(tmp_path / "other" / "q.sqlite", seed=1)[1]
    assert [s.score for s in other.queue.labels_since(0)] != [s for s, *_ in labels[0]]


def test_background_fit_is_the_inline_run_bit_for_bit(tmp_path):
    inline_model, inline = _ppo_run(tmp_path / "inline" / "q.sqlite")
    bg_model, bg = _ppo_run(tmp_path / "bg" / "q.sqlite", background_fit=True)
    assert bg.figures["fits"] == inline.figures["fits"] >= 2 and bg._fit is None and bg._worker is None
    for k, v in inline.reward_model.state_dict().items():
        assert torch.equal(v, bg.reward_model.state_dict()[k]), k
    assert [w.start_step for w in inline.labels.windows] == [w.start_step for w in bg.labels.windows]
    for k, v in inline_model.policy.state_dict().items():
        assert torch.equal(v, bg_model.policy.state_dict()[k]), k  # the agent saw the same rewards
    assert "rp_val_loss" in bg.figures and RewardModel.load(tmp_path / "bg" / "rp.pt").trained


def test_fit_overlap_joins_each_fit_a_rollout_later_the_same_run_in_the_child_or_inline(
    tmp_path, monkeypatch
):
    """fit_overlap=1: a fit started after rollout k shapes from rollout k + 2 on, never k + 1; done in the
    child process or inline (held until then), the run is the same bit for bit; no fit starts while one is
    in flight. Off-policy agents are refused the option."""
    from rp_callback.fit_worker import FitWorker

    joins = []
    finish = TrajectoryFeedbackCallback._finish_fit

    def record(self):  # where: before the rollout's shaping (never after it, at its end)
        joins.append((self.num_timesteps, self._rollouts - self._fit_started, self._shaped_at))
        finish(self)

    monkeypatch.setattr(TrajectoryFeedbackCallback, "_finish_fit", record)
    assert FitWorker.shared().wait_ready(120), "the fit process did not start"
    runs = {}
    for name, background in (("inline", False), ("child", True)):
        joins.clear()
        runs[name] = _ppo_run(tmp_path / name / "q.sqlite", background_fit=background, fit_overlap=1)
        during = [(lag, shaped < step) for step, lag, shaped in joins if step < 4096]  # the end joins any
        assert len(during) >= 2 and set(during) == {(1, True)}, joins  # ... fit still in flight
    (inline_model, inline), (bg_model, bg) = runs["inline"], runs["child"]
    assert bg.figures["fits"] == inline.figures["fits"] >= 2 and bg._fit is None
    for k, v in inline.reward_model.state_dict().items():
        assert torch.equal(v, bg.reward_model.state_dict()[k]), k
    for k, v in inline_model.policy.state_dict().items():
        assert torch.equal(v, bg_model.policy.state_dict()[k]), k
    with pytest.raises(ValueError, match="fit_overlap"):
        SAC("MlpPolicy", make_vec_env(lambda: PointEnv(), n_envs=1), seed=0).learn(
            10, callback=sac_feedback(tmp_path / "sac" / "q.sqlite", fit_overlap=1)
        )


def _labelled_batch(n):
    scorer, labels = SimulatedScorer("discrete", -10, 10), LabelSet()
    for w in random_four_rooms_windows(n):
        labels.add(w, scorer.score(w))
    return labels.batch()


def test_background_fit_default_is_on_for_on_policy_agents_only(tmp_path):
    _, ppo = _ppo_run(tmp_path / "ppo" / "q.sqlite", steps=512)
    assert ppo.background_fit == ((os.cpu_count() or 1) >= 2)
    sac = sac_feedback(tmp_path / "sac" / "q.sqlite")
    SAC("MlpPolicy", make_vec_env(lambda: PointEnv(), n_envs=1), seed=0).learn(50, callback=sac)
    assert not sac.background_fit


def test_background_fit_survives_a_dead_worker():
    from rp_callback.fit_worker import FitWorker

    m = RewardModel(FourRoomsEnv().observation_space, FourRoomsEnv().action_space)
    batch, targets = _labelled_batch(40)
    worker = FitWorker()
    assert not worker.submit(m, batch, targets, np.random.default_rng(0))  # still starting: declined
    assert worker.wait_ready(120), "the fit process did not start"
    assert worker.submit(m, batch, targets, np.random.default_rng(0))
    worker._proc.kill()  # mid-fit
    with pytest.warns(UserWarning, match="fitting in this process"):
        fitted, metrics, rng = worker.result()
    reference = RewardModel(FourRoomsEnv().observation_space, FourRoomsEnv().action_space)
    fit_reward_model(reference, batch, targets, np.random.default_rng(0))
    for k, v in reference.state_dict().items():
        assert torch.equal(v, fitted.state_dict()[k]), k
    assert metrics["epochs"] >= 1 and not m.trained  # the caller's model is untouched


def test_budget_is_never_exceeded_and_figures_are_logged(tmp_path):
    model, fb = _ppo_run(tmp_path / "q.sqlite", steps=8192, budget_horizon=0.3)
    counts = fb.queue.counts(fb.run_id)
    assert counts["labels"] == len(fb.labels) == 40
    assert sum(v for k, v in counts.items() if k != "labels") == 40
    logged = model.logger.name_to_value
    for key in (
        "labels_used",
        "windows_queued",
        "gate_threshold",
        "rp_train_loss",
        "rp_val_loss",
        "rp_truth_corr",
    ):
        assert f"feedback/{key}" in logged or key in fb.queue.latest_figures(fb.run_id), key
    assert (tmp_path / "rp.pt").exists() and RewardModel.load(tmp_path / "rp.pt").trained
    assert fb.queue.runs()[0].env_id == "FourRooms-v0"  # the page picks its renderer by it


def _four_rooms_feedback(tmp_path, **options):
    """PPO on four four-rooms envs and a feedback callback fitting inline, with the discrete scorer, its budget
    spent over the first 30% of the run; ``options`` for the callback."""
    env = make_vec_env("FourRooms-v0", n_envs=4, seed=0)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, seed=0)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("discrete", -10, 10),
        budget_horizon=0.3,
        max_epochs=5,
        background_fit=False,
        **options,
    )
    return model, fb


class _FitSpy(BaseCallback):
    """The labels the feedback callback's model was fit on at each rollout's end, while training goes on."""

    def __init__(self, fb):
        super().__init__()
        self.fb, self.fitted_on = fb, []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.fitted_on.append(self.fb._labels_at_fit)


def test_the_budgets_last_labels_are_fit_as_soon_as_they_are_in_not_at_the_end(tmp_path):
    # retrain_every=15 of a 40-label budget: after the fits at 15 and 30, 10 labels would wait for the run's end
    model, fb = _four_rooms_feedback(tmp_path, label_budget=40, retrain_every=15)
    spy = _FitSpy(fb)
    model.learn(8192, callback=CallbackList([fb, spy]))  # the callback syncs first, as a user lists it
    assert len(fb.labels) == 40
    first = spy.fitted_on.index(40)  # the rollout at which the agent's reward first came from every label
    assert first < len(spy.fitted_on) - 4 and fb.figures["fits"] == len(set(spy.fitted_on) - {0})


def test_human_mode_trains_on_env_reward_until_labels_arrive(tmp_path):
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite", scorer=None, label_budget=20, initial_fraction=1.0
    )
    model.learn(256, callback=fb)
    assert not fb.reward_model.trained and fb.queue.counts(fb.run_id)["pending"] == 20
    # a person scores windows (here through the queue, by id: the run between two learn() calls is finished,
    # so the page offers none, but a score for a window is still stored); the next sync picks them up
    for wid, _ in fb.queue.pending(fb.run_id)[:12]:
        fb.queue.label(wid, 6, "alice")
    model.learn(128, callback=fb, reset_num_timesteps=False)
    assert fb.reward_model.trained and len(fb.labels) == 12


def test_fit_examples_are_labels_on_the_training_side_and_count_against_the_budget(tmp_path):
    from experiments import four_rooms_rubric as rubric

    examples = [*rubric.examples(10), rubric.goal_example(10)]
    model, fb = _four_rooms_feedback(tmp_path, label_budget=30, examples=examples, fit_examples=True)
    assert fb.asked_budget == 26
    model.learn(4096, callback=fb)
    counts = fb.queue.counts(fb.run_id)
    assert counts["labels"] == 26 and fb.queue.runs()[0].label_budget == 26  # the page asks 26 windows
    assert len(fb.labels) == 30 == fb._labels_at_fit  # and the model was fit on 30 labels
    assert fb.labels.labellers()[:4] == ["examples"] * 4 and not fb.labels.held_out()[:4].any()
    assert [score_to_target(e.score) for e in examples] == fb.labels.targets[:4]
    assert fb.queue.latest_figures(fb.run_id)["example_labels"] == 4


def test_fit_examples_refuses_what_it_cannot_fit(tmp_path):
    from experiments import four_rooms_rubric as rubric

    examples = rubric.examples(10)
    with pytest.raises(ValueError, match="given none"):
        TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", fit_examples=True)
    with pytest.raises(ValueError, match="raise label_budget above 3"):
        TrajectoryFeedbackCallback(
            db=tmp_path / "q.sqlite", examples=examples, label_budget=3, fit_examples=True
        )
    rm = RewardModel(FourRoomsEnv().observation_space, FourRoomsEnv().action_space)
    with pytest.raises(ValueError, match="frozen"):
        TrajectoryFeedbackCallback(reward_model=rm, examples=examples, fit_examples=True)
    model = PPO("MlpPolicy", make_vec_env("FourRooms-v0", n_envs=2, seed=0), n_steps=64, batch_size=64)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "w.sqlite", examples=examples, window_len=5, fit_examples=True
    )
    with pytest.raises(ValueError, match="window_len"):
        model.learn(64, callback=fb)


def test_label_set_refuses_nan_windows():
    w = random_four_rooms_windows(2)
    bad = type(w[0])(
        **{**w[0].__dict__, "obs": np.where(w[0].mask[:, None], np.nan, w[0].obs).astype(np.float32)}
    )
    labels = LabelSet()
    assert not labels.add(bad, 5) and not labels.add(w[1], float("nan")) and labels.add(w[1], 5)
    assert len(labels) == 1 and labels.dropped == 2


def test_nan_truth_never_reaches_the_training_set(tmp_path):
    env = make_vec_env(lambda: PointEnv(nan_every=7), n_envs=2, seed=0)
    model = _sac(env)
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("continuous", -10, 0),
        window_len=5,
        label_budget=30,
        sync_every=100,
        initial_fraction=1.0,
        max_epochs=5,
    )
    model.learn(300, callback=fb)
    assert fb.figures["nonfinite_dropped"] > 0
    assert len(fb.labels) > 0 and all(w.is_finite() for w in fb.labels.windows)


def test_bad_input_errors_say_what_to_change(tmp_path):
    with pytest.raises(ValueError, match="window_len"):
        TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", window_len=0)
    with pytest.raises(ValueError, match="label_budget"):
        TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", label_budget=0)
    from rp_callback.db import QueueFileError

    with pytest.raises(QueueFileError, match="writable"):
        TrajectoryFeedbackCallback(db="/proc/nope/q.sqlite")
    with pytest.raises(ValueError, match="truth_key"):
        TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", scorer=SimulatedScorer(), truth_key=None)
    with pytest.raises(ValueError, match="frozen"):
        TrajectoryFeedbackCallback(db=None)
    with pytest.raises(TypeError, match="unknown option"):
        TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", windw_len=3)
    with pytest.raises(ValueError, match="FlattenObservation"):
        PPO("MlpPolicy", make_vec_env(ImageEnv, n_envs=1), n_steps=8, batch_size=8).learn(
            8, callback=TrajectoryFeedbackCallback(db=tmp_path / "i.sqlite")
        )
    with pytest.raises(KeyError, match="truth_key"):
        _sac(make_vec_env(NoTruthEnv, n_envs=1)).learn(
            20, callback=TrajectoryFeedbackCallback(db=tmp_path / "n.sqlite", scorer=SimulatedScorer())
        )
