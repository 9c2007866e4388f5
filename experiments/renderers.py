"""The study envs' renderers, registered the way a user's are: ``python -m webui --renderer
experiments.renderers:register``.

Importing this module imports ``experiments``, which registers ``FourRooms-v0`` and ``SparseHopper-v0`` with
gymnasium in the web process too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import experiments  # noqa: F401  (registers the study envs)
from experiments.envs import GOAL, SIZE, four_rooms_layout, four_rooms_walls
from labeller.render import Clip, NoRendererError, Rendered, RenderRequest
from labeller.renderers import RendererRegistry

# Palette indices of the four-rooms frames; the trail has TRAIL_SHADES shades, oldest first.
FLOOR, WALL, GOAL_CELL, AGENT, BUMP, START, BAR_BG, BAR_FG = range(8)
TRAIL_SHADES = 4
TRAIL = 8  # the first trail shade (the oldest cells); TRAIL + TRAIL_SHADES - 1 the newest
FOUR_ROOMS_PALETTE = np.array(
    [
        (245, 245, 245),  # floor
        (60, 60, 70),  # wall
        (40, 170, 60),  # goal
        (220, 50, 40),  # agent
        (245, 150, 20),  # agent, on a step that did not move it (a bump into a wall)
        (120, 120, 220),  # where the window started
        (215, 215, 222),  # progress bar, empty
        (90, 110, 200),  # progress bar, played
        (250, 228, 224),  # trail: visited early in the window ...
        (245, 200, 192),
        (238, 168, 156),
        (230, 135, 120),  # ... visited just now
    ],
    dtype=np.uint8,
)
FOUR_ROOMS_LEGEND = (
    "The first frame is where the window starts. Red: the agent (orange on a step that bumped into a wall); "
    "the trail is darker where it went more recently; blue: where it started; green: the goal; dark: "
    "walls. The blue bar shows how far the clip has played."
)
HOPPER_LEGEND = (
    "The Hopper, slowed down so the window lasts about a second; the camera is fixed, so forward progress "
    "shows as the body moving across the floor."
)


@dataclass(frozen=True)
class FourRoomsRenderer:
    """Draws the four-rooms map, the window's trail so far and the agent, plus a progress bar under the map.

    The bar grows by one step per frame, so no two frames are identical (a GIF encoder would merge them and
    the GIF would have fewer frames than the window has steps). Context frames (the steps before the window)
    leave no trail and an empty bar.

    Args:
        cell_pixels: side of one grid cell in pixels.
        walls: (rows, cols) bool, True where a wall is (default: the report's map).
        goal: the goal cell.
    """

    cell_pixels: int = 16
    walls: np.ndarray = field(default_factory=four_rooms_walls)
    goal: tuple[int, int] = GOAL

    @classmethod
    def for_layout(cls, layout: int, cell_pixels: int = 16) -> FourRoomsRenderer:
        """The renderer of one layout's map (``experiments.envs.four_rooms_layout``)."""
        rooms = four_rooms_layout(layout)
        return cls(cell_pixels, rooms.walls(), rooms.goal)

    def __call__(self, states: np.ndarray, n_context: int = 0) -> Clip:
        """Frames for (n, 2) agent cells: frame i shows the agent in the cell recorded at step i.

        The first ``n_context`` cells are context (steps before the window, the last of them where it starts):
        they leave no trail and an empty bar. Within the window the trail's shade orders the cells by when
        they were visited, and a step that left the agent where it was draws it in the bump colour.
        """
        cells = np.asarray(states, dtype=np.int64).reshape(len(states), 2)
        rows, cols = self.walls.shape
        if cells.size and (cells.min() < 0 or cells[:, 0].max() >= rows or cells[:, 1].max() >= cols):
            raise NoRendererError(f"agent cells outside the {rows}x{cols} map: {cells.tolist()}")
        base = np.where(self.walls, WALL, FLOOR).astype(np.uint8)
        base[self.goal] = GOAL_CELL
        bar_h = max(4, self.cell_pixels // 2)
        width = cols * self.cell_pixels
        block = np.ones((self.cell_pixels, self.cell_pixels), dtype=np.uint8)
        n = len(cells) - n_context
        frames = np.empty((len(cells), rows * self.cell_pixels + bar_h, width), dtype=np.uint8)
        goal = tuple(self.goal)
        visited = np.full((rows, cols), -1)  # the window step at which each cell was last left
        start = tuple(cells[n_context - 1]) if n_context else None
        for i, (r, c) in enumerate(cells):
            grid = base.copy()
            if i >= n_context:
                age = np.where(visited >= 0, i - visited, -1)
                shade = (
                    TRAIL
                    + TRAIL_SHADES
                    - 1
                    - np.minimum(TRAIL_SHADES - 1, (age - 1) * TRAIL_SHADES // max(n, 1))
                )
                grid = np.where((visited >= 0) & (base == FLOOR), shade, grid).astype(np.uint8)
            if start is not None and i >= n_context and start != (r, c):
                grid[start] = START
            bumped = i > 0 and i >= n_context and (r, c) == tuple(cells[i - 1])
            grid[r, c] = BUMP if bumped else AGENT
            frames[i, : rows * self.cell_pixels] = np.kron(grid, block)
            frames[i, rows * self.cell_pixels :] = BAR_BG
            played = max(0, i - n_context + 1)
            frames[i, rows * self.cell_pixels :, : round(played * width / max(n, 1))] = BAR_FG
            if (r, c) != goal and i >= n_context - 1:
                visited[r, c] = i  # the start cell, and every cell the window goes through
        return Clip(frames=frames, palette=FOUR_ROOMS_PALETTE)


@dataclass(frozen=True)
class FourRooms:
    """Four-rooms windows: the agent cell ``(row, col)`` after each step, ``info["render_state"]``.

    The map is the run's layout, the ``layout`` keyword of its recorded env spec (0, the report's map, where
    the spec has none): a window from ``gym.make("FourRooms-v0", layout=7)`` is drawn on layout 7.
    """

    cell_pixels: int = 16

    @property
    def name(self) -> str:
        return f"four-rooms-{self.cell_pixels}px-v3"

    def __call__(self, request: RenderRequest) -> Rendered:
        """The window's frames, led by a frame of where it starts (its first observation's cell, or the last
        context step's)."""
        assert request.states is not None
        renderer = FourRoomsRenderer.for_layout(_layout(request), self.cell_pixels)
        obs = np.asarray(request.obs)
        cells = np.rint(obs * SIZE).astype(np.int64) if obs.ndim == 2 and obs.shape[1] == 4 else None
        if cells is not None and len(cells) and tuple(cells[0, 2:]) != tuple(renderer.goal):
            raise NoRendererError(  # the window's own goal is in its observation: (row, col, goal_row, goal_col) / 30
                f"the window's goal {tuple(cells[0, 2:].tolist())} is not layout {_layout(request)}'s "
                f"{renderer.goal}: record the run's layout in its env spec (gym.make('FourRooms-v0', layout=n))"
            )
        context = np.zeros((0, 2), dtype=np.int64) if request.context is None else np.asarray(request.context)
        lead = context  # the context, or else the start cell: drawn first, with no trail and an empty bar
        if not len(context) and cells is not None and len(cells):
            lead = cells[:1, :2]
        clip = renderer(np.concatenate([lead, request.states]), len(lead))
        return Rendered(FOUR_ROOMS_LEGEND, frames=clip, context_frames=len(context), progress_bar=False)


def _layout(request: RenderRequest) -> int:
    """The four-rooms layout a window's run was made with."""
    layout = ((request.env_spec or {}).get("kwargs") or {}).get("layout", 0)
    try:
        four_rooms_layout(layout)
    except ValueError as e:
        raise NoRendererError(f"the run's env spec names no four-rooms layout: {e}") from e
    return int(layout)


@dataclass(frozen=True)
class SparseHopper:
    """Sparse-Hopper windows: ``concatenate([qpos, qvel])`` after each step, drawn by ``labeller.render_hopper``."""

    name: str = "hopper-320x240-cheap-v2"

    def __call__(self, request: RenderRequest) -> Rendered:
        from labeller.render_hopper import frame_ms, hopper_frames  # mujoco is imported only when shown

        assert request.states is not None
        context = np.zeros((0, request.states.shape[1])) if request.context is None else request.context
        try:
            frames = hopper_frames(np.concatenate([context, request.states]))
        except ValueError as e:
            raise NoRendererError(str(e)) from e
        ms = frame_ms(len(request.states))
        return Rendered(legend=HOPPER_LEGEND, frames=frames, frame_ms=ms, context_frames=len(context))


def register(registry: RendererRegistry) -> None:
    """Registers the four-rooms and sparse-Hopper renderers."""
    registry.register("FourRooms-v0", FourRooms())
    registry.register("SparseHopper-v0", SparseHopper())
