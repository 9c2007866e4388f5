import numpy as np
from stable_baselines3.common.env_util import make_vec_env

from rp_callback.window import WindowBuffer


def _run(buffer: WindowBuffer, n_envs: int, steps: int, max_steps: int):
    env = make_vec_env("FourRooms-v0", n_envs=n_envs, seed=0, env_kwargs={"max_steps": max_steps})
    obs = env.reset()
    rng = np.random.default_rng(0)
    windows = []
    episode = np.zeros(n_envs, dtype=int)
    for _ in range(steps):
        actions = rng.integers(4, size=n_envs)
        new_obs, _, dones, infos = env.step(actions)
        windows += buffer.add(obs, actions, new_obs, dones, infos, truth_key="dense_reward")
        episode += dones
        obs = new_obs
    return windows


def test_windows_never_cross_episodes():
    # Episodes of 7 steps and windows of 5: every episode ends inside a window.
    buf = WindowBuffer(n_envs=3, window_len=5, short_windows="mask", min_len=1)
    windows = _run(buf, 3, 70, max_steps=7)
    assert windows
    for w in windows:
        n = w.length
        # consecutive steps chain: next_obs[t] == obs[t+1] inside the window
        np.testing.assert_array_equal(w.next_obs[: n - 1], w.obs[1:n])
        # the agent moves at most one cell per step, so no reset jump back to the start
        step = np.abs(w.next_obs[:n] - w.obs[:n]).sum(axis=1) * 30
        assert (step <= 1.0 + 1e-4).all()
    lengths = sorted({w.length for w in windows})
    assert lengths == [2, 5]  # 7 = 5 + a masked tail of 2
    tails = [w for w in windows if w.length == 2]
    assert all(w.episode_end and not w.mask[2:].any() and (w.obs[2:] == 0).all() for w in tails)


def test_short_tails_dropped_by_config():
    buf = WindowBuffer(n_envs=2, window_len=5, short_windows="drop")
    windows = _run(buf, 2, 70, max_steps=7)
    assert windows and all(w.length == 5 for w in windows)


def test_terminal_observation_is_the_last_next_obs():
    buf = WindowBuffer(n_envs=1, window_len=10)
    obs = np.zeros((1, 4), dtype=np.float32)
    new_obs = np.ones((1, 4), dtype=np.float32)  # what a VecEnv returns after a reset
    term = np.full(4, 0.5, dtype=np.float32)
    buf.add(obs, np.array([0]), obs, np.array([False]), [{}])
    (w,) = buf.add(obs, np.array([1]), new_obs, np.array([True]), [{"terminal_observation": term}])
    np.testing.assert_array_equal(w.next_obs[1], term)
    assert w.length == 2 and w.truth is None and w.render_states is None


def test_every_sub_env_emits_its_windows():
    buf = WindowBuffer(n_envs=4, window_len=3)
    windows = _run(buf, 4, 9, max_steps=180)
    assert sorted(w.env_index for w in windows) == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert all(w.truth is not None and w.render_states.shape == (3, 2) for w in windows)
