"""Environments for the studies: the report's four-rooms gridworld.

Every env here puts its per-step ground truth in ``info["dense_reward"]`` (what a simulated scorer sums over a
window) and a small ``info["render_state"]`` from which the web process redraws a window without the trainer
ever rendering.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

Truth = Literal["progress", "dijkstra"]

SIZE = 30
GOAL = (11, 27)
START = (28, 1)
MAX_STEPS = 180
# Moves: 0 row-1, 1 row+1, 2 col-1, 3 col+1.
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)


def four_rooms_walls() -> np.ndarray:
    """The report's map: (30, 30) bool, True where a wall is.

    Border walls, a full horizontal wall at row 14 and a full vertical wall at column 9, one-cell doors in the
    vertical wall at rows 2 and 17 and in the horizontal wall at columns 4 and 13.
    """
    walls = np.zeros((SIZE, SIZE), dtype=bool)
    walls[0, :] = walls[-1, :] = walls[:, 0] = walls[:, -1] = True
    walls[14, :] = True
    walls[:, 9] = True
    for row in (2, 17):
        walls[row, 9] = False
    for col in (4, 13):
        walls[14, col] = False
    return walls


def bfs_distances(walls: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Shortest-path length in moves from every free cell to ``goal``; -1 on walls."""
    dist = np.full(walls.shape, -1, dtype=np.int64)
    dist[goal] = 0
    todo = deque([goal])
    while todo:
        r, c = todo.popleft()
        for dr, dc in MOVES:
            nr, nc = r + dr, c + dc
            if not walls[nr, nc] and dist[nr, nc] < 0:
                dist[nr, nc] = dist[r, c] + 1
                todo.append((nr, nc))
    return dist


class FourRoomsEnv(gym.Env[np.ndarray, np.int64]):
    """The report's 30x30 four-rooms map with a sparse reward.

    Observation: ``(agent_row, agent_col, goal_row, goal_col) / 30``, float32 of shape (4,).
    Actions: Discrete(4), moves 0 row-1, 1 row+1, 2 col-1, 3 col+1; a move into a wall stays put.
    Reward: 1 on entering the goal (the episode terminates), else 0. After ``max_steps`` steps the episode is
    truncated (gymnasium ``truncated``, not a terminal state).

    Per-step truth in ``info["dense_reward"]``, chosen by ``truth``:

    - ``"progress"``: ``d_before - d_after`` with d the BFS distance to the goal: +1 for a step closer, -1 for
      a step away, 0 for a bump into a wall. A window's sum is how many cells it gained: what a person watching
      10 steps judges ("did it get closer?").
    - ``"dijkstra"``: ``-(d_after / d_max) ** 2`` in [-1, 0], the report's shaping (its dense baseline added
      ``0.1`` times this to the sparse reward).

    Both are always in ``info["progress"]`` and ``info["dijkstra"]`` too, and ``info["distance"]`` holds d.
    ``info["render_state"]`` is the agent cell ``(row, col)`` as int64.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        truth: Truth = "progress",
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
        cell_pixels: int = 8,
    ) -> None:
        if truth not in ("progress", "dijkstra"):
            raise ValueError(f"truth must be 'progress' or 'dijkstra', got {truth!r}")
        self.truth = truth
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.cell_pixels = cell_pixels
        self.walls = four_rooms_walls()
        self.goal = GOAL
        self.start = START
        self.dist = bfs_distances(self.walls, self.goal)
        self.d_max = int(self.dist.max())
        self.observation_space = spaces.Box(0.0, 1.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Discrete(4)
        self._pos = START
        self._steps = 0

    def _obs(self) -> np.ndarray:
        return np.array([*self._pos, *self.goal], dtype=np.float32) / SIZE

    def _info(self, progress: float = 0.0) -> dict[str, Any]:
        d = int(self.dist[self._pos])
        dijkstra = -((d / self.d_max) ** 2)
        return {
            "dense_reward": progress if self.truth == "progress" else dijkstra,
            "progress": progress,
            "dijkstra": dijkstra,
            "distance": d,
            "is_success": self._pos == self.goal,
            "render_state": np.array(self._pos, dtype=np.int64),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._pos = self.start
        self._steps = 0
        return self._obs(), self._info()

    def step(self, action: np.int64 | int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if not self.action_space.contains(action):
            raise ValueError(f"action must be one of 0, 1, 2, 3, got {action!r}")
        d_before = int(self.dist[self._pos])
        nr, nc = self._pos[0] + MOVES[action][0], self._pos[1] + MOVES[action][1]
        if not self.walls[nr, nc]:
            self._pos = (int(nr), int(nc))
        self._steps += 1
        terminated = self._pos == self.goal
        truncated = not terminated and self._steps >= self.max_steps
        info = self._info(progress=float(d_before - self.dist[self._pos]))
        return self._obs(), float(terminated), terminated, truncated, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return draw_four_rooms(self.walls, self.goal, self._pos, self.cell_pixels)


def draw_four_rooms(
    walls: np.ndarray, goal: tuple[int, int], agent: tuple[int, int], cell_pixels: int = 8
) -> np.ndarray:
    """An RGB frame of the map: (rows * cell_pixels, cols * cell_pixels, 3) uint8."""
    img = np.full((*walls.shape, 3), 245, dtype=np.uint8)
    img[walls] = (60, 60, 70)
    img[goal] = (40, 170, 60)
    img[agent] = (220, 50, 40)
    return np.kron(img, np.ones((cell_pixels, cell_pixels, 1), dtype=np.uint8))


class DenseShaping(gym.Wrapper[np.ndarray, Any, np.ndarray, Any]):
    """Adds ``scale * info[truth_key]`` to the reward: the dense baseline the studies compare against."""

    def __init__(self, env: gym.Env[Any, Any], scale: float = 0.1, truth_key: str = "dense_reward") -> None:
        super().__init__(env)
        self.scale = scale
        self.truth_key = truth_key

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, float(reward) + self.scale * float(info[self.truth_key]), terminated, truncated, info


def register_envs() -> None:
    """Registers ``FourRooms-v0`` (also reachable from any process as ``experiments:FourRooms-v0``)."""
    if "FourRooms-v0" not in gym.registry:
        gym.register(id="FourRooms-v0", entry_point="experiments.envs:FourRoomsEnv")


def random_walk_windows(n: int, window_len: int = 10, seed: int = 0, truth: Truth = "progress") -> list[Any]:
    """``n`` windows of uniformly random moves, each from a random free cell of four rooms.

    Cut by the same ``WindowBuffer`` a training run uses, with truth and render states: data for tests,
    benchmarks and offline fits that covers the whole map.
    """
    from rp_callback.window import WindowBuffer

    env = FourRoomsEnv(truth=truth)
    gen = np.random.default_rng(seed)
    free = np.argwhere(~env.walls)
    buf = WindowBuffer(1, window_len)
    out: list[Any] = []
    while len(out) < n:
        env.reset(seed=int(gen.integers(1 << 30)))
        env._pos = tuple(int(v) for v in free[gen.integers(len(free))])  # type: ignore[assignment]
        obs = env._obs()
        for _ in range(window_len):
            a = int(gen.integers(4))
            nxt, _, term, trunc, info = env.step(a)
            done = term or trunc
            if done:
                info = dict(info, terminal_observation=nxt)
            out += buf.add(
                obs[None], np.array([a]), nxt[None], np.array([done]), [info], truth_key="dense_reward"
            )
            obs = nxt
            if done:
                break
    return out[:n]
