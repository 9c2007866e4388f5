"""Environments for the studies: the report's four-rooms gridworld and seeded variations of it.

Every env here puts its per-step ground truth in ``info["dense_reward"]`` (what a simulated scorer sums over a
window) and a small ``info["render_state"]`` from which the web process redraws a window without the trainer
ever rendering.

Four rooms comes in layouts: ``FourRoomsEnv(layout=n)`` (or ``gym.make("FourRooms-v0", layout=n)``). Layout 0
is the report's map; layout n > 0 is drawn by ``four_rooms_layout(n)``, the same map for the same n on every
machine. The studies tune on layouts 0-9 and hold out 100-104, never tuned on
(``python -m experiments.layouts`` draws them).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

Truth = Literal["progress", "dijkstra"]
ObsKind = Literal["vector", "pixels", "graph"]
Cell = tuple[int, int]

SIZE = 30
GOAL = (11, 27)
START = (28, 1)
MAX_STEPS = 180
# Moves: 0 row-1, 1 row+1, 2 col-1, 3 col+1.
MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)], dtype=np.int64)
ROOM_NAMES = ("top-left", "top-right", "bottom-left", "bottom-right")
MIN_ROOM = 7  # a generated room is at least this many cells high and wide
MIN_DISTANCE = 36  # a generated start is at least this many moves from the goal (the report's is 43)
AGENT_RGB = (220, 50, 40)  # the agent's colour in a frame and a pixel observation


@dataclass(frozen=True)
class Layout:
    """One four-rooms map: border walls, a full wall row and column, one door in each of the four wall segments.

    Attributes:
        wall_row: the horizontal wall's row.
        wall_col: the vertical wall's column.
        doors: the four door cells: in the vertical wall above and below ``wall_row``, then in the horizontal
            wall left and right of ``wall_col``.
        goal: the goal cell.
        start: the cell every episode starts from, in the room diagonally opposite the goal's.
    """

    wall_row: int
    wall_col: int
    doors: tuple[Cell, Cell, Cell, Cell]
    goal: Cell
    start: Cell

    def walls(self) -> np.ndarray:
        """(30, 30) bool, True where a wall is."""
        walls = np.zeros((SIZE, SIZE), dtype=bool)
        walls[0, :] = walls[-1, :] = walls[:, 0] = walls[:, -1] = True
        walls[self.wall_row, :] = True
        walls[:, self.wall_col] = True
        for door in self.doors:
            walls[door] = False
        return walls

    def room(self, cell: Cell) -> int:
        """The room a cell is in: 0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right (``ROOM_NAMES``)."""
        return 2 * int(cell[0] > self.wall_row) + int(cell[1] > self.wall_col)

    def room_cells(self, room: int) -> np.ndarray:
        """(n, 2) the cells of one room, row by row."""
        rows = range(1, self.wall_row) if room < 2 else range(self.wall_row + 1, SIZE - 1)
        cols = range(1, self.wall_col) if room % 2 == 0 else range(self.wall_col + 1, SIZE - 1)
        return np.array([(r, c) for r in rows for c in cols], dtype=np.int64)


# The report's map: walls at row 14 and column 9, doors at rows 2 and 17 and columns 4 and 13.
REPORT_LAYOUT = Layout(14, 9, ((2, 9), (17, 9), (14, 4), (14, 13)), GOAL, START)


def four_rooms_walls() -> np.ndarray:
    """The report's map: (30, 30) bool, True where a wall is.

    Border walls, a full horizontal wall at row 14 and a full vertical wall at column 9, one-cell doors in the
    vertical wall at rows 2 and 17 and in the horizontal wall at columns 4 and 13.
    """
    return REPORT_LAYOUT.walls()


def four_rooms_layout(layout: int) -> Layout:
    """Layout ``layout``: 0 is the report's map; n > 0 is drawn from a generator seeded with n.

    Like the report's generator: the wall row and column, one door in each wall segment, the goal's room and
    the goal and start cells are drawn at random. Each room is at least ``MIN_ROOM`` cells high and wide; the
    start is in the room diagonally opposite the goal's (the report started its agent in the farthest room),
    at least ``MIN_DISTANCE`` moves from the goal (a draw with no such cell is drawn again). Every layout passes
    ``check_layout``.
    """
    if isinstance(layout, bool) or not isinstance(layout, int | np.integer) or layout < 0:
        raise ValueError(f"layout must be an int >= 0 (0: the report's map), got {layout!r}")
    return REPORT_LAYOUT if layout == 0 else _generated(int(layout))


@functools.cache  # a layout is immutable; envs, evaluations and the renderer ask for the same ones often
def _generated(seed: int) -> Layout:
    rng = np.random.default_rng(seed)
    while True:
        wall_row, wall_col = (int(rng.integers(MIN_ROOM + 1, SIZE - 1 - MIN_ROOM)) for _ in range(2))
        doors = (
            (int(rng.integers(1, wall_row)), wall_col),
            (int(rng.integers(wall_row + 1, SIZE - 1)), wall_col),
            (wall_row, int(rng.integers(1, wall_col))),
            (wall_row, int(rng.integers(wall_col + 1, SIZE - 1))),
        )
        rooms = Layout(wall_row, wall_col, doors, (0, 0), (0, 0))
        goal_room = int(rng.integers(4))
        cells = rooms.room_cells(goal_room)
        goal = _cell(cells[rng.integers(len(cells))])
        dist = bfs_distances(rooms.walls(), goal)
        far = [c for c in rooms.room_cells(3 - goal_room) if dist[tuple(c)] >= MIN_DISTANCE]
        if far:
            break
    out = Layout(wall_row, wall_col, doors, goal, _cell(far[rng.integers(len(far))]))
    check_layout(out)
    return out


def check_layout(layout: Layout) -> None:
    """Raises ``ValueError`` unless the layout is a valid four-rooms task.

    Valid: four rooms (the free cells, doors closed, fall into exactly four connected parts), each door
    joining two of them, start and goal distinct free cells, and every free cell a finite number of moves from
    the goal (so the goal is reachable from the start and the BFS truth is finite everywhere).
    """
    walls = layout.walls()
    closed = walls.copy()
    for door in layout.doors:
        closed[door] = True
    parts = _components(closed)
    if parts.max() != 4:
        raise ValueError(f"{layout}: {parts.max()} rooms with the doors closed, not 4")
    for r, c in layout.doors:
        sides = [parts[r + dr, c + dc] for dr, dc in MOVES if parts[r + dr, c + dc] > 0]
        if walls[r, c] or len(set(sides)) != 2:
            raise ValueError(f"{layout}: the door at {(r, c)} does not join two rooms")
    if layout.start == layout.goal or walls[layout.start] or walls[layout.goal]:
        raise ValueError(f"{layout}: start and goal must be two distinct free cells")
    dist = bfs_distances(walls, layout.goal)
    if (dist[~walls] < 0).any():
        raise ValueError(f"{layout}: some free cells cannot reach the goal")


def _cell(rc: np.ndarray) -> Cell:
    return int(rc[0]), int(rc[1])


def _components(walls: np.ndarray) -> np.ndarray:
    """Connected parts of the free cells: (rows, cols) int, 0 on walls, 1.. by first cell in row order."""
    parts = np.zeros(walls.shape, dtype=np.int64)
    n = 0
    for seed in np.argwhere(~walls):
        if parts[tuple(seed)]:
            continue
        n += 1
        reached = bfs_distances(walls, _cell(seed)) >= 0
        parts[reached] = n
    return parts


def bfs_distances(walls: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Shortest-path length in moves from every free cell to ``goal``; -1 on walls and cells it cannot reach."""
    dist = np.full(walls.shape, -1, dtype=np.int64)
    frontier = np.zeros(walls.shape, dtype=bool)
    frontier[goal] = True
    d = 0
    while frontier.any():  # one breadth-first ring per pass, all its cells at once
        dist[frontier] = d
        grown = np.zeros_like(frontier)
        grown[1:] |= frontier[:-1]
        grown[:-1] |= frontier[1:]
        grown[:, 1:] |= frontier[:, :-1]
        grown[:, :-1] |= frontier[:, 1:]
        frontier = grown & ~walls & (dist < 0)
        d += 1
    return dist


