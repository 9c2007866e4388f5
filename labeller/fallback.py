"""Windows with no state to restore: the frames the trainer recorded, the observations themselves where they are
images, or else a plot of the observations, so that no window is ever unscoreable."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from labeller.render import Clip, Rendered, RenderRequest
from rp_callback.capture import FRAME_PALETTE

PLOT_W, PLOT_H = 320, 240
MAX_LINES = 8
# Plot palette: background, axes, cursor, then one colour per line.
PLOT_PALETTE = np.array(
    [
        (255, 255, 255),
        (200, 200, 205),
        (235, 235, 240),
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (90, 90, 90),
    ],
    dtype=np.uint8,
)
BG, AXIS, CURSOR, LINE0 = 0, 1, 2, 3


class Frames:
    """Recorded frames (``rp_callback.capture``, kind ``"frames"``): (n, h, w) indices into ``FRAME_PALETTE``.

    Args:
        scale: each recorded pixel is drawn as ``scale`` x ``scale`` pixels.
    """

    def __init__(self, scale: int = 2) -> None:
        self.scale = scale
        self.name = f"recorded-frames-x{scale}-v1"

    def __call__(self, request: RenderRequest) -> Rendered:
        assert request.states is not None
        parts = [request.states] if request.context is None else [request.context, request.states]
        idx = np.concatenate([np.asarray(p) for p in parts])
        if idx.ndim != 3 or idx.dtype != np.uint8:
            raise ValueError(
                f"recorded frames must be (n, h, w) uint8 palette indices, got {idx.dtype} {idx.shape}"
            )
        rgb = FRAME_PALETTE[idx]
        if self.scale > 1:
            rgb = rgb.repeat(self.scale, axis=1).repeat(self.scale, axis=2)
        n_context = 0 if request.context is None else len(request.context)
        return Rendered(
            legend="Frames the trainer recorded from the env's render(), shrunk: each shows the state its step "
            "started from.",
            frames=rgb,
            context_frames=n_context,
        )


class ObservationFrames:
    """Image observations (an Atari game through SB3's wrappers, a camera) are themselves the picture: the
    window replayed from its own observations, enlarged.

    Each observation is (H, W, C) or (C, H, W), told apart as SB3 does (the smallest dimension is the
    channels), uint8 or float in [0, 1]. Its picture is the newest frame of a stack (``VecFrameStack`` puts
    it last): RGB when the channels are a multiple of 3 (the last three), grey otherwise (the last one), so
    a stack of exactly 3 grey frames is drawn as one colour picture.

    The first frame is the observation the window starts from (faded, like the steps before a window), then
    one frame per step: the observation it led to.

    Args:
        min_side: each frame is enlarged by a whole factor until its shorter side is at least this many pixels.
    """

    def __init__(self, min_side: int = 320) -> None:
        self.min_side = min_side
        self.name = f"observation-frames-{min_side}-v1"

    def __call__(self, request: RenderRequest) -> Rendered:
        obs, nxt = np.asarray(request.obs), np.asarray(request.next_obs)
        if not len(obs):
            raise ValueError("a window with no real steps has nothing to show")
        frames = observation_pictures(np.concatenate([obs[:1], nxt]))
        scale = max(1, -(-self.min_side // min(frames.shape[1:3])))
        if scale > 1:
            frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
        return Rendered(
            legend="The agent's own observations, enlarged (the newest frame of each stacked observation): "
            "the faded first frame is where the window starts.",
            frames=frames,
            context_frames=1,
        )


def observation_pictures(obs: np.ndarray) -> np.ndarray:
    """(n, H, W, C) or (n, C, H, W) image observations -> (n, H, W, 3) uint8 RGB: the newest frame of each."""
    if obs.ndim != 4:
        raise ValueError(f"image observations are (n, H, W, C) or (n, C, H, W), got shape {obs.shape}")
    if int(np.argmin(obs.shape[1:])) == 0:  # channels first, as VecTransposeImage makes them
        obs = obs.transpose(0, 2, 3, 1)
    channels = obs.shape[-1]
    picture = obs[..., -3:] if channels % 3 == 0 else obs[..., -1:].repeat(3, axis=-1)
    if picture.dtype != np.uint8:
        values = np.nan_to_num(np.asarray(picture, dtype=np.float64))
        if values.max(initial=0.0) <= 1.0:  # a float image in [0, 1]
            values = values * 255.0
        picture = np.clip(np.rint(values), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(picture)


class ObservationPlot:
    """A window with no render states: each observation value over the window as a line, with a cursor that
    moves one step per frame."""

    name = "observation-plot-320x240-v1"

    def __call__(self, request: RenderRequest) -> Rendered:
        obs = np.asarray(request.obs, dtype=np.float64).reshape(len(request.obs), -1)
        nxt = np.asarray(request.next_obs, dtype=np.float64).reshape(len(request.next_obs), -1)
        if not len(obs):
            raise ValueError("a window with no real steps has nothing to plot")
        traj = np.concatenate([obs, nxt[-1:]])  # the n + 1 observations the window passes through
        traj = np.where(np.isfinite(traj), traj, np.nan)
        spread = np.nan_to_num(np.nanmax(traj, 0) - np.nanmin(traj, 0))
        dims = (
            np.argsort(-spread, kind="stable")[:MAX_LINES]
            if traj.shape[1] > MAX_LINES
            else np.arange(traj.shape[1])
        )
        dims = np.sort(dims)
        clip = plot_clip(traj[:, dims], [f"obs[{d}]" for d in dims])
        shown = (
            ""
            if len(dims) == traj.shape[1]
            else f" {len(dims)} of {traj.shape[1]} values, those that change most."
        )
        return Rendered(
            legend="No picture of this env: each line is one observation value over the window, scaled to its own "
            "range; the shaded bar marks the step." + shown,
            frames=clip,
        )


def plot_clip(traj: np.ndarray, names: list[str]) -> Clip:
    """(n + 1, d) values -> n palette frames: every line drawn, frame i shading step i (from value i to i + 1)."""
    n, d = len(traj) - 1, traj.shape[1]
    left, right, top, bottom = 8, PLOT_W - 64, 8, PLOT_H - 14
    xs = left + (right - left) * np.arange(n + 1) / max(n, 1)
    lo, hi = np.nanmin(traj, 0), np.nanmax(traj, 0)
    span = np.where(hi - lo > 1e-12, hi - lo, 1.0)
    ys = bottom - (bottom - top) * np.nan_to_num((traj - lo) / span, nan=0.5)
    ys = np.where(hi - lo > 1e-12, ys, (top + bottom) / 2)  # a constant value is a flat line in the middle
    frames = np.empty((n, PLOT_H, PLOT_W), dtype=np.uint8)
    for i in range(n):
        im = Image.new("P", (PLOT_W, PLOT_H), BG)
        draw = ImageDraw.Draw(im)
        draw.rectangle([xs[i], top, xs[i + 1], bottom], fill=CURSOR)
        draw.line([(left, bottom), (right, bottom)], fill=AXIS)
        for j in range(d):
            colour = LINE0 + j % (len(PLOT_PALETTE) - LINE0)
            draw.line(list(zip(xs.tolist(), ys[:, j].tolist(), strict=True)), fill=colour, width=2)
            draw.ellipse([xs[i + 1] - 3, ys[i + 1, j] - 3, xs[i + 1] + 3, ys[i + 1, j] + 3], fill=colour)
            draw.text((right + 6, top + j * 14), names[j], fill=colour)
        draw.text((left, bottom + 1), f"step {i + 1} of {n}", fill=LINE0 + len(PLOT_PALETTE) - LINE0 - 1)
        frames[i] = np.asarray(im)
    return Clip(frames, PLOT_PALETTE)
