import dataclasses
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv

from experiments.envs import (
    GOAL,
    MIN_DISTANCE,
    REPORT_LAYOUT,
    START,
    DenseShaping,
    FourRoomsEnv,
    check_layout,
    four_rooms_layout,
    four_rooms_walls,
    random_walk_windows,
)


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


def test_layout_zero_is_the_report_map_bit_for_bit():
    walls = np.zeros((30, 30), dtype=bool)  # the report's map, built as it was before layouts existed
    walls[0, :] = walls[-1, :] = walls[:, 0] = walls[:, -1] = True
    walls[14, :] = walls[:, 9] = True
    walls[2, 9] = walls[17, 9] = walls[14, 4] = walls[14, 13] = False
    for env in (FourRoomsEnv(), FourRoomsEnv(layout=0), gym.make("FourRooms-v0", layout=0).unwrapped):
        assert np.array_equal(env.walls, walls) and env.walls.dtype == bool
        assert (env.goal, env.start) == (GOAL, START) == ((11, 27), (28, 1))
        assert env.dist[START] == 43 and env.d_max == 46
    assert np.array_equal(four_rooms_walls(), walls) and four_rooms_layout(0) == REPORT_LAYOUT


@pytest.mark.parametrize("layout", range(1, 201))
def test_every_generated_layout_is_a_valid_four_rooms_task(layout):
    rooms = four_rooms_layout(layout)
    check_layout(rooms)
    walls = rooms.walls()
    assert walls.shape == (30, 30) and walls[0].all() and walls[-1].all() and walls[:, 0].all()
    assert walls[rooms.wall_row].sum() == walls[:, rooms.wall_col].sum() == 30 - 2  # two doors in each wall
    for door in rooms.doors:
        assert not walls[door]
    assert rooms.start != rooms.goal and rooms.room(rooms.start) == 3 - rooms.room(rooms.goal)
    env = FourRoomsEnv(layout=layout)
    assert (env.dist[~env.walls] >= 0).all() and env.dist[env.start] >= MIN_DISTANCE
    obs, _ = env.reset(seed=0)
    assert obs.shape == (4,) and env.observation_space.contains(obs)
    np.testing.assert_allclose(obs * 30, [*rooms.start, *rooms.goal], atol=1e-5)


def test_check_layout_refuses_a_closed_door_a_start_on_the_goal_and_a_lost_wall():
    rooms = four_rooms_layout(7)
    with pytest.raises(ValueError, match="join two rooms"):
        check_layout(dataclasses.replace(rooms, doors=((0, rooms.wall_col), *rooms.doors[1:])))
    with pytest.raises(ValueError, match="distinct"):
        check_layout(dataclasses.replace(rooms, start=rooms.goal))
    with pytest.raises(ValueError, match="rooms"):
        check_layout(dataclasses.replace(rooms, wall_row=0))
    for bad in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="layout"):
            FourRoomsEnv(layout=bad)  # type: ignore[arg-type]


def test_the_same_seed_gives_the_same_layout_and_seeds_differ():
    here = [four_rooms_layout(n) for n in (1, 7, 100)]
    script = "from experiments.envs import four_rooms_layout as f; print([f(n) for n in (1, 7, 100)])"
    fresh = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert fresh.stdout.strip() == str(here)  # drawn again in a new process, not read from this one's cache
    assert len({four_rooms_layout(n) for n in range(1, 51)}) == 50


def test_the_env_id_takes_the_layout_and_the_env_checks_pickles_and_runs_in_subprocesses():
    env = gym.make("FourRooms-v0", layout=7)
    rooms = four_rooms_layout(7)
    assert np.array_equal(env.unwrapped.walls, rooms.walls()) and env.unwrapped.goal == rooms.goal
    assert env.spec.kwargs["layout"] == 7
    check_env(FourRoomsEnv(layout=7), skip_render_check=True)
    again = pickle.loads(pickle.dumps(FourRoomsEnv(layout=7)))
    assert again.rooms == rooms and np.array_equal(again.dist, FourRoomsEnv(layout=7).dist)
    venv = make_vec_env(
        "experiments:FourRooms-v0",  # the module is imported in the worker, and registers the env
        n_envs=2,
        env_kwargs={"layout": 7},
        vec_env_cls=SubprocVecEnv,
        vec_env_kwargs={"start_method": "fork"},  # quick to start; pickling is checked above
    )
    try:
        obs = venv.reset()
        np.testing.assert_allclose(obs * 30, [[*rooms.start, *rooms.goal]] * 2, atol=1e-5)
        venv.step(np.array([0, 1]))
        assert venv.get_attr("layout") == [7, 7]
    finally:
        venv.close()


def test_random_walk_windows_come_from_the_layout_asked_for():
    env = FourRoomsEnv(layout=101)
    for w in random_walk_windows(20, seed=1, layout=101):
        cells = np.rint(w.obs[w.mask] * 30).astype(int)
        after = np.rint(w.next_obs[w.mask] * 30).astype(int)
        assert (cells[:, 2:] == env.goal).all() and not env.walls[cells[:, 0], cells[:, 1]].any()
        gained = env.dist[cells[:, 0], cells[:, 1]] - env.dist[after[:, 0], after[:, 1]]
        np.testing.assert_allclose(w.truth[w.mask], gained)  # the progress truth of layout 101's distances


def test_the_graph_observation_keeps_the_vector_one_and_separates_cells_a_wall_divides():
    """obs="graph": the vector observation, then the map's graph-Laplacian features, in which two cells on
    either side of a wall are farther apart than two cells the same distance apart in one room."""
    import torch

    from experiments.envs import GRAPH_FEATURES, laplacian_features
    from experiments.four_rooms import VectorPart

    vec, graph = FourRoomsEnv(), FourRoomsEnv(obs="graph")
    assert graph.observation_space.shape == (4 + GRAPH_FEATURES,)
    o_vec, _ = vec.reset(seed=3)
    o_graph, _ = graph.reset(seed=3)
    np.testing.assert_array_equal(o_graph[:4], o_vec)
    assert graph.observation_space.contains(o_graph)
    cells, obs = graph.free_cells()
    np.testing.assert_array_equal(obs[:, :4], vec.free_cells()[1])
    feats = laplacian_features(graph.walls)
    assert feats.shape == (*graph.walls.shape, GRAPH_FEATURES) and not feats[graph.walls].any()
    assert np.abs(feats).max() == 1.0
    # a wall cell with free cells left and right of it, and a free run of three cells in one room
    r, c = next(
        (int(r), int(c))
        for r, c in np.argwhere(graph.walls)
        if 0 < c < 29 and not graph.walls[r, c - 1] and not graph.walls[r, c + 1]
    )
    across = np.linalg.norm(feats[r, c - 1] - feats[r, c + 1])
    r2, c2 = next(
        (int(r), int(c)) for r, c in cells if not graph.walls[r, c - 1 : c + 2].any() and c + 1 < 30
    )
    within = np.linalg.norm(feats[r2, c2 - 1] - feats[r2, c2 + 1])
    assert across > 3 * within
    agent_sees = VectorPart(graph.observation_space)(torch.as_tensor(obs[:5]))
    np.testing.assert_array_equal(agent_sees.numpy(), obs[:5, :4])
