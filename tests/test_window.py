import numpy as np
import pytest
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
    assert not any(w.terminated for w in windows)  # every episode here ends at its time limit


def test_a_window_knows_whether_its_episode_terminated_or_was_cut_by_a_time_limit():
    buf = WindowBuffer(n_envs=3, window_len=4)
    obs, act = np.zeros((3, 4), dtype=np.float32), np.zeros(3, dtype=np.int64)
    buf.add(obs, act, obs, np.zeros(3, dtype=bool), [{}, {}, {}])
    ended = buf.add(
        obs,
        act,
        obs,
        np.array([True, True, False]),
        [{"terminal_observation": obs[0]}, {"terminal_observation": obs[1], "TimeLimit.truncated": True}, {}],
    )
    assert [(w.env_index, w.episode_end, w.terminated) for w in ended] == [(0, True, True), (1, True, False)]
    rest = [w for _ in range(2) for w in buf.add(obs, act, obs, np.zeros(3, dtype=bool), [{}, {}, {}])]
    assert [(w.env_index, w.episode_end, w.terminated) for w in rest if w.env_index == 2] == [
        (2, False, False)
    ]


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


def _steps(n_envs, steps, max_steps, seed=0):
    from rp_callback.window import real_next_obs

    env = make_vec_env("FourRooms-v0", n_envs=n_envs, seed=seed, env_kwargs={"max_steps": max_steps})
    obs, rng, out = env.reset(), np.random.default_rng(seed), []
    for t in range(steps):
        actions = rng.integers(4, size=n_envs)
        new_obs, _, dones, infos = env.step(actions)
        if t == 40:
            obs = obs.copy()
            obs[0, 1] = np.nan
        if t % 37 == 5:
            infos[0].pop("dense_reward")  # a step without the truth: its windows carry none
        if t % 53 == 7:
            infos[-1].pop("render_state")
        out.append((obs, actions, new_obs, dones, infos, real_next_obs(new_obs, dones, infos)))
        obs = new_obs
    return out


@pytest.mark.parametrize(
    "n_envs,window_len,max_steps,mode",
    [(3, 5, 7, "mask"), (2, 5, 7, "drop"), (8, 10, 23, "mask"), (1, 1, 20, "mask")],
)
def test_cutting_in_batches_gives_the_same_windows_as_step_by_step(n_envs, window_len, max_steps, mode):
    steps = _steps(n_envs, 300, max_steps)
    one = WindowBuffer(n_envs, window_len, mode, min_len=2)
    reference = []
    for obs, actions, new_obs, dones, infos, _ in steps:
        reference += one.add(obs, actions, new_obs, dones, infos, truth_key="dense_reward")
    for every in (7, 37, 1000):
        buf, got, finite = WindowBuffer(n_envs, window_len, mode, min_len=2), [], []
        for t, (obs, actions, _, dones, infos, nxt) in enumerate(steps):
            buf.record(obs, actions, nxt, dones, infos, truth_key="dense_reward")
            if t % every == every - 1 or t == len(steps) - 1:
                windows, ok = buf.cut()
                got += windows
                finite += list(ok)
        assert len(got) == len(reference)
        for a, b, ok in zip(reference, got, finite, strict=True):
            for field in ("obs", "actions", "next_obs", "mask", "render_states", "truth"):
                x, y = getattr(a, field), getattr(b, field)
                assert (x is None and y is None) or (
                    x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
                )
            assert (a.env_index, a.start_step, a.episode_end) == (b.env_index, b.start_step, b.episode_end)
            assert a.is_finite() == bool(ok)
    if mode == "mask":  # the cases the test is for did occur
        assert any(not w.is_finite() for w in reference) and any(w.truth is None for w in reference)
