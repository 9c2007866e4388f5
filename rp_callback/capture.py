"""What the trainer records so that the web process can redraw a window; the trainer itself never renders.

Each step of each sub-env gets at most one *render state*, the first of:

1. ``info["render_state"]``, where the env puts one (kind ``"env"``): a renderer registered for the env id
   draws it (``labeller.renderers``).
2. A MuJoCo env (``gymnasium.envs.mujoco.MujocoEnv``): ``concatenate([qpos, qvel])`` (kind ``"mujoco"``), which
   the web process restores with the env's own ``set_state`` and draws with its own ``render()``.
3. A gymnasium classic-control env (CartPole, Pendulum, Acrobot, MountainCar and its continuous variant): its
   internal ``state`` (kind ``"classic"``).
4. With ``capture="frames"``, an env made with ``render_mode="rgb_array"``: its ``render()`` frame, shrunk to at
   most ``max_frame_side`` pixels a side and stored as one byte a pixel, an index into ``FRAME_PALETTE``
   (kind ``"frames"``).
5. Nothing: the page plots the window's observations.

Kinds 2-4 are read straight from the sub-envs of a ``DummyVecEnv`` (the VecEnv SB3 makes by default); the
sub-envs of a ``SubprocVecEnv`` live in other processes, so there only the env's own ``info["render_state"]``
is recorded. Each step records the state the step *started from*: a ``VecEnv`` resets a sub-env inside the step
that ended its episode, so the state that step led to is gone by the time the callback runs, while the one it
started from never is. The web process gets what the last step led to by stepping the rebuilt env once.

The run's env spec (id and keyword arguments, ``env_spec``) is stored with the run, so the web process can
rebuild the env with ``gymnasium.make(id, render_mode="rgb_array", **kwargs)``.
"""

from __future__ import annotations

import json
import sys
import warnings
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

CaptureMode = Literal["state", "frames", "off"]
ENV, MUJOCO, CLASSIC, FRAMES = "env", "mujoco", "classic", "frames"
MAX_FRAME_SIDE = 128  # frames: pixels on the longer side at most
CLASSIC_MODULE = "gymnasium.envs.classic_control."
MUJOCO_MODULE = "gymnasium.envs.mujoco.mujoco_env"
# frames: a fixed 6x6x6 colour cube, so a frame is one byte a pixel and needs no palette of its own
_LEVELS = np.array([0, 51, 102, 153, 204, 255], dtype=np.uint8)
FRAME_PALETTE = np.stack(np.meshgrid(_LEVELS, _LEVELS, _LEVELS, indexing="ij"), -1).reshape(-1, 3)


