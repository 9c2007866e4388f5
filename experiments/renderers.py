"""The study envs' renderers, registered the way a user's are: ``python -m webui --renderer
experiments.renderers:register``.

Importing this module imports ``experiments``, which registers ``FourRooms-v0`` and ``SparseHopper-v0`` with
gymnasium in the web process too.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import experiments  # noqa: F401  (registers the study envs)
from experiments.envs import GOAL, four_rooms_walls
from labeller.render import Clip, NoRendererError, Rendered, RenderRequest
from labeller.renderers import RendererRegistry

# Palette indices of the four-rooms frames.
FLOOR, WALL, GOAL_CELL, AGENT, TRAIL, BAR_BG, BAR_FG = range(7)
FOUR_ROOMS_PALETTE = np.array(
    [
        (245, 245, 245),  # floor
        (60, 60, 70),  # wall
        (40, 170, 60),  # goal
        (220, 50, 40),  # agent
        (246, 196, 188),  # where the agent has been in this window
        (215, 215, 222),  # progress bar, empty
        (90, 110, 200),  # progress bar, played
    ],
    dtype=np.uint8,
)
FOUR_ROOMS_LEGEND = (
    "red: the agent; pink: where it went in this clip; green: the goal; dark: walls. "
    "The blue bar shows how far the clip has played."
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
    """

    cell_pixels: int = 16
    walls: np.ndarray = field(default_factory=four_rooms_walls)
    goal: tuple[int, int] = GOAL

    def __call__(self, states: np.ndarray, n_context: int = 0) -> Clip:
        """Frames for (n, 2) agent cells: frame i shows the agent in the cell recorded at step i."""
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
        for i, (r, c) in enumerate(cells):
            grid = (base if i >= n_context else np.where(base == TRAIL, FLOOR, base)).copy()
            grid[r, c] = AGENT
            frames[i, : rows * self.cell_pixels] = np.kron(grid, block)
            frames[i, rows * self.cell_pixels :] = BAR_BG
            played = max(0, i - n_context + 1)
            frames[i, rows * self.cell_pixels :, : round(played * width / max(n, 1))] = BAR_FG
            if (r, c) != goal and i >= n_context:
                base[r, c] = TRAIL  # later frames show this cell faintly
        return Clip(frames=frames, palette=FOUR_ROOMS_PALETTE)


@dataclass(frozen=True)
class FourRooms:
    """Four-rooms windows: the agent cell ``(row, col)`` after each step, ``info["render_state"]``."""

    cell_pixels: int = 16

    @property
    def name(self) -> str:
        return f"four-rooms-{self.cell_pixels}px-v2"

    def __call__(self, request: RenderRequest) -> Rendered:
        assert request.states is not None
        context = np.zeros((0, 2), dtype=np.int64) if request.context is None else request.context
        clip = FourRoomsRenderer(self.cell_pixels)(np.concatenate([context, request.states]), len(context))
        return Rendered(FOUR_ROOMS_LEGEND, frames=clip, context_frames=len(context), progress_bar=False)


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
