"""Each window's replay GIF: built by its renderer on first request, then kept in the queue's database, so
every web worker serves the one GIF built once.

Also what the page shows about a window (``view``), read through the queue's API (``window_meta``,
``run_config``) like everything else the page reads, and the ``Prefetcher`` that builds the GIFs of the
windows next in line before anyone asks for them.
"""

from __future__ import annotations

import logging
import random
import threading
from collections import OrderedDict
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import numpy as np

from labeller.render import NoRendererError, RenderRequest, draw_gif, real_states
from labeller.renderers import Renderer, RendererRegistry
from rp_callback.capture import ENV
from rp_callback.queue import FeedbackQueue, UnknownWindowError, WindowMeta

log = logging.getLogger("webui")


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
        write_lock: AbstractContextManager[Any] | None = None,
    ) -> None:
        self.queue = queue
        self.renderers = renderers
        self.frame_ms, self.last_frame_ms = frame_ms, last_frame_ms
        self.memory_items = memory_items
        self.failed: dict[int, str] = {}
        self._memory: OrderedDict[int, _Built] = OrderedDict()
        self._configs: dict[int, dict[str, Any]] = {}
        self._keys: set[str] = set()
        self._lock = threading.Lock()
        self._write_lock: AbstractContextManager[Any] = write_lock or threading.Lock()

    def key(self, renderer: Renderer) -> str:
        """The cache key of GIFs that ``renderer`` builds with this store's playback."""
        return f"{renderer.name}@{self.frame_ms}/{self.last_frame_ms}ms"

    @property
    def keys(self) -> frozenset[str]:
        """The cache keys of the GIFs this store has built or found so far (one per renderer it drew with)."""
        with self._lock:
            return frozenset(self._keys)

    def prefetch(self, window_id: int) -> bool:
        """Builds and stores the window's GIF if no process has yet (else reads it), as a first request would,
        so the request finds it cached; True if the window can be shown. A window that cannot be shown is
        recorded in ``failed`` with the reason, and one that is gone is passed over: neither raises.
        """
        try:
            self._get(window_id)
        except (NoRendererError, UnknownWindowError):
            return False
        return True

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
        with self._lock:
            built = self._memory.get(window_id)
        meta = self._meta(window_id, with_gif=built is None)  # a GIF not in memory is read with its window
        failed = self.failed.get(window_id)
        if failed is not None:
            raise NoRendererError(failed)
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

    def _meta(self, window_id: int, with_gif: bool = False) -> WindowMeta:
        meta = self.queue.window_meta(window_id, with_gif=with_gif)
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
        image_obs = image_space(self._config(meta.run_id).get("observation_space"))
        renderer = self.renderers.renderer_for(kind, meta.env_id, meta.has_render_states, image_obs)
        key = self.key(renderer)
        with self._lock:
            self._keys.add(key)
        if meta.gif_key == key and meta.gif is not None:  # built by this worker or another (``_get`` read it)
            return _Built(meta.gif, meta.gif_legend, meta.gif_context_frames)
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


def image_space(space: dict[str, Any] | None) -> bool:
    """Whether a run's recorded observation space (``rp_callback.reward_net.space_to_dict``) is an image: a
    3-D Box."""
    if not space or space.get("type") != "box":
        return False
    return len(space.get("shape") or ()) == 3 or np.ndim(space.get("low", 0)) == 3


class Prefetcher:
    """Builds the GIFs of the windows next in line before they are asked for, in a daemon thread, so that a
    lease finds its window's GIF cached instead of building it while the labeller waits.

    Each pass reads the next ``count`` windows in lease order (``FeedbackQueue.upcoming``: the windows
    ``next_window`` would lease, of the run served) that have no GIF cached under a key of this store, and
    builds each (``GifStore.prefetch``). A pass runs when woken (``wake``: the page wakes it after each lease)
    and every ``interval`` seconds (windows the trainers enqueued, leases that ran out). It builds only while
    the process serves no request (``idle``), so requests never wait on it; the write lock it shares with the
    requests is held only for the cache write, never while building. Several processes may prefetch the same
    windows: each goes through a pass's windows in an order of its own, reads a window's cache state just
    before building it, and the first GIF stored for a key is the one kept, so a window built twice at once
    costs a build and changes nothing. A window that cannot be shown is recorded in the store's ``failed``
    and left out from then on; an error of the queue is logged and the next pass tries again.

    Args:
        gifs: the app's GIF store (its queue, renderers and cache).
        count: how many windows ahead to look (0: the thread is never started).
        scope: the run id served (None: every run), asked at each pass (the run may appear later).
        idle: waits up to the given seconds for the process to serve no request; True once it serves none.
        interval: seconds between passes when nothing wakes it.
    """

    def __init__(
        self,
        gifs: GifStore,
        count: int,
        scope: Callable[[], int | None] = lambda: None,
        idle: Callable[[float], bool] = lambda _seconds: True,
        interval: float = 0.25,
    ) -> None:
        self.gifs, self.count, self.scope, self.idle, self.interval = gifs, count, scope, idle, interval
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._order = random.Random()

    def start(self) -> None:
        """Starts the thread (not when ``count`` is 0, nor a second one while it runs)."""
        if self.count > 0 and self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="gif-prefetch", daemon=True)
            self._thread.start()

    def wake(self) -> None:
        """Asks for a pass now (the windows next in line have changed); returns at once."""
        self._wake.set()

    def stop(self, timeout: float = 10.0) -> None:
        """Stops the thread after the build in progress, waiting up to ``timeout`` seconds for it."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    def run_once(self) -> int:
        """One pass: builds the GIFs of the next ``count`` windows that have none cached; returns how many it
        made ready."""
        ids = self.gifs.queue.upcoming(
            self.count, self.scope(), exclude=list(self.gifs.failed), without_gif_key=self.gifs.keys
        )
        self._order.shuffle(ids)
        ready = 0
        for window_id in ids:
            while not self.idle(0.05):
                if self._stop.is_set():
                    return ready
            if self._stop.is_set():
                return ready
            ready += self.gifs.prefetch(window_id)
        return ready

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()  # a wake from here on (a lease during the pass) asks for another pass
            try:
                self.run_once()
            except Exception as e:  # the queue's database away, say: the next pass tries again
                log.warning("GIF prefetch pass failed (the next one tries again): %s", e)
            self._wake.wait(self.interval)