GRAPH_FEATURES = 8  # obs="graph": eigenvectors of the map's graph Laplacian beside the vector observation


@functools.lru_cache(maxsize=16)
def _laplacian_features(walls_bytes: bytes, shape: tuple[int, int], k: int) -> np.ndarray:
    walls = np.frombuffer(walls_bytes, dtype=bool).reshape(shape)
    cells = np.argwhere(~walls)
    index = -np.ones(shape, dtype=np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    adj = np.zeros((len(cells), len(cells)))
    for dr, dc in ((1, 0), (0, 1)):
        a = index[: shape[0] - dr, : shape[1] - dc]
        b = index[dr:, dc:]
        both = (a >= 0) & (b >= 0)
        adj[a[both], b[both]] = adj[b[both], a[both]] = 1.0
    lap = np.diag(adj.sum(1)) - adj
    _, vecs = np.linalg.eigh(lap)
    vecs = vecs[:, 1 : k + 1]  # the smoothest non-constant ones
    vecs = vecs / np.abs(vecs).max(axis=0)
    out = np.zeros((*shape, k), dtype=np.float32)
    out[cells[:, 0], cells[:, 1]] = vecs
    return out


def laplacian_features(walls: np.ndarray, k: int = GRAPH_FEATURES) -> np.ndarray:
    """(rows, cols, k) float32 in [-1, 1]: each free cell's entries of the k smoothest non-constant
    eigenvectors of the 4-connected free cells' graph Laplacian (0 on walls). Two cells on either side of a
    wall are far apart in them, as they are by the path between them: an oracle of what a representation
    learned from the agent's own transitions could give (Wu et al. 2019), for studies."""
    return _laplacian_features(np.ascontiguousarray(walls, dtype=bool).tobytes(), walls.shape, k)


class FourRoomsEnv(gym.Env[np.ndarray, np.int64]):
    """A 30x30 four-rooms map with a sparse reward: the report's (``layout=0``) or a generated one.

    Observation (``obs``): ``"vector"``, ``(agent_row, agent_col, goal_row, goal_col) / 30``, float32 of shape
    (4,); or ``"pixels"``, the map from above as uint8 RGB of shape (30 * pixel_scale, 30 * pixel_scale, 3),
    the frame ``render`` draws at ``pixel_scale`` pixels a cell (walls grey, goal green, agent red). The
    default scale 2 gives 60x60, which SB3's ``CnnPolicy`` takes (its Nature CNN needs 36x36 at least).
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

    Args:
        truth: the per-step truth in ``info["dense_reward"]``.
        max_steps: the time limit.
        render_mode: ``"rgb_array"`` or None.
        cell_pixels: side of one cell in a rendered frame.
        layout: the map, ``four_rooms_layout(layout)``: 0 the report's, n > 0 generated from seed n. Its
            walls, goal and start are ``walls``, ``goal`` and ``start``; ``rooms`` is the ``Layout``.
        obs: the observation, ``"vector"`` or ``"pixels"`` (above).
        pixel_scale: pixels a cell in a ``"pixels"`` observation.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        truth: Truth = "progress",
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
        cell_pixels: int = 8,
        layout: int = 0,
        obs: ObsKind = "vector",
        pixel_scale: int = 2,
    ) -> None:
        if truth not in ("progress", "dijkstra"):
            raise ValueError(f"truth must be 'progress' or 'dijkstra', got {truth!r}")
        if obs not in ("vector", "pixels", "graph"):
            raise ValueError(f"obs must be 'vector', 'pixels' or 'graph', got {obs!r}")
        if isinstance(pixel_scale, bool) or not isinstance(pixel_scale, int | np.integer) or pixel_scale < 1:
            raise ValueError(f"pixel_scale must be an int >= 1 (pixels a cell), got {pixel_scale!r}")
        self.truth = truth
        self.max_steps = max_steps
        self.render_mode = render_mode
        self.cell_pixels = cell_pixels
        self.layout = layout
        self.rooms = four_rooms_layout(layout)
        self.walls = self.rooms.walls()
        self.goal = self.rooms.goal
        self.start = self.rooms.start
        self.dist = bfs_distances(self.walls, self.goal)
        self.d_max = int(self.dist.max())
        self.obs_kind = obs
        self.pixel_scale = int(pixel_scale)
        if obs == "pixels":
            side = SIZE * self.pixel_scale
            self.observation_space = spaces.Box(0, 255, shape=(side, side, 3), dtype=np.uint8)
            # The map without the agent, drawn once: a step's picture is a copy with the agent's cell painted.
            self._background = draw_four_rooms(self.walls, self.goal, None, self.pixel_scale)
        elif obs == "graph":
            self._graph = laplacian_features(self.walls)
            self.observation_space = spaces.Box(-1.0, 1.0, shape=(4 + GRAPH_FEATURES,), dtype=np.float32)
        else:
            self.observation_space = spaces.Box(0.0, 1.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Discrete(4)
        self._pos = self.start
        self._steps = 0

    def free_cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Every free cell, (n, 2) int64 in row order, and the observation an agent there sees: (n, 4) float32,
        or (n, *observation_space.shape) uint8 for ``obs="pixels"``."""
        cells = np.argwhere(~self.walls)
        if self.obs_kind == "pixels":
            return cells, np.stack([self._pixels((int(r), int(c))) for r, c in cells])
        obs = np.concatenate([cells, np.tile(self.goal, (len(cells), 1))], axis=1).astype(np.float32) / SIZE
        if self.obs_kind == "graph":
            obs = np.concatenate([obs, self._graph[cells[:, 0], cells[:, 1]]], axis=1)
        return cells, obs

    def _obs(self) -> np.ndarray:
        if self.obs_kind == "pixels":
            return self._pixels(self._pos)
        vec = np.array([*self._pos, *self.goal], dtype=np.float32) / SIZE
        if self.obs_kind == "graph":
            return np.concatenate([vec, self._graph[self._pos]])
        return vec

    def _pixels(self, cell: Cell) -> np.ndarray:
        """The pixel observation of the agent at ``cell``: the map's picture with that cell painted."""
        img = self._background.copy()
        k = self.pixel_scale
        img[cell[0] * k : (cell[0] + 1) * k, cell[1] * k : (cell[1] + 1) * k] = AGENT_RGB
        return img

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
    walls: np.ndarray, goal: tuple[int, int], agent: tuple[int, int] | None, cell_pixels: int = 8
) -> np.ndarray:
    """An RGB frame of the map: (rows * cell_pixels, cols * cell_pixels, 3) uint8 (no agent where None)."""
    img = np.full((*walls.shape, 3), 245, dtype=np.uint8)
    img[walls] = (60, 60, 70)
    img[goal] = (40, 170, 60)
    if agent is not None:
        img[agent] = AGENT_RGB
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
    """Registers ``FourRooms-v0`` (also reachable from any process as ``experiments:FourRooms-v0``); its
    keyword arguments are ``FourRoomsEnv``'s, ``gym.make("FourRooms-v0", layout=7)`` say."""
    if "FourRooms-v0" not in gym.registry:
        gym.register(id="FourRooms-v0", entry_point="experiments.envs:FourRoomsEnv")


