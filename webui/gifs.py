"""Each window's replay GIF: built by its renderer on first request, then kept in the queue's database, so
every web worker serves the one GIF built once.

Also what the page shows about a window (``view``), read through the queue's API (``window_meta``,
``run_config``) like everything else the page reads.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from labeller.render import NoRendererError, RenderRequest, draw_gif, real_states
from labeller.renderers import Renderer, RendererRegistry
from rp_callback.capture import ENV
from rp_callback.queue import FeedbackQueue, UnknownWindowError, WindowMeta


@dataclass(frozen=True)
class WindowView:
    """What the page needs to show a window (never its true return)."""

    id: int
    run_id: int
    run: str
    length: int
    lease_expires: float | None
    legend: str
    task: str | None
    episode_step: int | None
    episode_end: bool | None
    context_frames: int


@dataclass(frozen=True)
class _Built:
    gif: bytes
    legend: str
    context_frames: int


class GifStore:
    """Gets a window's GIF from the ``gifs`` table, or renders, encodes and stores it.

    A cached GIF is used only if it was built by the same renderer with the same playback (``key``: the
    renderer's name and the frame timings), so changing ``--frame-ms`` or a renderer rebuilds GIFs as they are
    asked for. The most recent GIFs are also kept in memory, so a cached GIF is served without touching the
    database. A window that cannot be shown is remembered with the reason (``failed``) until the process
    restarts, so the page does not offer it again; the window itself stays in the queue as it was.

    Args:
        queue: the queue the windows are in; the cache lives in the same file.
        renderers: how to draw each window (``labeller.renderers``).
        frame_ms, last_frame_ms: playback where a renderer gives frames and no timing of its own.
        memory_items: how many GIFs to keep in memory as well (0: none).
        write_lock: taken around the cache write (the app's writes to the queue go one at a time).
    """

    def __init__(
        self,
        queue: FeedbackQueue,
        renderers: RendererRegistry,
        frame_ms: int = 300,
        last_frame_ms: int = 1200,
        memory_items: int = 512,
        write_lock: threading.Lock | None = None,
    ) -> None:
        self.queue = queue
        self.renderers = renderers
        self.frame_ms, self.last_frame_ms = frame_ms, last_frame_ms
        self.memory_items = memory_items
        self.failed: dict[int, str] = {}
        self._memory: OrderedDict[int, _Built] = OrderedDict()
        self._configs: dict[int, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._write_lock = write_lock or threading.Lock()

    def key(self, renderer: Renderer) -> str:
        """The cache key of GIFs that ``renderer`` builds with this store's playback."""
        return f"{renderer.name}@{self.frame_ms}/{self.last_frame_ms}ms"

    def in_memory(self, window_id: int) -> bytes | None:
        """The GIF if it is in memory, else None; never does I/O (safe on the event loop)."""
        with self._lock:
            built = self._memory.get(window_id)
            if built is not None:
                self._memory.move_to_end(window_id)
            return None if built is None else built.gif

    def gif(self, window_id: int) -> bytes:
        """The GIF bytes for a window, looping: the steps before it (faded) where recorded, then one frame per
        real step.

        Raises:
            UnknownWindowError: no such window.
            NoRendererError: the window cannot be shown; the message says why and how to fix it.
        """
        return self._get(window_id)[1].gif

    def view(self, window_id: int) -> WindowView:
        """What the page shows about a window; its GIF is built (or found) first, so a window that cannot be
        shown is known before it is offered.

        Raises:
            UnknownWindowError: no such window.
            NoRendererError: the window cannot be shown.
        """
        meta, built = self._get(window_id)
        task = self._config(meta.run_id).get("task")
        return WindowView(
            id=window_id,
            run_id=meta.run_id,
            run=meta.run,
            length=meta.length,
            lease_expires=meta.lease_expires,
            legend=built.legend,
            task=str(task) if task else None,
            episode_step=meta.episode_step,
            episode_end=meta.episode_end,
            context_frames=built.context_frames,
        )

    def _get(self, window_id: int) -> tuple[WindowMeta, _Built]:
        meta = self._meta(window_id)
        failed = self.failed.get(window_id)
        if failed is not None:
            raise NoRendererError(failed)
        with self._lock:
            built = self._memory.get(window_id)
        if built is None:
            try:
                built = self._cached_or_built(window_id, meta)
            except NoRendererError as e:
                self.failed[window_id] = f"window {window_id} cannot be shown: {e}"
                raise NoRendererError(self.failed[window_id]) from e
            self._remember(window_id, built)
        return meta, built

    def _remember(self, window_id: int, built: _Built) -> None:
        if self.memory_items:
            with self._lock:
                self._memory[window_id] = built
                self._memory.move_to_end(window_id)
                while len(self._memory) > self.memory_items:
                    self._memory.popitem(last=False)

    def _meta(self, window_id: int) -> WindowMeta:
        meta = self.queue.window_meta(window_id)
        if meta is None:
            raise UnknownWindowError(f"no window with id {window_id}")
        return meta

    def _config(self, run_id: int) -> dict[str, Any]:
        """The run's stored config (its task and env spec); a run's config never changes once written."""
        if run_id not in self._configs:
            self._configs[run_id] = self.queue.run_config(run_id)
        return self._configs[run_id]

    def _cached_or_built(self, window_id: int, meta: WindowMeta) -> _Built:
        kind = meta.render_kind or ENV
        renderer = self.renderers.renderer_for(kind, meta.env_id, meta.has_render_states)
        key = self.key(renderer)
        if meta.gif_key == key:
            cached = self.queue.cached_gif(window_id, key)  # built by this worker or another
            if cached is not None:
                return _Built(cached, meta.gif_legend, meta.gif_context_frames)
        request = self._request(window_id, meta)
        after = "; the window stays in the queue"
        data, rendered = draw_gif(renderer, request, self.frame_ms, self.last_frame_ms, after)
        built = _Built(data, rendered.legend, int(rendered.context_frames))
        self._store(window_id, key, built)
        return built

    def _request(self, window_id: int, meta: WindowMeta) -> RenderRequest:
        arrays = self.queue.replay_arrays(window_id)
        mask = arrays.mask.astype(bool)
        return RenderRequest(
            states=real_states(arrays.render_states, mask),
            mask=mask,
            env_id=meta.env_id,
            env_spec=self._config(meta.run_id).get("env_spec"),
            kind=meta.render_kind or ENV,
            actions=arrays.actions[mask],
            obs=arrays.obs[mask],
            next_obs=arrays.next_obs[mask],
            context=arrays.context_states,
            episode_step=meta.episode_step,
        )

    def _store(self, window_id: int, key: str, built: _Built) -> None:
        with self._write_lock:
            self.queue.store_gif(window_id, key, built.gif, built.legend, built.context_frames)
