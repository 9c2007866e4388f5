"""Render states -> frames -> a looping GIF, in the web process (the trainer never renders).

A window records one small render state per step (four rooms: the agent cell ``(row, col)`` after the step).
A ``RendererEntry`` turns the render states of a window's real steps into GIF bytes, one frame per step; for
four rooms, ``FourRoomsRenderer`` draws palette-indexed frames and ``encode_gif`` writes them with imageio.
Entries are looked up in a ``RendererRegistry`` by env id, or, where the trainer stored no env id (a ``VecEnv``
has no spec), by what the render states look like. Another env plugs in with ``register``, e.g.::

    registry.register("SparseHopper-v0", RendererEntry("hopper-320x240", "the Hopper, slowed down",
                                                       gif=hopper_gif, accepts=lambda s: s.shape[1:] == (12,)))
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import imageio.v3 as iio
import numpy as np

from experiments.envs import GOAL, four_rooms_walls


class NoRendererError(LookupError):
    """A window that cannot be replayed: no render states, or no renderer for its env."""


@dataclass(frozen=True)
class Clip:
    """Frames ready to encode.

    Attributes:
        frames: (n, H, W) uint8 indices into ``palette``; one frame per real step of the window.
        palette: (k, 3) uint8 RGB colours, k <= 256.
    """

    frames: np.ndarray
    palette: np.ndarray


@dataclass(frozen=True)
class RendererEntry:
    """A registered renderer.

    Attributes:
        name: names the renderer and its playback settings; part of the GIF cache key, so change it when the
            output changes.
        legend: one line telling a person what the GIF shows.
        gif: (n, k) render states of the window's real steps -> GIF bytes with n frames, looping.
        accepts: where the env id is unknown, whether these states are this renderer's.
    """

    name: str
    legend: str
    gif: Callable[[np.ndarray], bytes]
    accepts: Callable[[np.ndarray], bool] | None = None


@dataclass
class RendererRegistry:
    """Renderers by env id; ``register`` another (e.g. a MuJoCo Hopper renderer) to replay a new env."""

    entries: dict[str, RendererEntry] = field(default_factory=dict)

    def register(self, env_id: str, entry: RendererEntry) -> None:
        """Adds (or replaces) the renderer for ``env_id``."""
        self.entries[env_id] = entry

    def find(self, env_id: str, states: np.ndarray) -> RendererEntry:
        """The renderer for ``env_id`` (a ``module:`` prefix is ignored), else the first that accepts ``states``.

        Raises:
            NoRendererError: no renderer fits.
        """
        key = env_id.rsplit(":", 1)[-1]
        if key in self.entries:
            return self.entries[key]
        for entry in self.entries.values():
            if entry.accepts is not None and entry.accepts(states):
                return entry
        raise NoRendererError(
            f"no renderer for env {env_id!r} with render states of shape {states.shape}; "
            f"registered: {sorted(self.entries)}"
        )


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


@dataclass(frozen=True)
class FourRoomsRenderer:
    """Draws the four-rooms map, the window's trail so far and the agent, plus a progress bar under the map.

    The bar grows by one step per frame, so no two frames are identical (a GIF encoder would merge them and
    the GIF would have fewer frames than the window has steps).

    Args:
        cell_pixels: side of one grid cell in pixels.
    """

    cell_pixels: int = 16
    walls: np.ndarray = field(default_factory=four_rooms_walls)
    goal: tuple[int, int] = GOAL

    def __call__(self, states: np.ndarray) -> Clip:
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
        n = len(cells)
        frames = np.empty((n, rows * self.cell_pixels + bar_h, width), dtype=np.uint8)
        goal = tuple(self.goal)
        for i, (r, c) in enumerate(cells):
            grid = base.copy()
            grid[r, c] = AGENT
            frames[i, : rows * self.cell_pixels] = np.kron(grid, block)
            frames[i, rows * self.cell_pixels :] = BAR_BG
            frames[i, rows * self.cell_pixels :, : round((i + 1) * width / n)] = BAR_FG
            if (r, c) != goal:
                base[r, c] = TRAIL  # later frames show this cell faintly
        return Clip(frames=frames, palette=FOUR_ROOMS_PALETTE)


def _looks_like_grid_cells(states: np.ndarray) -> bool:
    return states.ndim == 2 and states.shape[1] == 2 and np.issubdtype(states.dtype, np.integer)


@dataclass(frozen=True)
class FourRoomsGif:
    """Four-rooms render states -> GIF bytes: ``FourRoomsRenderer`` frames, ``frame_ms`` a step."""

    cell_pixels: int = 16
    frame_ms: int = 300
    last_frame_ms: int = 1200

    def __call__(self, states: np.ndarray) -> bytes:
        return encode_gif(FourRoomsRenderer(self.cell_pixels)(states), self.frame_ms, self.last_frame_ms)


def default_renderers(
    cell_pixels: int = 16, frame_ms: int = 300, last_frame_ms: int = 1200
) -> RendererRegistry:
    """The registry with every renderer this package ships (four rooms).

    Args:
        cell_pixels: four rooms: pixels per grid cell.
        frame_ms: milliseconds per step.
        last_frame_ms: pause on the last step, before the GIF loops.
    """
    registry = RendererRegistry()
    registry.register(
        "FourRooms-v0",
        RendererEntry(
            name=f"four-rooms-{cell_pixels}px-{frame_ms}ms-{last_frame_ms}ms",
            legend="red: the agent; pink: where it went in this clip; green: the goal; dark: walls. "
            "The blue bar shows how far the clip has played.",
            gif=FourRoomsGif(cell_pixels, frame_ms, last_frame_ms),
            accepts=_looks_like_grid_cells,
        ),
    )
    registry.register(
        "SparseHopper-v0",
        RendererEntry(
            name="hopper-320x240-cheap-v1",
            legend="The Hopper, slowed down so the window lasts about a second; the camera is fixed, so "
            "forward progress shows as the body moving across the floor.",
            gif=_hopper_gif,
            accepts=lambda s: s.ndim == 2 and s.shape[1] == 12 and np.issubdtype(s.dtype, np.floating),
        ),
    )
    return registry


def _hopper_gif(states: np.ndarray) -> bytes:
    from labeller.render_hopper import hopper_gif  # mujoco is imported only when a Hopper window is shown

    return hopper_gif(states)


def encode_gif(clip: Clip, frame_ms: int = 250, last_frame_ms: int = 1000) -> bytes:
    """A GIF that loops forever, ``frame_ms`` per frame and a longer pause on the last one.

    Palette frames are written as they are (no quantisation, no frame optimisation), which keeps a
    four-rooms window to a few milliseconds.
    """
    n = len(clip.frames)
    if n == 0:
        raise NoRendererError("a window with no real steps has nothing to replay")
    durations = [frame_ms] * (n - 1) + [last_frame_ms]
    return iio.imwrite(
        "<bytes>",
        clip.frames,
        extension=".gif",
        mode="P",
        palette=clip.palette.astype(np.uint8).tobytes(),
        duration=durations,
        loop=0,
        optimize=False,
    )


def real_states(render_states: np.ndarray | None, mask: np.ndarray) -> np.ndarray:
    """The render states of a window's real steps, (length, k); padding (mask False) is dropped.

    Raises:
        NoRendererError: the window recorded no render states.
    """
    if render_states is None:
        raise NoRendererError("the window has no render states (its env put no info['render_state'])")
    return np.asarray(render_states)[np.asarray(mask, dtype=bool)]