def random_walk_windows(
    n: int,
    window_len: int = 10,
    seed: int = 0,
    truth: Truth = "progress",
    layout: int = 0,
    obs: ObsKind = "vector",
) -> list[Any]:
    """``n`` windows of uniformly random moves, each from a random free cell of four rooms' ``layout``.

    Cut by the same ``WindowBuffer`` a training run uses, with truth and render states: data for tests,
    benchmarks and offline fits that covers the whole map. ``obs="pixels"``: of the pixel observation
    (``FourRoomsEnv``'s, its default ``pixel_scale``), the same moves as the vector windows of one seed.
    """
    from rp_callback.window import WindowBuffer

    env = FourRoomsEnv(truth=truth, layout=layout, obs=obs)
    gen = np.random.default_rng(seed)
    free = np.argwhere(~env.walls)
    buf = WindowBuffer(1, window_len)
    out: list[Any] = []
    while len(out) < n:
        env.reset(seed=int(gen.integers(1 << 30)))
        env._pos = tuple(int(v) for v in free[gen.integers(len(free))])  # type: ignore[assignment]
        o = env._obs()
        for _ in range(window_len):
            a = int(gen.integers(4))
            nxt, _, term, trunc, info = env.step(a)
            done = term or trunc
            if done:
                info = dict(info, terminal_observation=nxt)
            out += buf.add(
                o[None], np.array([a]), nxt[None], np.array([done]), [info], truth_key="dense_reward"
            )
            o = nxt
            if done:
                break
    return out[:n]
