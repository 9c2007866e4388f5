"""What the trainer records for the page (``rp_callback/capture.py``): each step's state, the env spec, the task,
context steps and where a window sits in its episode."""

from __future__ import annotations

import json
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import PointEnv
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

from rp_callback import TrajectoryFeedbackCallback
from rp_callback.capture import (
    CLASSIC,
    ENV,
    FRAME_PALETTE,
    FRAMES,
    MUJOCO,
    RenderCapture,
    env_spec,
    to_palette,
)
from rp_callback.queue import FeedbackQueue
from rp_callback.window import WindowBuffer


def feedback(db: Any, **kw: Any) -> TrajectoryFeedbackCallback:
    """A callback for people (no scorer) that queues every window until its budget is spent."""
    settings: dict[str, Any] = dict(
        scorer=None, window_len=5, label_budget=30, gate="threshold", threshold=-1.0, ensemble_size=2
    )
    return TrajectoryFeedbackCallback(db=db, **{**settings, **kw})


def run_ppo(env: Any, db: Any, steps: int = 256, **kw: Any) -> tuple[FeedbackQueue, int]:
    """PPO with the callback for ``steps`` steps; the queue and the run's id."""
    cb = feedback(db, **kw)
    PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0).learn(steps, callback=cb)
    return cb.queue, cb.run_id  # type: ignore[return-value]


def queued(queue: FeedbackQueue, run_id: int) -> list[tuple[str, Any]]:
    """(render_kind, window) of every window of the run."""
    with queue.engine.connect() as conn:
        rows = conn.exec_driver_sql("SELECT id, render_kind FROM windows WHERE run_id = ?", (run_id,)).all()
    return [(kind, queue.window(i)) for i, kind in rows]


def test_cartpole_records_the_state_each_step_started_from(tmp_path):
    queue, run = run_ppo(make_vec_env("CartPole-v1", n_envs=2, seed=0), tmp_path / "q.sqlite")
    windows = queued(queue, run)
    assert windows and {k for k, _ in windows} == {CLASSIC}
    for _, w in windows:
        m = w.mask
        assert w.render_states is not None and w.render_states.shape == (5, 4)
        # CartPole's observation is its state: the state a step started from is its observation
        np.testing.assert_allclose(w.render_states[m], w.obs[m], rtol=1e-5, atol=1e-6)


def test_the_run_stores_its_env_spec_and_task(tmp_path):
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0, env_kwargs={"g": 9.0})
    queue, run = run_ppo(env, tmp_path / "q.sqlite", task="keep the pendulum upright")
    (row,) = queue.runs()
    config = json.loads(row.config_json)
    assert config["env_spec"]["id"] == "Pendulum-v1" and config["env_spec"]["kwargs"] == {"g": 9.0}
    assert config["task"] == "keep the pendulum upright" and row.env_id == "Pendulum-v1"
    for kind, w in queued(queue, run):
        th, thdot = w.render_states[w.mask].T
        assert kind == CLASSIC
        np.testing.assert_allclose(np.cos(th), w.obs[w.mask][:, 0], atol=1e-5)
        np.testing.assert_allclose(thdot, w.obs[w.mask][:, 2], atol=1e-5)


def test_a_resumed_run_keeps_its_task_and_spec_unchecked(tmp_path):
    db = tmp_path / "q.sqlite"
    run_ppo(make_vec_env("CartPole-v1", n_envs=1, seed=0), db, steps=64, task="balance")
    cb = feedback(db, task="balance the pole", resume=True)
    PPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=1), n_steps=64, batch_size=64).learn(64, callback=cb)
    assert json.loads(cb.queue.runs()[0].config_json)["task"] == "balance"  # type: ignore[union-attr]


def test_info_render_state_wins_and_no_state_is_recorded_for_other_envs(tmp_path):
    queue, run = run_ppo(DummyVecEnv([PointEnv]), tmp_path / "q.sqlite")
    windows = queued(queue, run)
    assert {k for k, _ in windows} == {ENV}
    assert all(w.render_states is not None and w.render_states.shape[1:] == (1,) for _, w in windows)

    class Plain(PointEnv):
        def step(self, action):  # type: ignore[no-untyped-def]
            obs, r, term, trunc, info = super().step(action)
            info.pop("render_state")
            return obs, r, term, trunc, info

    queue, run = run_ppo(DummyVecEnv([Plain]), tmp_path / "p.sqlite")
    assert {(k, w.render_states is None) for k, w in queued(queue, run)} == {("", True)}


