"""What a renderer is given and returns (``RenderRequest``, ``Rendered``, ``Renderer``; the registry and the
plug-ins are in ``labeller.renderers``), and frames -> a looping GIF, in the web process (the trainer never
renders).

Two kinds of frames: palette-indexed ``Clip`` s, written as they are (a few milliseconds a window), and RGB
frames, quantised to one shared palette. Either may start with *context* frames, the steps just before the
window, which are drawn faded so a person sees where the window begins.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import imageio.v3 as iio
import numpy as np
from PIL import Image

from rp_callback.capture import ENV

FADE = 0.55  # context frames: this share of each pixel is white
MIN_FRAME_MS = 20  # browsers play shorter GIF delays as 100 ms
BAR_PX = 4  # RGB frames: the progress bar under each frame
BAR_EMPTY, BAR_PLAYED = (215, 215, 222), (90, 110, 200)


class NoRendererError(LookupError):
    """A window that cannot be replayed; the message says why and how to fix it."""


@dataclass(frozen=True)
class Clip:
    """Frames ready to encode.

    Attributes:
        frames: (n, H, W) uint8 indices into ``palette``; one frame per step shown.
        palette: (k, 3) uint8 RGB colours, k <= 256.
    """

    frames: np.ndarray
    palette: np.ndarray


@dataclass(frozen=True)
class RenderRequest:
    """What a renderer is given: one window, as the trainer recorded it.

    Attributes:
        states: (n, ...) render states of the window's n real steps (padding dropped), or None (none recorded).
            For the env's own ``info["render_state"]`` (kind ``"env"``), row i is what step i led to.
        mask: (W,) bool, the window's real steps.
        env_id: the gymnasium id the trainer recorded ("" where its env had no spec).
        env_spec: the run's recorded env spec, ``{"id", "kwargs", ...}`` (``rp_callback.capture.env_spec``), or
            None.
        kind: what ``states`` are: ``"env"``, ``"mujoco"``, ``"classic"``, ``"frames"`` (``rp_callback.capture``).
        actions: (n, ...) the actions of the real steps.
        obs: (n, ...) the observation each real step started from.
        next_obs: (n, ...) the observation each real step led to.
        context: (c, ...) render states of the c steps just before the window in its episode, or None.
        episode_step: the window's first step within its episode, or None.
    """

    states: np.ndarray | None
    mask: np.ndarray
    env_id: str
    env_spec: dict[str, Any] | None = None
    kind: str = ENV
    actions: np.ndarray = field(default_factory=lambda: np.zeros(0))
    obs: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    next_obs: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    context: np.ndarray | None = None
    episode_step: int | None = None


@dataclass(frozen=True)
class Rendered:
    """What a renderer returns: GIF bytes, or frames for the page to encode, and what the picture shows.

    Attributes:
        legend: one line for the person scoring: what the picture shows.
        gif: finished GIF bytes (then ``frames`` is ignored).
        frames: a palette ``Clip``, or (H, W, 3) uint8 RGB frames: first the ``context_frames`` frames of the
            steps before the window (the page fades them), then one frame per step of the window.
        frame_ms: milliseconds per frame; None: the page's ``--frame-ms``.
        context_frames: how many leading frames show the steps before the window.
        progress_bar: draw a bar under ``frames`` that shows how far the window has played (it also keeps
            every frame distinct: a GIF encoder merges identical frames); off for frames with their own.
    """

    legend: str
    gif: bytes | None = None
    frames: Clip | Sequence[np.ndarray] | np.ndarray | None = None
    frame_ms: int | None = None
    context_frames: int = 0
    progress_bar: bool = True

    def to_gif(self, frame_ms: int, last_frame_ms: int) -> bytes:
        """The GIF bytes: ``gif`` as given, or ``frames`` encoded with their context faded.

        Raises:
            NoRendererError: neither GIF bytes nor frames.
        """
        if self.gif is not None:
            if not self.gif.startswith(b"GIF8"):
                raise NoRendererError("the renderer returned bytes that are not a GIF")
            return self.gif
        ms = self.frame_ms or frame_ms
        if isinstance(self.frames, Clip):
            clip = with_bar(self.frames, self.context_frames) if self.progress_bar else self.frames
            return encode_gif(fade_clip(clip, self.context_frames), ms, last_frame_ms)
        if self.frames is None or not len(self.frames):
            raise NoRendererError("the renderer returned neither GIF bytes nor frames")
        return encode_rgb(self.frames, ms, last_frame_ms, self.context_frames, self.progress_bar)


class Renderer(Protocol):
    """Draws windows: ``name`` names it and its settings (the GIF cache key); called with one window."""

    name: str

    def __call__(self, request: RenderRequest) -> Rendered: ...


def draw_gif(
    renderer: Renderer, request: RenderRequest, frame_ms: int, last_frame_ms: int, after: str = ""
) -> tuple[bytes, Rendered]:
    """``renderer``'s GIF of ``request`` and what it returned.

    Raises:
        NoRendererError: the renderer cannot draw it, or it has a bug (it raised, or returned something that
            is not a ``Rendered``): a plug-in's bug costs one picture, not the page. ``after`` ends the message.
    """
    try:
        rendered = renderer(request)
        if not isinstance(rendered, Rendered):
            raise TypeError(f"it returned {type(rendered).__name__}, not labeller.renderers.Rendered")
        return rendered.to_gif(frame_ms, last_frame_ms), rendered
    except NoRendererError:
        raise
    except Exception as e:
        raise NoRendererError(
            f"renderer {renderer.name!r} for env {request.env_id!r} failed: {e!r}; fix the renderer (or its "
            f"plug-in) and restart the page{after}"
        ) from e


def durations(n: int, frame_ms: int, last_frame_ms: int) -> list[int]:
    """Per-frame GIF delays: ``frame_ms`` each, the last one held ``last_frame_ms`` (at least ``frame_ms``)."""
    return [frame_ms] * (n - 1) + [max(frame_ms, last_frame_ms)]


def bar_widths(n: int, n_context: int, width: int) -> list[int]:
    """Pixels of the progress bar played at each frame: none in the context, full at the last frame."""
    return [round(max(0, i - n_context + 1) * width / max(n - n_context, 1)) for i in range(n)]


def with_bar(clip: Clip, n_context: int = 0) -> Clip:
    """The clip with a progress bar under each frame, in two colours added to its palette (where they fit)."""
    k = len(clip.palette)
    if k + 2 > 128:  # the faded copy of the palette must still fit in 256 colours
        return clip
    n, h, w = clip.frames.shape
    frames = np.empty((n, h + BAR_PX, w), dtype=np.uint8)
    frames[:, :h] = clip.frames
    frames[:, h:] = k
    for i, played in enumerate(bar_widths(n, n_context, w)):
        frames[i, h:, :played] = k + 1
    return Clip(frames, np.concatenate([clip.palette, np.array([BAR_EMPTY, BAR_PLAYED], dtype=np.uint8)]))


def fade_clip(clip: Clip, n_context: int) -> Clip:
    """The clip with its first ``n_context`` frames drawn in faded copies of its colours."""
    k = len(clip.palette)
    if not n_context or 2 * k > 256:
        return clip
    faded = (clip.palette.astype(np.float64) * (1 - FADE) + 255 * FADE).astype(np.uint8)
    frames = clip.frames.copy()
    frames[:n_context] += k
    return Clip(frames, np.concatenate([clip.palette, faded]))


def encode_gif(clip: Clip, frame_ms: int = 250, last_frame_ms: int = 1000) -> bytes:
    """A GIF that loops forever, ``frame_ms`` per frame and a longer pause on the last one.

    Palette frames are written as they are (no quantisation, no frame optimisation), which keeps a
    four-rooms window to a few milliseconds.
    """
    n = len(clip.frames)
    if n == 0:
        raise NoRendererError("a window with no real steps has nothing to replay")
    return iio.imwrite(
        "<bytes>",
        clip.frames,
        extension=".gif",
        mode="P",
        palette=clip.palette.astype(np.uint8).tobytes(),
        duration=durations(n, frame_ms, last_frame_ms),
        loop=0,
        optimize=False,
    )


def encode_rgb(
    frames: Sequence[np.ndarray] | np.ndarray,
    frame_ms: int,
    last_frame_ms: int,
    n_context: int = 0,
    progress_bar: bool = True,
) -> bytes:
    """Looping GIF bytes from (H, W, 3) uint8 frames, the first ``n_context`` faded, each with a bar under it
    that shows how far the window has played.

    The bar also keeps every frame distinct: a GIF encoder merges identical frames, and the GIF would have
    fewer frames than the window has steps. All frames share one 64-colour palette, made once for all of them.
    """
    n = len(frames)
    if n == 0:
        raise NoRendererError("a window with no real steps has nothing to replay")
    rgb = [np.asarray(f, dtype=np.uint8)[..., :3] for f in frames]
    h, w = rgb[0].shape[:2]
    if any(f.shape[:2] != (h, w) for f in rgb):
        raise NoRendererError(f"frames of different sizes: {sorted({f.shape for f in rgb})}")
    bar = BAR_PX if progress_bar else 0
    strip = np.empty((n, h + bar, w, 3), dtype=np.uint8)
    for i, (f, played) in enumerate(zip(rgb, bar_widths(n, n_context, w), strict=True)):
        strip[i, :h] = f
        strip[i, h:] = BAR_EMPTY
        strip[i, h:, :played] = BAR_PLAYED
    if n_context:
        strip[:n_context] = (strip[:n_context].astype(np.float32) * (1 - FADE) + 255 * FADE).astype(np.uint8)
    h = h + bar
    strip = strip.reshape(n * h, w, 3)
    # The palette from every 4th row and column (a sixteenth of the pixels), then every pixel mapped to it:
    # a third of the time of quantising the whole strip.
    sample = Image.fromarray(np.ascontiguousarray(strip[::4, ::4]))
    palette_image = sample.quantize(colors=64, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    quant = Image.fromarray(strip).quantize(palette=palette_image, dither=Image.Dither.NONE)
    idx, palette = np.asarray(quant), quant.getpalette()
    assert palette is not None  # a quantised image always has one
    images = []
    for i in range(n):
        im = Image.fromarray(idx[i * h : (i + 1) * h])
        im.putpalette(palette)
        images.append(im)
    buf = io.BytesIO()
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=durations(n, frame_ms, last_frame_ms),
        loop=0,
        optimize=False,  # the palette is already the frames' own
    )
    return buf.getvalue()


def slow_motion_ms(step_seconds: float, n_frames: int, min_window_seconds: float = 1.0) -> int:
    """Per-frame delay in ms: real time or slower, so ``n_frames`` play at least ``min_window_seconds``."""
    ms = max(step_seconds * 1000.0, 1000.0 * min_window_seconds / max(n_frames, 1), MIN_FRAME_MS)
    return int(10 * round(ms / 10))  # GIF delays are in hundredths of a second


def real_states(render_states: np.ndarray | None, mask: np.ndarray) -> np.ndarray | None:
    """The render states of a window's real steps, (length, ...); padding (mask False) is dropped."""
    if render_states is None:
        return None
    return np.asarray(render_states)[np.asarray(mask, dtype=bool)]
