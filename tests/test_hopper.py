"""Sparse Hopper: milestone reward, fixed horizon, render states, GIFs, and SAC with the callback end to end."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: it fixes its GL backend then

import io
from concurrent.futures import ThreadPoolExecutor

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

from experiments.hopper_env import SparseHopperEnv, register_hopper, score_range
from labeller.render_hopper import frame_ms, hopper_frames, hopper_gif
from labeller.scorer import SimulatedScorer
from rp_callback import TrajectoryFeedbackCallback

mujoco = pytest.importorskip("mujoco", reason="Hopper needs mujoco: pip install -e '.[mujoco]'")
register_hopper()


def _teleport_and_step(env: SparseHopperEnv, x: float) -> tuple[float, dict]:
    """Puts the standing Hopper at torso x (at rest), takes one zero-torque step; returns reward and info."""
    base = env.unwrapped
    qpos, qvel = base.init_qpos.copy(), np.zeros(base.model.nv)
    qpos[0] = x
    base.set_state(qpos, qvel)
    _, reward, terminated, truncated, info = env.step(np.zeros(3))
    assert not (terminated or truncated)
    return reward, info


def test_sparse_reward_pays_each_new_023_m_milestone_once():
    env = SparseHopperEnv(reset_noise_scale=0.0)
    _, info = env.reset(seed=0)
    assert info["x_position"] == 0.0 and info["render_state"].shape == (12,)
    # milestones at 0.23, 0.46, 0.69, 0.92 m; going back and returning pays nothing new
    expected = [
        (0.10, 0),
        (0.25, 1),
        (0.30, 0),
        (0.50, 1),
        (0.20, 0),
        (0.45, 0),
        (0.50, 0),
        (1.00, 2),
        (1.05, 0),
    ]
    for x, paid in expected:
        reward, info = _teleport_and_step(env, x)
        assert abs(info["x_position"] - x) < 5e-3  # one step at rest barely moves the torso
        assert reward == paid == info["milestones"], x
    # a new episode counts from its own start again
    env.reset(seed=1)
    assert _teleport_and_step(env, 0.3)[0] == 1


def test_dense_truth_and_render_state_in_info():
    env = SparseHopperEnv()
    env.reset(seed=0)
    _, reward, _, _, info = env.step(env.action_space.sample())
    parts = info["reward_forward"] + info["reward_survive"] + info["reward_ctrl"]
    assert info["dense_reward"] == pytest.approx(parts) and reward in (0.0, 1.0)
    data = env.unwrapped.data
    state = info["render_state"]
    assert state.dtype == np.float64 and np.array_equal(state, np.concatenate([data.qpos, data.qvel]))
    env.step(env.action_space.sample())
    assert not np.array_equal(state, np.concatenate([data.qpos, data.qvel]))  # a copy, not a view
    dense = SparseHopperEnv(reward="dense")
    dense.reset(seed=0)
    _, reward, _, _, info = dense.step(np.zeros(3))
    assert reward == info["dense_reward"]


def test_fixed_horizon_never_terminates_a_fallen_hopper():
    env = SparseHopperEnv(max_episode_steps=300)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    ends, unhealthy = [], 0
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 3))
        ends.append((terminated, truncated))
        unhealthy += info["reward_survive"] == 0.0
    assert unhealthy > 100  # it fell early and lay there, earning no healthy bonus
    assert ends[-1] == (False, True) and not any(t or tr for t, tr in ends[:-1])
    # Hopper's own termination ends the same episode early
    env = SparseHopperEnv(fixed_horizon=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    ended_at = next((t for t in range(300) if env.step(rng.uniform(-1, 1, 3))[2]), None)
    assert ended_at is not None and ended_at < 299
    made = gym.make("SparseHopper-v0", max_episode_steps=5)
    made.reset(seed=0)
    assert [made.step(np.zeros(3))[3] for _ in range(5)] == [False] * 4 + [True]


def _states(n: int, seed: int = 0) -> np.ndarray:
    env = SparseHopperEnv()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    return np.stack([env.step(rng.uniform(-1, 1, 3))[4]["render_state"] for _ in range(n)])


def test_render_state_round_trip_gives_the_same_body_positions_and_frame():
    env = SparseHopperEnv()
    env.reset(seed=3)
    for _ in range(20):
        info = env.step(env.action_space.sample())[4]
    live = env.unwrapped
    mujoco.mj_forward(live.model, live.data)  # positions of the live state
    restored = mujoco.MjData(live.model)
    restored.qpos[:], restored.qvel[:] = info["render_state"][:6], info["render_state"][6:]
    mujoco.mj_forward(live.model, restored)
    np.testing.assert_allclose(restored.xpos, live.data.xpos, atol=1e-12)

    states = _states(12)
    first = hopper_frames(states[5:6], camera="track")[0]
    assert first.shape == (240, 320, 3) and first.dtype == np.uint8 and first.std() > 10
    hopper_frames(states[:5])  # draw other states in between
    again = hopper_frames(states[5:6], camera="track")[0]
    assert np.array_equal(first, again)
    moved = states[5:6].copy()
    moved[0, 2] += 0.5  # bend the torso: a different picture
    assert not np.array_equal(first, hopper_frames(moved, camera="track")[0])
    assert hopper_frames(states[:3], 160, 120)[0].shape == (120, 160, 3)


def test_rendering_from_many_threads_like_a_web_server():
    states = _states(4)
    expected = hopper_frames(states)
    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(lambda _: hopper_frames(states), range(8)))
    assert all(np.array_equal(f, e) for r in results for f, e in zip(r, expected, strict=True))


def test_gif_is_slowed_loops_and_holds_the_last_frame():
    states = _states(10)
    gif = hopper_gif(states)
    im = Image.open(io.BytesIO(gif))
    durations = []
    for i in range(im.n_frames):
        im.seek(i)
        durations.append(im.info["duration"])
    assert im.n_frames == 10 and im.info["loop"] == 0
    assert durations == [100] * 9 + [700]  # 10 steps of 0.008 s shown over 1 s, then a pause
    assert frame_ms(25) == 40 and frame_ms(50) == 20 and frame_ms(500) == 20
    mask = np.arange(10) < 7
    assert iio.imread(hopper_gif(states, mask=mask), extension=".gif", index=None).shape[0] == 7
    with pytest.raises(ValueError, match=r"\(T, 12\)"):
        hopper_gif(states[:, :4])


@pytest.mark.slow
def test_sac_on_sparse_hopper_reshapes_the_replay_buffer_and_windows_render(tmp_path):
    w = 25
    env = make_vec_env("SparseHopper-v0", n_envs=1, seed=0, env_kwargs={"max_episode_steps": 190})
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=500,
        batch_size=64,
        policy_kwargs={"net_arch": [64, 64]},
        seed=0,
    )
    low, high = score_range(w)
    cb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SimulatedScorer("discrete", low=low, high=high),
        window_len=w,
        ensemble_size=3,
        label_budget=60,
        sync_every=500,
        initial_fraction=0.3,
        form="sas",  # the study's reward-model settings (experiments/hopper.py)
        prior_scale=0.0,
        reward_scale=1.0,
        max_epochs=20,
    )
    model.learn(1500, callback=cb)
    assert cb.figures["fits"] >= 1 and len(cb.labels) > 10
    rb = model.replay_buffer
    n = rb.pos
    obs, nxt = rb.observations[:n].reshape(n, -1), rb.next_observations[:n].reshape(n, -1)
    acts = model.policy.unscale_action(rb.actions[:n]).reshape(n, -1)
    r_hat = cb.reward_model.agent_reward(
        obs, acts, nxt, normalize=cb.config.normalize_reward, optimism=cb.config.optimism
    )
    expected = cb._env_rewards[:n] + cb.config.reward_scale * r_hat.reshape(n, 1)
    np.testing.assert_allclose(rb.rewards[:n], expected, rtol=1e-4, atol=1e-5)
    assert set(np.unique(cb._env_rewards[:n])) <= {0.0, 1.0}  # the env's own reward stays the milestones

    scored = cb.queue.labels_since(0)
    scores = {s.score for s in scored}
    assert scores <= set(range(1, 11)) and len(scores) >= 2
    tail = next((s.window for s in scored if not s.window.mask.all()), scored[0].window)
    assert tail.render_states.shape == (w, 12) and tail.render_states.dtype == np.float64
    gif = hopper_gif(tail.render_states, mask=tail.mask)
    assert iio.imread(gif, extension=".gif", index=None).shape[0] == tail.mask.sum()


def test_merge_keeps_the_runs_settings_and_dense_from_checks_them(tmp_path):
    import json

    from experiments.hopper import Args, dense_runs_from, merged_settings

    def study(folder, merge=(), **settings):
        args = {
            **{k: v for k, v in Args().__dict__.items()},
            "net_arch": [64, 64],
            "merge": list(merge),
            **settings,
        }
        runs = [{"condition": "dense", "seed": 0, "final": {"dense_return": 1.0}}]
        path = tmp_path / folder / "results.json"
        path.parent.mkdir()
        path.write_text(json.dumps({"args": args, "runs": runs}))
        return json.loads(path.read_text())

    a, b = study("a"), study("b")
    merged = merged_settings(
        Args(merge=("a", "b"), out_dir="m"), [a, study("m0", merge=("x",), net_arch=[256, 256]), b]
    )
    assert merged["net_arch"] == [64, 64] and merged["out_dir"] == "m"  # the runs', not the merge command's
    with pytest.raises(ValueError, match="differ in steps"):
        merged_settings(Args(merge=("a", "c")), [a, study("c", steps=5)])
    runs = dense_runs_from(Args(net_arch=(64, 64), dense_from=str(tmp_path / "a" / "results.json")))
    assert runs[0]["dense_from"].endswith("results.json")
    with pytest.raises(ValueError, match="net_arch"):
        dense_runs_from(Args(dense_from=str(tmp_path / "a" / "results.json")))  # 256x256 here, 64x64 there
    with pytest.raises(FileNotFoundError, match="no such results.json"):
        dense_runs_from(Args(dense_from=str(tmp_path / "missing.json")))


def test_the_study_flags_parse_tuples_and_bools():
    from experiments.cli import parse_args
    from experiments.hopper import Args

    a = parse_args(Args, ["--net-arch", "64", "64", "--conditions", "dense", "rp-250", "--reset-agent"])
    assert a.net_arch == (64, 64) and a.conditions == ("dense", "rp-250") and a.reset_agent
    assert parse_args(Args, ["--merge"]).merge == () and parse_args(Args, []) == Args()
    quick = parse_args(Args, ["--quick", "--out-dir", "o"])
    assert quick.steps == 2_000 and quick.budgets == (250,) and quick.out_dir == "o/quick"


def test_frozen_condition_trains_on_an_earlier_runs_final_reward_model(tmp_path):
    import gymnasium as gym

    from experiments.hopper import Args, run_one
    from rp_callback import RewardModel, RewardNetConfig

    with pytest.raises(SystemExit, match="unknown condition"):
        Args(conditions=("frozen-500",), budgets=(500,))  # frozen-<budget> needs --rp-from
    env = gym.make("SparseHopper-v0")
    rm = RewardModel(env.observation_space, env.action_space, RewardNetConfig(form="sas"), window_len=25)
    rm.n_labels.fill_(37)
    (tmp_path / "src" / "rp-500-s0").mkdir(parents=True)
    rm.save(tmp_path / "src" / "rp-500-s0" / "rp.pt")
    args = Args(
        steps=300, seeds=1, budgets=(500,), conditions=("frozen-500",), rp_from=str(tmp_path / "src"),
        net_arch=(8,), eval_every=10_000, eval_episodes=1, max_episode_steps=50,
        runs_dir=str(tmp_path / "runs"), out_dir=str(tmp_path / "out"),
    )  # fmt: skip
    r = run_one(args, "frozen-500", 0)
    assert r["labels"] == 37  # the labels behind the frozen model, none asked by this run
    assert not (tmp_path / "runs" / "frozen-500-s0" / "feedback.sqlite").exists()


def test_reset_agent_reinitialises_the_networks_and_keeps_the_replay_buffer():
    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    from experiments.hopper import ResetAgent

    def sac():
        return SAC(
            "MlpPolicy",
            gym.make("SparseHopper-v0"),
            learning_starts=50,
            policy_kwargs={"net_arch": [8]},
            seed=3,
        )

    init = [p.detach().clone() for p in sac().policy.parameters()]
    model = sac()
    model.learn(120)
    rb = model.replay_buffer
    assert not all(torch.equal(a, b) for a, b in zip(init, model.policy.parameters(), strict=True))
    reset = ResetAgent(at=0)
    reset.init_callback(model)
    reset.on_step()
    assert model.replay_buffer is rb and rb.pos == 120
    assert all(torch.equal(a, b) for a, b in zip(init, model.policy.parameters(), strict=True))
    assert float(model.log_ent_coef.detach().exp()) == 1.0


def test_reset_agent_flag_resets_sac_once_the_budget_is_spent(tmp_path):
    from experiments.hopper import Args, run_one

    args = Args(
        steps=1200, seeds=1, budgets=(12,), conditions=("rp-12",), reset_agent=True, budget_horizon=0.25,
        net_arch=(8,), learning_starts=100, eval_every=10_000, eval_episodes=1, max_episode_steps=50,
        runs_dir=str(tmp_path / "runs"), out_dir=str(tmp_path / "out"),
    )  # fmt: skip
    r = run_one(args, "rp-12", 0)
    assert r["labels"] == 12 and r["feedback"]["agent_resets"] == 1
    assert r["agent_reset_step"] == 1000  # the first sync (every 1000 SAC steps) after the budget was spent
