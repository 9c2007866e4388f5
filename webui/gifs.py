"""Each window's replay GIF: built by its renderer on first request, then kept in the queue file.

Also what the page shows about a window (``view``), read from the same columns and the run's stored config
(its task and env spec).
"""

from __future__ import annotations

import json
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from sqlalchemy import text
from sqlalchemy.dialects.sqlite import insert

from labeller.render import NoRendererError, Rendered, RenderRequest, real_states
from labeller.renderers import Renderer, RendererRegistry
from rp_callback.capture import ENV
from rp_callback.queue import FeedbackQueue, UnknownWindowError, from_npy
from rp_callback.tables import GifRow

# Only the columns a GIF or the page needs; the window's truth is never read here.
META = text(
    "SELECT w.run_id, w.length, w.lease_expires, w.env_id, r.env_id, w.render_kind, "
    "w.render_states IS NOT NULL, w.episode_step, w.episode_end, r.name, g.key, g.legend, g.context_frames "
    "FROM windows AS w JOIN runs AS r ON r.id = w.run_id LEFT JOIN gifs AS g ON g.window_id = w.id "
    "WHERE w.id = :id"
)
ARRAYS = text(
    "SELECT render_states, mask, actions, obs, next_obs, context_states FROM windows WHERE id = :id"
)
CACHED_GIF = text("SELECT gif FROM gifs WHERE window_id = :id AND key = :key")
RUN_CONFIG = text("SELECT config_json FROM runs WHERE id = :id")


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
class _Meta:
    run_id: int
    length: int
    lease_expires: float | None
    env_id: str
    kind: str
    has_states: bool
    episode_step: int | None
    episode_end: bool | None
    run: str
    cached_key: str | None
    legend: str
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

    def _get(self, window_id: int) -> tuple[_Meta, _Built]:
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

    def _meta(self, window_id: int) -> _Meta:
        with self.queue.engine.connect() as conn:
            row = conn.execute(META, {"id": window_id}).first()
        if row is None:
            raise UnknownWindowError(f"no window with id {window_id}")
        run_id, length, lease, w_env, r_env, kind, has, ep_step, ep_end, run, key, legend, ctx = row
        return _Meta(
            run_id,
            length,
            lease,
            w_env or r_env,
            kind or ENV,
            bool(has),
            ep_step,
            None if ep_end is None else bool(ep_end),
            run,
            key,
            legend or "",
            int(ctx or 0),
        )

    def _config(self, run_id: int) -> dict[str, Any]:
        """The run's stored config (its task and env spec); a run's config never changes once written."""
        if run_id not in self._configs:
            with self.queue.engine.connect() as conn:
                raw = conn.execute(RUN_CONFIG, {"id": run_id}).scalar_one_or_none()
            try:
                self._configs[run_id] = json.loads(raw or "{}")
            except ValueError:
                self._configs[run_id] = {}
        return self._configs[run_id]

    def _cached_or_built(self, window_id: int, meta: _Meta) -> _Built:
        renderer = self.renderers.renderer_for(meta.kind, meta.env_id, meta.has_states)
        key = self.key(renderer)
        if meta.cached_key == key:
            with self.queue.engine.connect() as conn:
                cached = conn.execute(CACHED_GIF, {"id": window_id, "key": key}).scalar_one_or_none()
            if cached is not None:
                return _Built(bytes(cached), meta.legend, meta.context_frames)
        request = self._request(window_id, meta)
        try:
            rendered = renderer(request)
            if not isinstance(rendered, Rendered):
                raise TypeError(f"it returned {type(rendered).__name__}, not labeller.renderers.Rendered")
            data = rendered.to_gif(self.frame_ms, self.last_frame_ms)
        except NoRendererError:
            raise
        except Exception as e:  # a plug-in's bug must cost one window, not the page
            raise NoRendererError(
                f"renderer {renderer.name!r} for env {meta.env_id!r} failed: {e!r}; fix the renderer (or its "
                "plug-in) and restart the page; the window stays in the queue"
            ) from e
        built = _Built(data, rendered.legend, int(rendered.context_frames))
        self._store(window_id, key, built)
        return built

    def _request(self, window_id: int, meta: _Meta) -> RenderRequest:
        with self.queue.engine.connect() as conn:
            row = conn.execute(ARRAYS, {"id": window_id}).one()
        states, mask_b, actions, obs, next_obs, context = row
        mask = from_npy(mask_b).astype(bool)
        return RenderRequest(
            states=real_states(None if states is None else from_npy(states), mask),
            mask=mask,
            env_id=meta.env_id,
            env_spec=self._config(meta.run_id).get("env_spec"),
            kind=meta.kind,
            actions=from_npy(actions)[mask],
            obs=from_npy(obs)[mask],
            next_obs=from_npy(next_obs)[mask],
            context=None if context is None else from_npy(context),
            episode_step=meta.episode_step,
        )

    def _store(self, window_id: int, key: str, built: _Built) -> None:
        now = time.time()
        values = {
            "key": key,
            "gif": built.gif,
            "legend": built.legend,
            "context_frames": built.context_frames,
        }
        stmt = insert(GifRow).values(window_id=window_id, created_at=now, **values)
        stmt = stmt.on_conflict_do_update(index_elements=["window_id"], set_={**values, "created_at": now})
        with self._write_lock, self.queue.engine.begin() as conn:
            conn.execute(stmt)
