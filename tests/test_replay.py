"""Zero-code replay (``labeller/replay.py``): with nothing but the callback, windows of registered gymnasium envs
come back as GIFs whose frames are the recorded states, drawn by the env's own ``render()``."""

from __future__ import annotations

import io
import json
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from labeller.render import BAR_PX, NoRendererError, RenderRequest
from labeller.renderers import RendererRegistry
from labeller.replay import GymReplay, _fit, centre_camera
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.capture import CLASSIC, MUJOCO
from rp_callback.queue import FeedbackQueue
from webui.gifs import GifStore

CLASSIC_ENVS = ["CartPole-v1", "Pendulum-v1", "Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0"]
MUJOCO_ENVS = ["Walker2d-v5", "HalfCheetah-v5", "InvertedPendulum-v5"]


def trained_queue(env_id: str, db: Any, steps: int = 128, **kw: Any) -> tuple[FeedbackQueue, list[int]]:
    """A short PPO run with the callback alone (people, no scorer): its queue and the queued window ids."""
    cb = TrajectoryFeedbackCallback(
        db=db,
        scorer=None,
        window_len=6,
        label_budget=6,
        gate="threshold",
        threshold=-1.0,
        ensemble_size=2,
        **kw,
    )
    env = make_vec_env(env_id, n_envs=1, seed=0)
    PPO("MlpPolicy", env, n_steps=64, batch_size=64, n_epochs=1, seed=0).learn(steps, callback=cb)
    assert cb.queue is not None
    with cb.queue.engine.connect() as conn:
        ids = [r[0] for r in conn.exec_driver_sql("SELECT id FROM windows ORDER BY id").all()]
    return cb.queue, ids


def gif_frames(gif: bytes) -> list[np.ndarray]:
    im = Image.open(io.BytesIO(gif))
    out = []
    for i in range(im.n_frames):
        im.seek(i)
        out.append(np.asarray(im.convert("RGB"), dtype=np.float64)[:-BAR_PX])  # the frame above the bar
    return out


def expected_frame(env: gym.Env, kind: str, state: np.ndarray) -> np.ndarray:
    """What the env's own render() draws for ``state`` (set the way the page sets it)."""
    u: Any = env.unwrapped
    if kind == MUJOCO:
        u.set_state(state[: u.model.nq], state[u.model.nq :])
        if u.mujoco_renderer.viewer is not None:  # the page's renderer made its own context current since
            u.mujoco_renderer.viewer.make_context_current()
        return np.asarray(env.render(), dtype=np.float64)
    u.state = np.array(state)
    return np.asarray(_fit(np.asarray(env.render()), 320, 240), dtype=np.float64)


