"""Zero-code replay of registered gymnasium envs, in the web process.

The env is rebuilt from the run's recorded spec with ``gymnasium.make(id, render_mode="rgb_array", **kwargs)``.
A MuJoCo env (kind ``"mujoco"``) gets each recorded ``concatenate([qpos, qvel])`` through its own ``set_state``
and is drawn by its own ``render()`` (its camera and model); a classic-control env (kind ``"classic"``) gets
its internal ``state`` set. The trainer records the state each step started from (``rp_callback.capture``), so
frame i shows recorded state i + 1, and the last frame the state the rebuilt env reaches by taking the
window's last action from its last recorded state (these envs are deterministic given their state).

Envs are made once per process and kept (a few), on one worker thread: an OpenGL context belongs to the thread
that made it, and web servers call from a thread pool. MuJoCo renders with cheap visuals (no shadows,
reflections, skybox, fog, haze or anti-aliasing: about 15x cheaper with software GL, ``benchmarks``) at
320x240; a window is slowed down so it plays for at least a second.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from PIL import Image

from labeller.render import NoRendererError, Rendered, RenderRequest, slow_motion_ms
from rp_callback.capture import CLASSIC, MUJOCO

# Before the first ``import mujoco`` of the process: mujoco picks its GL backend at import.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

CHEAP_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE")
EXTRAS = {MUJOCO: "mujoco", CLASSIC: "classic-control"}


class GymReplay:
    """Draws recorded MuJoCo and classic-control states with the env's own ``render()``.

    Args:
        width, height: MuJoCo frames are rendered at this size; classic-control frames are shrunk to fit it.
        cheap: MuJoCo: switch off shadows, reflections, skybox, fog, haze and anti-aliasing.
        min_window_seconds: a window plays at least this long (slowed down).
        max_envs: rebuilt envs kept at once (one per env id and kwargs).
    """

    def __init__(
        self,
        width: int = 320,
        height: int = 240,
        cheap: bool = True,
        min_window_seconds: float = 1.0,
        max_envs: int = 4,
    ) -> None:
        self.width, self.height, self.cheap = width, height, cheap
        self.min_window_seconds, self.max_envs = min_window_seconds, max_envs
        self.name = f"gym-replay-{width}x{height}-{'cheap' if cheap else 'full'}-{min_window_seconds:g}s-v1"
        self._envs: OrderedDict[str, Any] = OrderedDict()
        self._pool: ThreadPoolExecutor | None = None

    def __call__(self, request: RenderRequest) -> Rendered:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="gym-replay"
            )  # serialises calls
        frames, n_context, step_seconds, env_id = self._pool.submit(self._frames, request).result()
        what = "joint positions and velocities" if request.kind == MUJOCO else "internal state"
        ms = self._ms(step_seconds, len(frames) - n_context)
        slowed = ", slowed down" if ms > 1000 * step_seconds + 5 else ""
        legend = f"{env_id} replayed from the recorded {what}, drawn by the env's own render(){slowed}."
        return Rendered(
            legend=legend,
            frames=frames,
            frame_ms=ms,
            context_frames=n_context,
        )

    def _ms(self, step_seconds: float, n: int) -> int:
        return slow_motion_ms(step_seconds, n, self.min_window_seconds)

    # --- on the worker thread ------------------------------------------------------------------------------
    def _frames(self, request: RenderRequest) -> tuple[list[np.ndarray], int, float, str]:
        spec = request.env_spec or {}
        env_id = str(spec.get("id") or request.env_id)
        if not env_id:
            raise NoRendererError(
                "the run recorded no env spec (its env was not made with gymnasium.make), so the web process "
                "cannot rebuild it: make the env by id, or put a render state in info['render_state'] and "
                "register a renderer (docs/rendering.md)"
            )
        env = self._env(env_id, dict(spec.get("kwargs") or {}), request.kind)
        u = env.unwrapped
        states = _checked(request.states, env_id)
        width = _state_width(u, request.kind)
        if states.shape[1:] != (width,):
            raise NoRendererError(
                f"render states of shape {states.shape[1:]} do not fit {env_id} in the web process, whose state "
                f"has {width} numbers{_parts(u, request.kind)}: was the run trained on another version of the "
                "env, or with other kwargs? Install the same version where the page runs"
            )
        actions = np.asarray(request.actions)
        # Frame i shows what step i led to: the next step's recorded start, and for the last step the state
        # one step from the last recorded one.
        shown: list[tuple[np.ndarray, Any]] = [(states[i + 1], actions[i]) for i in range(len(states) - 1)]
        shown.append((self._step(u, request.kind, states[-1], actions[-1]), actions[-1]))
        # The state the window starts from comes first, after the steps before it where they were kept, so the
        # clip shows where the window's first step began even at an episode's start.
        context: list[tuple[np.ndarray, Any]] = [(states[0], None)]
        if request.context is not None and len(request.context):
            ctx = _checked(request.context, env_id)
            if ctx.shape[1:] == (width,):
                context = [(s, None) for s in ctx[1:]] + context
        if request.kind == MUJOCO:
            centre_camera(u, [s for s, _ in context + shown])
        frames = [self._draw(env, request.kind, s, a) for s, a in context + shown]
        return frames, len(context), _step_seconds(env), env_id

    def _env(self, env_id: str, kwargs: dict[str, Any], kind: str) -> Any:
        key = json.dumps([env_id, kwargs, kind], sort_keys=True, default=str)
        if key in self._envs:
            self._envs.move_to_end(key)
            return self._envs[key]
        env = self._make(env_id, kwargs, kind)
        self._envs[key] = env
        while len(self._envs) > self.max_envs:
            self._envs.popitem(last=False)[1].close()
        return env

    def _make(self, env_id: str, kwargs: dict[str, Any], kind: str) -> Any:
        import gymnasium as gym

        kwargs.pop("render_mode", None)
        if kind == MUJOCO:
            kwargs.update(width=self.width, height=self.height)
        try:
            env = gym.make(env_id, render_mode="rgb_array", **kwargs)
            env.reset(seed=0)
        except gym.error.DependencyNotInstalled as e:
            raise NoRendererError(_not_installed(env_id, kind, e)) from e
        except gym.error.UnregisteredEnv as e:
            raise NoRendererError(
                f"gymnasium has no env {env_id!r} in the web process ({e}): install the package that provides it "
                "where the page runs, or import the module that registers it with --renderer <module> "
                "(docs/rendering.md)"
            ) from e
        except ImportError as e:
            raise NoRendererError(_not_installed(env_id, kind, e)) from e
        except TypeError as e:
            raise NoRendererError(
                f"{env_id} cannot be rebuilt with the run's recorded kwargs {kwargs}: {e}; install the env's "
                "version the run was trained with where the page runs"
            ) from e
        u = env.unwrapped
        if kind == MUJOCO:
            from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

            if not isinstance(u, MujocoEnv):
                env.close()
                raise NoRendererError(
                    f"the run recorded MuJoCo states, but {env_id} is not a MuJoCo env here"
                )
            if self.cheap:
                u.model.vis.quality.offsamples = 0  # read when the GL context is made, so set before it
            try:
                env.render()  # makes the context and the scene
            except Exception as e:
                env.close()
                raise NoRendererError(_gl_error(e)) from e
            if self.cheap:
                import mujoco

                scene = u.mujoco_renderer.viewer.scn  # type: ignore[attr-defined]
                for name in CHEAP_FLAGS:
                    scene.flags[getattr(mujoco.mjtRndFlag, name)] = 0
        elif not hasattr(u, "state"):
            env.close()
            raise NoRendererError(f"the run recorded a classic-control state, but {env_id} has none here")
        return env

    def _step(self, u: Any, kind: str, state: np.ndarray, action: Any) -> np.ndarray:
        """The state one step from ``state`` with ``action``; ``state`` itself where the env cannot step."""
        try:
            self._set(u, kind, state, None)
            u.step(np.asarray(action))
            return _state_of(u, kind)
        except Exception:  # a step that fails still leaves the recorded state to show
            return state

    def _set(self, u: Any, kind: str, state: np.ndarray, action: Any) -> None:
        if kind == MUJOCO:
            nq = u.model.nq
            u.set_state(state[:nq], state[nq:])
        else:
            u.state = np.array(state, dtype=np.float64)
            if hasattr(u, "steps_beyond_terminated"):
                u.steps_beyond_terminated = None
            if hasattr(u, "last_u"):  # Pendulum draws the torque of the step that led here
                u.last_u = None if action is None else float(np.asarray(action).reshape(-1)[0])

    def _draw(self, env: Any, kind: str, state: np.ndarray, action: Any) -> np.ndarray:
        u = env.unwrapped
        self._set(u, kind, state, action)
        if kind == MUJOCO:
            u.mujoco_renderer.viewer.make_context_current()  # one context current per thread
            return np.asarray(env.render())
        try:
            frame = np.asarray(env.render())
        except ImportError as e:
            raise NoRendererError(_not_installed(env.spec.id, kind, e)) from e
        return _fit(frame, self.width, self.height)


def centre_camera(u: Any, states: list[np.ndarray]) -> None:
    """Points a MuJoCo env's free camera at the middle of where the window goes, its distance and angles as the
    env set them.

    gymnasium's off-screen camera looks at a fixed point (where the env's bodies were when it first rendered), so
    a walker that has gone a few metres is out of the picture; here each window is centred on its own states:
    the body the env's camera config names (``trackbodyid``), else the middle of all its geoms, on average over
    the window. The height stays the env's.
    """
    import mujoco

    viewer = u.mujoco_renderer.viewer
    if viewer is None or viewer.cam.type != mujoco.mjtCamera.mjCAMERA_FREE:
        return
    body = int((u.mujoco_renderer.default_cam_config or {}).get("trackbodyid", 0) or 0)
    nq = u.model.nq
    where = []
    for state in states:
        u.set_state(state[:nq], state[nq:])
        where.append(u.data.xpos[body] if body > 0 else np.median(u.data.geom_xpos, axis=0))
    viewer.cam.lookat[:2] = np.mean(where, axis=0)[:2]


def _checked(states: np.ndarray | None, env_id: str) -> np.ndarray:
    if states is None or not len(states):
        raise NoRendererError("the window has no render states")
    arr = np.asarray(states, dtype=np.float64)
    if arr.ndim != 2:
        raise NoRendererError(f"render states of {env_id} must be (n, k) numbers, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr).all(1))
    if bad.size:
        raise NoRendererError(
            f"render states at steps {bad.tolist()} hold NaN or inf, so this window of {env_id} cannot be drawn"
        )
    return arr


def _state_width(u: Any, kind: str) -> int:
    return int(u.model.nq + u.model.nv) if kind == MUJOCO else int(np.asarray(u.state).size)


def _parts(u: Any, kind: str) -> str:
    return f" (qpos {u.model.nq} + qvel {u.model.nv})" if kind == MUJOCO else ""


def _state_of(u: Any, kind: str) -> np.ndarray:
    if kind == MUJOCO:
        return np.concatenate([u.data.qpos, u.data.qvel])
    return np.asarray(u.state, dtype=np.float64).ravel()


def _step_seconds(env: Any) -> float:
    dt = getattr(env.unwrapped, "dt", None) or getattr(env.unwrapped, "tau", None)
    if dt:
        return float(dt)
    fps = (env.metadata or {}).get("render_fps") or 30
    return 1.0 / float(fps)


def _fit(frame: np.ndarray, width: int, height: int) -> np.ndarray:
    """The frame shrunk (never grown) to fit ``width`` x ``height``, its aspect kept."""
    h, w = frame.shape[:2]
    s = min(width / w, height / h, 1.0)
    if s == 1.0:
        return frame[..., :3]
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return np.asarray(Image.fromarray(frame[..., :3]).resize(size, Image.Resampling.BILINEAR))


def _not_installed(env_id: str, kind: str, err: Exception) -> str:
    extra = EXTRAS.get(kind, "")
    hint = f'pip install "trajectory-feedback[{extra}]"' if extra else "install what it names"
    return f"the web process cannot draw {env_id}: {err}. Install it where the page runs: {hint}"


def _gl_error(err: Exception) -> str:
    return (
        f"cannot make an off-screen MuJoCo renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {err!r}. "
        "Headless, set MUJOCO_GL=egl before anything imports mujoco and install EGL (Debian: libegl1 "
        "libegl-mesa0 libgl1 libgl1-mesa-dri), or use MUJOCO_GL=osmesa with libosmesa6"
    )