def to_palette(rgb: np.ndarray, max_side: int = MAX_FRAME_SIDE) -> np.ndarray:
    """An (H, W, 3) uint8 frame as (h, w) uint8 indices into ``FRAME_PALETTE``: each ``s`` x ``s`` block of pixels
    averaged into one, ``s`` the least that makes ``max(h, w) <= max_side``."""
    frame = np.asarray(rgb)[..., :3]
    s = max(1, -(-max(frame.shape[:2]) // max_side))  # ceil
    h, w = frame.shape[0] // s, frame.shape[1] // s
    small = frame[: h * s, : w * s].reshape(h, s, w, s, 3).mean(axis=(1, 3)) if s > 1 else frame
    level = (np.asarray(small, dtype=np.float32) + 25.5).astype(np.uint16) // 51  # nearest of the six levels
    return (level[..., 0] * 36 + level[..., 1] * 6 + level[..., 2]).astype(np.uint8)


def env_spec(venv: Any) -> dict[str, Any] | None:
    """The first sub-env's gymnasium spec as JSON: ``{"id", "entry_point", "kwargs"}``, or None without one.

    ``render_mode`` is left out (the web process asks for ``"rgb_array"``), and so is any keyword argument that
    is not JSON (a callable, say), whose name is listed under ``"dropped_kwargs"``.
    """
    try:
        spec = venv.get_attr("spec", [0])[0]
    except (AttributeError, IndexError):
        return None
    if spec is None or not getattr(spec, "id", None):
        return None
    kwargs, dropped = {}, []
    for key, value in (getattr(spec, "kwargs", None) or {}).items():
        if key == "render_mode":
            continue
        try:
            json.dumps(value)
            kwargs[key] = value
        except (TypeError, ValueError):
            dropped.append(key)
    out: dict[str, Any] = {"id": str(spec.id), "kwargs": kwargs}
    if isinstance(spec.entry_point, str):
        out["entry_point"] = spec.entry_point
    if dropped:
        out["dropped_kwargs"] = sorted(dropped)
    return out


def _kind_of(env: Any, mode: CaptureMode) -> str:
    """The automatic kind for one (unwrapped) sub-env, or "" where none fits."""
    mujoco_env = sys.modules.get(MUJOCO_MODULE)  # not imported: the env cannot be a MujocoEnv
    if mujoco_env is not None and isinstance(env, mujoco_env.MujocoEnv):
        return MUJOCO
    if type(env).__module__.startswith(CLASSIC_MODULE) and hasattr(env, "state"):
        return CLASSIC
    if mode == "frames" and getattr(env, "render_mode", None) == "rgb_array":
        return FRAMES
    return ""


class RenderCapture:
    """Per step, the render state of each sub-env where the env gives none itself (module docstring).

    Args:
        venv: the training ``VecEnv`` (``VecNormalize`` and other wrappers are looked through).
        mode: ``"state"`` records MuJoCo and classic-control states; ``"frames"`` also records frames of other
            envs made with ``render_mode="rgb_array"``; ``"off"`` records only ``info["render_state"]``.
        max_frame_side: ``"frames"``: pixels on a frame's longer side at most.

    Attributes:
        kind: what the windows' render states are: ``"env"``, ``"mujoco"``, ``"classic"``, ``"frames"``, or ""
            (none: the env gave none and none could be recorded).
    """

    def __init__(self, venv: Any, mode: CaptureMode = "state", max_frame_side: int = MAX_FRAME_SIDE) -> None:
        if mode not in ("state", "frames", "off"):
            raise ValueError(f"capture must be 'state', 'frames' or 'off', got {mode!r}")
        self.mode, self.max_frame_side = mode, max_frame_side
        base = getattr(venv, "unwrapped", venv)
        envs = getattr(base, "envs", None)  # a DummyVecEnv's sub-envs, in this process
        self._envs: list[Any] = [e.unwrapped for e in envs] if envs is not None else []
        kinds = {_kind_of(e, mode) for e in self._envs} if mode != "off" else {""}
        self._auto = kinds.pop() if len(kinds) == 1 else ""
        self._unreachable = envs is None and mode != "off"
        self.kind = self._auto
        self._checked = False
        self._pre: np.ndarray | None = None

    def start(self) -> None:
        """Reads the state each sub-env's next step starts from (call when training starts)."""
        self._pre = self._read() if self._auto else None

    def step(self, infos: Sequence[dict[str, Any]]) -> np.ndarray | None:
        """The state this step started from, (n_envs, ...), and reads the next step's; None where the env puts
        its own ``info["render_state"]`` (which wins) or nothing can be recorded."""
        if not self._checked:
            self._checked = True
            if infos and "render_state" in infos[0]:
                self.kind, self._auto = ENV, ""
            elif self._unreachable:
                warnings.warn(
                    "the training VecEnv's sub-envs run in other processes, so no render state can be recorded "
                    "for them: the page will plot these windows' observations. Put a render state in "
                    "info['render_state'] (docs/rendering.md), or train on a DummyVecEnv",
                    stacklevel=3,
                )
        if not self._auto:
            return None
        pre = self._pre
        self._pre = self._read()
        return pre

    def _read(self) -> np.ndarray:
        if self._auto == MUJOCO:
            return np.stack([np.concatenate((e.data.qpos, e.data.qvel)) for e in self._envs])
        if self._auto == CLASSIC:
            return np.array([np.asarray(e.state, dtype=np.float64).ravel() for e in self._envs])
        return np.stack([to_palette(e.render(), self.max_frame_side) for e in self._envs])