def step_from(env: gym.Env, kind: str, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    u: Any = env.unwrapped
    if kind == MUJOCO:
        u.set_state(state[: u.model.nq], state[u.model.nq :])
    else:
        u.state = np.array(state)
    u.step(np.asarray(action))
    return np.concatenate([u.data.qpos, u.data.qvel]) if kind == MUJOCO else np.asarray(u.state, dtype=float)


@pytest.mark.parametrize("env_id", CLASSIC_ENVS + MUJOCO_ENVS)
def test_frames_of_a_zero_code_window_are_its_recorded_states(tmp_path, env_id):
    kind = MUJOCO if env_id in MUJOCO_ENVS else CLASSIC
    queue, ids = trained_queue(env_id, tmp_path / "q.sqlite")
    store = GifStore(queue, RendererRegistry(replay=GymReplay(cheap=False)))
    make_kw = {"width": 320, "height": 240} if kind == MUJOCO else {}
    env = gym.make(env_id, render_mode="rgb_array", **make_kw)
    env.reset(seed=0)
    env.render()  # the camera as the page's env has it: set up at the reset state
    try:
        for wid in ids[:2]:
            w = queue.window(wid)
            states, actions = w.render_states[w.mask], w.actions[w.mask]
            view = store.view(wid)
            assert env_id in view.legend and view.context_frames == 1  # the state the window starts from
            frames = gif_frames(store.gif(wid))
            assert len(frames) == 1 + w.length
            # first the window's start, then frame i is what step i led to: the next step's recorded start,
            # and one simulated step at the end
            targets = [*states, step_from(env, kind, states[-1], actions[-1])]
            if kind == MUJOCO:  # the page points the env's camera at the window
                centre_camera(env.unwrapped, targets)
            for i, (frame, target) in enumerate(zip(frames, targets, strict=True)):
                if i == 0:  # drawn faded, as context: the page tells it from the window's own steps
                    continue
                right = np.abs(frame - expected_frame(env, kind, target)).mean()
                assert right < 4.0, (env_id, i, right)  # what GIF quantisation leaves
            # the frames follow the states: the first frame is not what the last state looks like
            wrong = np.abs(frames[1] - expected_frame(env, kind, targets[-1])).mean()
            moved = np.abs(
                expected_frame(env, kind, targets[1]) - expected_frame(env, kind, targets[-1])
            ).mean()
            assert moved < 0.5 or wrong > right
    finally:
        env.close()


def test_the_simulated_last_step_is_where_the_env_went(tmp_path):
    """CartPole observes its state: the last frame's state is the window's last next observation."""
    queue, ids = trained_queue("CartPole-v1", tmp_path / "q.sqlite")
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    for wid in ids:
        w = queue.window(wid)
        m = w.mask
        reached = step_from(env, CLASSIC, w.render_states[m][-1], w.actions[m][-1])
        np.testing.assert_allclose(reached, w.next_obs[m][-1], rtol=1e-5, atol=1e-5)


def test_context_frames_come_first(tmp_path):
    queue, ids = trained_queue("CartPole-v1", tmp_path / "q.sqlite", steps=256, context_steps=3)
    store = GifStore(queue, RendererRegistry())
    later = [i for i in ids if (queue.window(i).episode_step or 0) >= 3]
    assert later
    view = store.view(later[0])
    assert view.context_frames == 3 and view.episode_step is not None and view.episode_step >= 3
    assert len(gif_frames(store.gif(later[0]))) == 3 + queue.window(later[0]).length


def _request(env_id: str, states: np.ndarray, kind: str = CLASSIC, **kw: Any) -> RenderRequest:
    n = len(states)
    return RenderRequest(
        states,
        np.ones(n, dtype=bool),
        env_id,
        {"id": env_id, "kwargs": kw.pop("kwargs", {})},
        kind,
        actions=np.zeros(n, dtype=np.int64),
        **kw,
    )


def test_bad_states_and_unknown_envs_say_what_is_wrong():
    replay = GymReplay()
    with pytest.raises(NoRendererError, match="do not fit CartPole-v1"):
        replay(_request("CartPole-v1", np.zeros((3, 5))))
    nan = np.zeros((3, 4))
    nan[1, 2] = np.nan
    with pytest.raises(NoRendererError, match=r"steps \[1\] hold NaN"):
        replay(_request("CartPole-v1", nan))
    with pytest.raises(NoRendererError, match="no env 'NotInstalled-v3' in the web process"):
        replay(_request("NotInstalled-v3", np.zeros((3, 4))))
    with pytest.raises(NoRendererError, match="recorded kwargs"):
        replay(_request("CartPole-v1", np.zeros((3, 4)), kwargs={"no_such_kwarg": 1}))
    with pytest.raises(NoRendererError, match="no env spec"):
        replay(RenderRequest(np.zeros((3, 4)), np.ones(3, dtype=bool), "", None, CLASSIC))


def test_two_mujoco_envs_in_one_process_each_draw_their_own(tmp_path):
    """Several runs, several envs: every env keeps its own GL context (one is current at a time)."""
    db = tmp_path / "q.sqlite"
    trained_queue("Walker2d-v5", db, run_name="walker")
    queue, ids = trained_queue("InvertedPendulum-v5", db, run_name="pendulum")
    store = GifStore(queue, RendererRegistry())
    by_run = {json.loads(r.config_json)["env_spec"]["id"]: r.id for r in queue.runs()}
    assert set(by_run) == {"Walker2d-v5", "InvertedPendulum-v5"}
    views = [store.view(i) for i in ids]
    for env_id, run_id in by_run.items():
        mine = [v for v in views if v.run_id == run_id]
        assert mine and all(env_id in v.legend for v in mine)
        gifs = [gif_frames(store.gif(v.id)) for v in mine[:2]]
        assert all(np.std(f[0]) > 5 for f in gifs)  # drawn, not blank
