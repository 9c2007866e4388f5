"""What the page tells a labeller about a run before they score: its task, its rubric and its example windows.

All three come from the run's stored config (the trainer wrote them, ``rp_callback.examples``), which never
changes once written, so each run is read once. Example GIFs are drawn by the same renderers as the run's own
windows and kept in memory (a run has two or three).
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass

import numpy as np

from labeller.render import RenderRequest, draw_gif
from rp_callback.capture import ENV
from rp_callback.examples import LabelExample
from webui.gifs import GifStore


@dataclass(frozen=True)
class RunIntro:
    """A run as the page introduces it."""

    id: int
    name: str
    env_id: str
    task: str
    rubric: str
    env_spec: dict | None
    examples: tuple[LabelExample, ...]


class Intros:
    """Each run's introduction and its examples' GIFs, read and drawn once.

    Args:
        gifs: the app's GIF store: its queue, renderers and playback draw the examples too.
    """

    def __init__(self, gifs: GifStore) -> None:
        self.queue, self.renderers = gifs.queue, gifs.renderers
        self.frame_ms, self.last_frame_ms = gifs.frame_ms, gifs.last_frame_ms
        self._runs: dict[int, RunIntro] = {}
        self._gifs: dict[tuple[int, int], bytes] = {}
        self._lock = threading.Lock()

    def run(self, run_id: int) -> RunIntro:
        """The run's introduction; raises UnknownRunError. A config that cannot be read introduces nothing."""
        if run_id in self._runs:
            return self._runs[run_id]
        row = self.queue.run_by_id(run_id)
        try:
            config = json.loads(row.config_json or "{}")
            examples = tuple(LabelExample.from_json(e) for e in config.get("examples") or ())
        except (ValueError, KeyError, TypeError):
            config, examples = {}, ()
        intro = RunIntro(
            run_id, row.name, row.env_id or "", str(config.get("task") or ""),
            str(config.get("rubric") or ""), config.get("env_spec"), examples,
        )  # fmt: skip
        self._runs[run_id] = intro
        return intro

    def example_gif(self, run_id: int, index: int) -> bytes:
        """Example ``index`` of the run as a looping GIF.

        Raises:
            UnknownRunError: no such run.
            IndexError: the run has no example ``index``.
            NoRendererError: the example cannot be drawn.
        """
        with self._lock:
            cached = self._gifs.get((run_id, index))
        if cached is not None:
            return cached
        intro = self.run(run_id)
        if not 0 <= index < len(intro.examples):
            raise IndexError(
                f"run {intro.name!r} has {len(intro.examples)} examples, not one numbered {index}"
            )
        example = intro.examples[index]
        w = example.window
        kind = example.render_kind or ENV
        renderer = self.renderers.renderer_for(kind, intro.env_id, True)
        request = RenderRequest(
            states=w.render_states, mask=np.asarray(w.mask), env_id=intro.env_id, env_spec=intro.env_spec,
            kind=kind, actions=w.actions, obs=w.obs, next_obs=w.next_obs, episode_step=w.episode_step,
        )  # fmt: skip
        gif, _ = draw_gif(
            renderer, request, self.frame_ms, self.last_frame_ms, f" (an example of run {intro.name!r})"
        )
        with self._lock:
            self._gifs[(run_id, index)] = gif
        return gif