def test_mujoco_states_are_qpos_then_qvel_also_off_policy(tmp_path):
    cb = feedback(tmp_path / "q.sqlite", sync_every=50)
    env = make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0)
    SAC("MlpPolicy", env, learning_starts=150, seed=0).learn(200, callback=cb)
    windows = queued(cb.queue, cb.run_id)  # type: ignore[arg-type]
    assert windows and {k for k, _ in windows} == {MUJOCO}
    for _, w in windows:
        # InvertedPendulum observes concatenate([qpos, qvel]): what each step started from
        np.testing.assert_allclose(w.render_states[w.mask], w.obs[w.mask], rtol=1e-5, atol=1e-5)


def test_frames_are_opt_in_small_and_one_byte_a_pixel(tmp_path):
    class Dot(PointEnv):
        metadata = {"render_modes": ["rgb_array"]}
        render_mode = "rgb_array"

        def step(self, action):  # type: ignore[no-untyped-def]
            obs, r, term, trunc, info = super().step(action)
            info.pop("render_state")
            return obs, r, term, trunc, info

        def render(self) -> np.ndarray:
            img = np.full((300, 400, 3), 255, dtype=np.uint8)
            x = int((self._x + 2) * 98)
            img[:, x : x + 8] = (255, 0, 0)
            return img

    queue, run = run_ppo(DummyVecEnv([Dot]), tmp_path / "f.sqlite", capture="frames")
    windows = queued(queue, run)
    assert {k for k, _ in windows} == {FRAMES}
    w = windows[0][1]
    assert w.render_states.dtype == np.uint8 and w.render_states.shape == (5, 75, 100)  # 4x4 blocks
    assert (FRAME_PALETTE[w.render_states[0]] == (255, 0, 0)).all(-1).any()  # the red line survives
    queue, run = run_ppo(DummyVecEnv([Dot]), tmp_path / "s.sqlite")  # "state": no frames unless asked
    assert all(w.render_states is None for _, w in queued(queue, run))


def test_palette_frames_keep_colours_and_cap_the_size():
    img = np.zeros((400, 600, 3), dtype=np.uint8)
    img[:, :300] = (250, 0, 0)
    img[:, 300:] = (0, 100, 210)
    idx = to_palette(img, 128)
    assert idx.shape == (80, 120) and idx.dtype == np.uint8
    assert tuple(FRAME_PALETTE[idx[0, 0]]) == (255, 0, 0)
    assert tuple(FRAME_PALETTE[idx[0, -1]]) == (0, 102, 204)


def test_subprocess_envs_get_no_automatic_state_and_say_so():
    venv = SubprocVecEnv([lambda: gym.make("CartPole-v1")] * 2)
    try:
        capture = RenderCapture(venv, "state")
        capture.start()
        with pytest.warns(UserWarning, match="other processes"):
            assert capture.step([{}, {}]) is None
        assert capture.kind == "" and env_spec(venv)["id"] == "CartPole-v1"  # type: ignore[index]
    finally:
        venv.close()


def test_capture_off_records_nothing_automatic():
    capture = RenderCapture(make_vec_env("CartPole-v1", n_envs=1), "off")
    capture.start()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert capture.step([{}]) is None
    assert capture.kind == ""
    with pytest.raises(ValueError, match="capture must be"):
        TrajectoryFeedbackCallback(db=None, capture="video")  # type: ignore[arg-type]


def test_windows_carry_context_steps_and_their_place_in_the_episode():
    buf = WindowBuffer(2, 4, context=3)
    t = np.zeros(2, dtype=int)
    windows = []
    for step in range(40):
        dones = np.array([step % 11 == 10, step % 7 == 6])
        infos = [{"render_state": np.array([t[i]])} for i in range(2)]
        buf.record(np.zeros((2, 1)), np.zeros(2, dtype=int), np.zeros((2, 1)), dones, infos)
        t = np.where(dones, 0, t + 1)
        if step % 5 == 4:  # cut at times that fall inside windows
            windows += buf.windows()
    assert len(windows) > 10
    for w in windows:
        states = w.render_states[w.mask][:, 0]
        assert w.episode_step == states[0]  # each state is its step's place in the episode
        c = min(3, w.episode_step)
        if c:
            assert w.context_states[:, 0].tolist() == list(range(w.episode_step - c, w.episode_step))
        else:
            assert w.context_states is None
        assert w.episode_end == (w.length < 4 or states[-1] in (6, 10))


def test_context_and_episode_place_reach_the_queue(tmp_path):
    queue, run = run_ppo(
        make_vec_env("CartPole-v1", n_envs=2, seed=0), tmp_path / "q.sqlite", context_steps=2
    )
    windows = [w for _, w in queued(queue, run)]
    later = [w for w in windows if w.episode_step]
    assert later and all(w.context_states is not None and w.context_states.shape == (2, 4) for w in later)
    assert all(w.context_states is None for w in windows if w.episode_step == 0)
    assert any(w.episode_end for w in windows)
