"""The renderer contract: what a renderer is given and returns, the registry the page finds it in, and how a
renderer gets in without editing this package.

A renderer is any object with a ``name`` (part of the GIF cache key: change it when the output changes) that
is called with a ``RenderRequest`` (one window, as the trainer recorded it) and returns ``Rendered`` (GIF bytes,
or frames for the page to encode, and a legend). Renderers are registered by env id::

    def register(registry: RendererRegistry) -> None:
        registry.register("Corridor-v0", CorridorRenderer())

and such a function reaches the page in one of two ways: ``python -m webui --renderer mymodule:register``
(``mymodule`` is imported first, so it may also register its gymnasium envs, as ``gym.make("mymodule:Env-v0")``
imports it), or, from an installed package, an entry point in the group ``trajectory_feedback.renderers``.

The registry picks a window's renderer by what its render states are (``rp_callback.capture``), never by their
shape: the env's own ``info["render_state"]`` goes to the renderer registered for the env id; recorded MuJoCo
and classic-control states to ``labeller.replay.GymReplay``; recorded frames to ``labeller.fallback.Frames``;
a window with no render states to ``labeller.fallback.ObservationFrames`` where its observations are images, and
to ``labeller.fallback.ObservationPlot`` otherwise.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from typing import Any

from labeller.fallback import Frames, ObservationFrames, ObservationPlot
from labeller.render import Clip, NoRendererError, Rendered, Renderer, RenderRequest
from labeller.replay import GymReplay
from rp_callback.capture import CLASSIC, FRAMES, MUJOCO

__all__ = [
    "ENTRY_POINT_GROUP",
    "Clip",
    "NoRendererError",
    "PluginError",
    "RenderRequest",
    "Rendered",
    "Renderer",
    "RendererPlugin",
    "RendererRegistry",
    "load_entry_points",
    "load_plugin",
]

ENTRY_POINT_GROUP = "trajectory_feedback.renderers"
DOCS = "docs/rendering.md"


RendererPlugin = Callable[["RendererRegistry"], None]


class RendererRegistry:
    """Renderers by env id, and the built-in ones for recorded states, frames and observations.

    Args:
        replay: draws recorded MuJoCo and classic-control states (default ``GymReplay()``).
        frames: draws recorded frames (default ``Frames()``).
        fallback: draws a window with no render states (default ``ObservationPlot()``).
        images: draws a window with no render states whose observations are images (default
            ``ObservationFrames()``).
    """

    def __init__(
        self,
        replay: Renderer | None = None,
        frames: Renderer | None = None,
        fallback: Renderer | None = None,
        images: Renderer | None = None,
    ) -> None:
        self._by_env: dict[str, Renderer] = {}
        replay = replay or GymReplay()
        self._by_kind: dict[str, Renderer] = {MUJOCO: replay, CLASSIC: replay, FRAMES: frames or Frames()}
        self.fallback: Renderer = fallback or ObservationPlot()
        self.images: Renderer = images or ObservationFrames()

    def register(self, env_id: str, renderer: Renderer) -> None:
        """Draws windows of ``env_id`` whose render states are the env's own ``info["render_state"]`` with
        ``renderer`` (replacing any registered before)."""
        if not env_id:
            raise ValueError("register a renderer under the env's gymnasium id, e.g. 'Corridor-v0'")
        if not callable(renderer) or not isinstance(getattr(renderer, "name", None), str):
            raise TypeError(
                f"a renderer is called with a RenderRequest and has a str name; got {renderer!r} "
                "(see labeller.renderers.Renderer)"
            )
        self._by_env[env_id.rsplit(":", 1)[-1]] = renderer

    @property
    def env_ids(self) -> list[str]:
        """The env ids with a registered renderer."""
        return sorted(self._by_env)

    def renderer_for(self, kind: str, env_id: str, has_states: bool, image_obs: bool = False) -> Renderer:
        """The renderer for a window whose render states are of ``kind`` (none: ``has_states`` False);
        ``image_obs``: the window's observations are images (shown themselves when there are no states).

        Raises:
            NoRendererError: the env's own render states, and no renderer registered for ``env_id``; the
                message names the missing renderer and how to add one.
        """
        if not has_states:
            return self.images if image_obs else self.fallback
        if kind in self._by_kind:
            return self._by_kind[kind]
        key = env_id.rsplit(":", 1)[-1]
        if key in self._by_env:
            return self._by_env[key]
        raise NoRendererError(missing_renderer(env_id, self.env_ids))


def missing_renderer(env_id: str, registered: Sequence[str]) -> str:
    """What to do about a window whose env's own render states no registered renderer draws."""
    if not env_id:
        return (
            "the window carries its env's info['render_state'], but the trainer recorded no env id (the env "
            "was not made with gymnasium.make, so it has no spec): register the env with gymnasium.register, "
            "make it by id, and register a renderer for that id "
            f"({DOCS})"
        )
    return (
        f"no renderer for env {env_id!r} (registered: {list(registered) or 'none'}): its windows carry the env's "
        f"own info['render_state'], which only a renderer registered for that id can draw. Add one: "
        f"def register(registry): registry.register({env_id!r}, YourRenderer()), then serve the page with "
        f"--renderer yourmodule:register, or ship it in an entry point of group {ENTRY_POINT_GROUP!r} ({DOCS})"
    )


class PluginError(ValueError):
    """A ``--renderer`` plug-in that cannot be loaded; the message says why."""


def load_plugin(spec: str, registry: RendererRegistry) -> None:
    """``module[:function]``: imports ``module`` (which may register gymnasium envs), then calls
    ``function(registry)``.

    Raises:
        PluginError: the module cannot be imported, has no such function, or the function failed.
    """
    module_name, _, attr = spec.partition(":")
    if not module_name:
        raise PluginError(f"--renderer {spec!r}: give module:function, e.g. mypackage.render:register")
    try:
        obj: Any = importlib.import_module(module_name)
    except Exception as e:  # the plug-in's own import errors say what is missing
        raise PluginError(f"--renderer {spec!r}: cannot import {module_name!r}: {e!r}") from e
    if not attr:
        return
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError as e:
            raise PluginError(f"--renderer {spec!r}: {module_name!r} has no {attr!r}") from e
    if not callable(obj):
        raise PluginError(f"--renderer {spec!r}: {attr!r} is not a function called with the registry")
    _call(obj, registry, f"--renderer {spec!r}")


def load_entry_points(registry: RendererRegistry, group: str = ENTRY_POINT_GROUP) -> list[str]:
    """Calls every installed plug-in function in the entry-point ``group`` with the registry; returns what
    went wrong, one line per plug-in that could not be loaded (the others still are)."""
    problems = []
    for ep in entry_points(group=group):
        what = f"entry point {ep.name!r} ({ep.value}) of group {group!r}"
        try:
            _call(ep.load(), registry, what)
        except Exception as e:  # one broken plug-in must not keep the page from serving the others
            problems.append(f"{what}: {e}")
    return problems


def _call(function: Any, registry: RendererRegistry, what: str) -> None:
    try:
        function(registry)
    except Exception as e:
        raise PluginError(f"{what} failed when called with the renderer registry: {e!r}") from e
