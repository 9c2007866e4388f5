import gymnasium as gym
import numpy as np
import pytest

from experiments.envs import GOAL, START, DenseShaping, FourRoomsEnv


def test_map_matches_the_report():
    env = FourRoomsEnv()
    assert (~env.walls).sum() == 733
    assert env.dist[START] == 43
    assert env.d_max == 46
    for r, c in [(2, 9), (17, 9), (14, 4), (14, 13)]:
        assert not env.walls[r, c]
    assert env.walls[14, 5] and env.walls[5, 9]


def test_step_semantics_and_truths():
    env = FourRoomsEnv(truth="progress")
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs * 30, [28, 1, 11, 27], atol=1e-5)
    _, r, term, trunc, info = env.step(1)  # row+1 is the border wall: stays put
    assert info["render_state"].tolist() == [28, 1] and info["progress"] == 0.0 and r == 0.0
    _, _, _, _, info = env.step(0)  # row-1: one cell closer
    assert info["progress"] == 1.0 and info["dense_reward"] == 1.0
    assert info["dijkstra"] == pytest.approx(-((42 / 46) ** 2))


def test_truncation_is_not_termination():
    env = FourRoomsEnv(max_steps=180)
    env.reset(seed=0)
    for _ in range(180):
        _, _, term, trunc, _ = env.step(1)
        assert not term
    assert trunc


def test_goal_terminates_with_sparse_reward():
    env = FourRoomsEnv()
    env.reset(seed=0)
    env._pos = (GOAL[0] + 1, GOAL[1])
    _, r, term, trunc, info = env.step(0)
    assert r == 1.0 and term and not trunc and info["is_success"]


def test_make_by_id_render_and_dense_wrapper():
    env = gym.make("experiments:FourRooms-v0", render_mode="rgb_array", truth="dijkstra")
    env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (240, 240, 3) and frame.dtype == np.uint8
    dense = DenseShaping(FourRoomsEnv(truth="progress"), scale=0.1)
    dense.reset(seed=0)
    _, r, *_ = dense.step(0)
    assert r == pytest.approx(0.1)
    with pytest.raises(ValueError, match="truth"):
        FourRoomsEnv(truth="manhattan")  # type: ignore[arg-type]
