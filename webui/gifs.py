"""Each window's replay GIF: built from its render states on first request, then kept in the queue file.

Also what the page shows about a window (``view``), read from the same columns.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from sqlalchemy import text
from sqlalchemy.dialects.sqlite import insert

from labeller.render import NoRendererError, RendererRegistry, real_states
from rp_callback.queue import FeedbackQueue, UnknownWindowError, from_npy
from rp_callback.tables import GifRow

CACHED_GIF = text("SELECT gif FROM gifs WHERE window_id = :id AND key = :key")
# Only the columns a GIF or the page needs; the window's truth is never read here.
WINDOW_VIEW = text(
    "SELECT w.run_id, w.length, w.lease_expires, w.env_id, r.env_id, w.render_states, w.mask "
    "FROM windows AS w JOIN runs AS r ON r.id = w.run_id WHERE w.id = :id"
)


@dataclass(frozen=True)
class WindowView:
    """What the page needs to show a window (never its true return)."""

    id: int
    run_id: int
    length: int
    lease_expires: float | None
    legend: str


@dataclass(frozen=True)
class _Row:
    run_id: int
    length: int
    lease_expires: float | None
    env_id: str
    render_states: bytes | None
    mask: bytes

    def real_states(self) -> np.ndarray:
        return real_states(
            None if self.render_states is None else from_npy(self.render_states), from_npy(self.mask)
        )


class GifStore:
    """Gets a window's GIF from the ``gifs`` table, or renders, encodes and stores it.

    A cached GIF is used only if it was built with the same renderers (``key``: their names, which include
    their playback settings), so changing ``--frame-ms`` or a renderer rebuilds GIFs as they are asked for.
    The most recent GIFs are also kept in memory, so a cached GIF is served without touching the database.

    Args:
        queue: the queue the windows are in; the cache lives in the same file.
        renderers: how to draw each env's render states.
        memory_items: how many GIFs to keep in memory as well (0: none).
        write_lock: taken around the cache write (the app's writes to the queue go one at a time).
    """

    def __init__(
        self,
        queue: FeedbackQueue,
        renderers: RendererRegistry,
        memory_items: int = 512,
        write_lock: threading.Lock | None = None,
    ) -> None:
        self.queue = queue
        self.renderers = renderers
        self.key = "+".join(sorted(e.name for e in renderers.entries.values()))
        self.memory_items = memory_items
        self._memory: OrderedDict[int, bytes] = OrderedDict()
        self._lock = threading.Lock()
        self._write_lock = write_lock or threading.Lock()

    def in_memory(self, window_id: int) -> bytes | None:
        """The GIF if it is in memory, else None; never does I/O (safe on the event loop)."""
        with self._lock:
            data = self._memory.get(window_id)
            if data is not None:
                self._memory.move_to_end(window_id)
            return data

    def _remember(self, window_id: int, data: bytes) -> bytes:
        if self.memory_items:
            with self._lock:
                self._memory[window_id] = data
                self._memory.move_to_end(window_id)
                while len(self._memory) > self.memory_items:
                    self._memory.popitem(last=False)
        return data

    def gif(self, window_id: int) -> bytes:
        """The GIF bytes for a window: one frame per real step, looping.

        Raises:
            UnknownWindowError: no such window.
            NoRendererError: the window cannot be replayed (no render states, or no renderer for its env).
        """
        data = self.in_memory(window_id)
        if data is not None:
            return data
        with self.queue.engine.connect() as conn:
            cached = conn.execute(CACHED_GIF, {"id": window_id, "key": self.key}).scalar_one_or_none()
        return self._remember(window_id, bytes(cached) if cached is not None else self._build(window_id))

    def _read(self, window_id: int) -> _Row:
        with self.queue.engine.connect() as conn:
            row = conn.execute(WINDOW_VIEW, {"id": window_id}).first()
        if row is None:
            raise UnknownWindowError(f"no window with id {window_id}")
        run_id, length, lease_expires, window_env, run_env, states, mask = row
        return _Row(run_id, length, lease_expires, window_env or run_env, states, mask)

    def view(self, window_id: int) -> WindowView:
        """What the page shows about a window, with the legend of its renderer ("" if it cannot be replayed).

        Raises:
            UnknownWindowError: no such window.
        """
        row = self._read(window_id)
        try:
            legend = self.renderers.find(row.env_id, row.real_states()).legend
        except NoRendererError:
            legend = ""
        return WindowView(window_id, row.run_id, row.length, row.lease_expires, legend)

    def _build(self, window_id: int) -> bytes:
        row = self._read(window_id)
        states = row.real_states()
        data = self.renderers.find(row.env_id, states).gif(states)
        now = time.time()
        stmt = insert(GifRow).values(window_id=window_id, key=self.key, gif=data, created_at=now)
        stmt = stmt.on_conflict_do_update(
            index_elements=["window_id"], set_={"key": self.key, "gif": data, "created_at": now}
        )
        with self._write_lock, self.queue.engine.begin() as conn:
            conn.execute(stmt)
        return data
