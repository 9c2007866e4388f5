"""Hopper windows from render states to frames to GIF bytes, for the web process only.

A render state is ``concatenate([qpos, qvel])`` (float64, (12,)) as ``experiments.hopper_env`` records it. Each
one is restored into a private ``MjData`` (``mj_forward`` after setting qpos and qvel) and drawn with
``mujoco.Renderer`` off-screen. The renderer is made lazily, once per process, and lives on one worker thread:
an OpenGL context is bound to the thread that made it current, and web servers call from a thread pool.

Headless rendering uses EGL (``MUJOCO_GL=egl``, the default this module sets when nothing chose a backend
before mujoco was first imported); Mesa's software EGL works on a CPU-only machine.

Cheap visuals (the default) switch off shadows, reflections, skybox, fog, haze and multisample anti-aliasing.
On a 2-core CPU with software GL they make a frame about 15x cheaper (see ``benchmarks/hopper_render.py``) and
change nothing a person needs to judge progress: the checkered floor (0.33 m squares) stays.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np

from labeller.render import encode_rgb

# Must precede the first ``import mujoco`` of the process: mujoco picks its GL backend at import.
os.environ.setdefault("MUJOCO_GL", "egl")

CameraMode = Literal["window", "track"]

STEP_SECONDS = 0.008  # Hopper-v5: frame_skip 4 x timestep 0.002
WIDTH, HEIGHT = 320, 240
MIN_WINDOW_SECONDS = 1.0  # a window plays at least this long (slowed down), so a person can see a hop
MIN_FRAME_MS = 20  # browsers play shorter GIF delays as 100 ms
HOLD_MS = 600  # extra pause on the last frame, so the end of the window is seen before it loops
CHEAP_FLAGS = ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX", "mjRND_FOG", "mjRND_HAZE")
FLOOR_SCALE = 10  # the floor is drawn 10x wider (same square size), as good hoppers pass x = 20 m


def hopper_xml_path() -> Path:
    """gymnasium's Hopper model, found without importing mujoco."""
    import gymnasium

    return Path(gymnasium.__file__).parent / "envs" / "mujoco" / "assets" / "hopper.xml"


def _gl_error(err: Exception) -> RuntimeError:
    return RuntimeError(
        f"cannot make an off-screen MuJoCo renderer (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): {err!r}. "
        "Headless, set MUJOCO_GL=egl before anything imports mujoco and install EGL (Debian: libegl1 "
        "libegl-mesa0 libgl1 libgl1-mesa-dri), or use MUJOCO_GL=osmesa with libosmesa6."
    )


class HopperRenderer:
    """One off-screen renderer for one image size and visual setting, used from a single thread.

    Args:
        width, height: frame size in pixels.
        cheap: switch off shadows, reflections, skybox, fog, haze and anti-aliasing.
        distance: camera distance from the look-at point (m).
        elevation: camera elevation (degrees, negative looks down).
        lookat_z: height the camera looks at (m); fixed, so a fall is seen as a fall.
    """

    def __init__(
        self,
        width: int = WIDTH,
        height: int = HEIGHT,
        cheap: bool = True,
        distance: float = 3.0,
        elevation: float = -10.0,
        lookat_z: float = 0.8,
    ) -> None:
        try:
            import mujoco
        except Exception as err:  # PyOpenGL fails at import when the chosen GL library is missing
            raise _gl_error(err) from err
        self._mj = mujoco
        model = mujoco.MjModel.from_xml_path(str(hopper_xml_path()))
        model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        model.geom_size[floor, :2] *= FLOOR_SCALE
        model.mat_texrepeat[model.geom_matid[floor]] *= FLOOR_SCALE
        if cheap:
            model.vis.quality.offsamples = 0  # read when the GL context is made, so set before it
        self.model, self.data = model, mujoco.MjData(model)
        self.size, self.cheap = (width, height), cheap
        try:
            self.renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as err:  # the GL backend's own errors say little about the fix
            raise _gl_error(err) from err
        if cheap:
            for name in CHEAP_FLAGS:
                self.renderer.scene.flags[getattr(mujoco.mjtRndFlag, name)] = 0
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance, self.camera.azimuth, self.camera.elevation = distance, 90.0, elevation
        self.lookat_z = lookat_z

    def frames(self, states: np.ndarray, camera: CameraMode = "window") -> list[np.ndarray]:
        """(T, H, W, 3) uint8 frames, one per state; see ``hopper_frames``."""
        mj, model, data = self._mj, self.model, self.data
        nq, nv = model.nq, model.nv
        xs = states[:, 0]
        mid = 0.5 * (float(xs.min()) + float(xs.max()))
        out = []
        for s, x in zip(states, xs, strict=True):
            data.qpos[:] = s[:nq]
            data.qvel[:] = s[nq : nq + nv] if len(s) >= nq + nv else 0.0
            mj.mj_forward(model, data)
            self.camera.lookat[:] = (mid if camera == "window" else x, 0.0, self.lookat_z)
            self.renderer.update_scene(data, self.camera)
            out.append(self.renderer.render())
        return out

    def close(self) -> None:
        self.renderer.close()


class _RenderThread:
    """Owns the process's renderer on one worker thread; remakes it when the size or visuals change."""

    def __init__(self) -> None:
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="hopper-render")  # serialises calls
        self.renderer: HopperRenderer | None = None

    def _frames(
        self, states: np.ndarray, width: int, height: int, cheap: bool, camera: CameraMode
    ) -> list[np.ndarray]:
        r = self.renderer
        if r is None or r.size != (width, height) or r.cheap != cheap:
            if r is not None:
                r.close()
            self.renderer = r = HopperRenderer(width, height, cheap)
        return r.frames(states, camera)

    def frames(
        self, states: np.ndarray, width: int, height: int, cheap: bool, camera: CameraMode
    ) -> list[np.ndarray]:
        return self.pool.submit(self._frames, states, width, height, cheap, camera).result()


@lru_cache(maxsize=1)
def _render_thread() -> _RenderThread:
    return _RenderThread()  # made on first use, never at import


def _check_states(render_states: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    states = np.asarray(render_states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] not in (6, 12):
        raise ValueError(
            f"render_states must be (T, 12) Hopper states (qpos then qvel, as experiments.hopper_env records "
            f"them in info['render_state']) or (T, 6) qpos only; got shape {states.shape}"
        )
    if mask is not None:
        states = states[np.asarray(mask, dtype=bool)]
    if len(states) == 0:
        raise ValueError("no states to render: the window (or its mask) is empty")
    if not np.isfinite(states).all():
        raise ValueError("render_states hold NaN or inf; such a window cannot be shown")
    return states


def hopper_frames(
    render_states: np.ndarray,
    width: int = WIDTH,
    height: int = HEIGHT,
    *,
    mask: np.ndarray | None = None,
    cheap: bool = True,
    camera: CameraMode = "window",
) -> list[np.ndarray]:
    """Draws one frame per render state.

    Args:
        render_states: (T, 12) float64 ``[qpos, qvel]`` per step (``Window.render_states``).
        width, height: frame size in pixels.
        mask: (T,) bool, the real steps of a padded window; padded rows (zeros) would draw a phantom Hopper.
        cheap: cheap visuals (module docstring).
        camera: ``"window"`` looks at the middle of the window's x range for every frame, so the Hopper is seen
            moving across the floor; ``"track"`` follows the torso frame by frame (progress shows only as the
            floor sliding by).

    Returns:
        One (height, width, 3) uint8 array per real step.
    """
    states = _check_states(render_states, mask)
    return _render_thread().frames(states, width, height, cheap, camera)


def frame_ms(n_frames: int, min_window_seconds: float = MIN_WINDOW_SECONDS) -> int:
    """Per-frame GIF delay in ms: real time or slower, so the window plays at least ``min_window_seconds``."""
    ms = max(STEP_SECONDS * 1000.0, 1000.0 * min_window_seconds / max(n_frames, 1), MIN_FRAME_MS)
    return int(10 * round(ms / 10))  # GIF delays are in hundredths of a second


def encode_gif(frames: list[np.ndarray], frame_ms: int, hold_ms: int = HOLD_MS) -> bytes:
    """Looping GIF bytes; all frames share one 64-colour palette (3-4x faster than per-frame quantising)."""
    return encode_rgb(frames, frame_ms, frame_ms + hold_ms)


def hopper_gif(
    render_states: np.ndarray,
    width: int = WIDTH,
    height: int = HEIGHT,
    *,
    mask: np.ndarray | None = None,
    cheap: bool = True,
    camera: CameraMode = "window",
    min_window_seconds: float = MIN_WINDOW_SECONDS,
    hold_ms: int = HOLD_MS,
) -> bytes:
    """A window as looping GIF bytes, slowed so it lasts ``min_window_seconds`` and held on its last frame.

    A Hopper step is 0.008 s, so a 25-step window plays at 40 ms a frame (5x slow motion) and a 10-step one at
    100 ms (12.5x); arguments as for ``hopper_frames``.
    """
    frames = hopper_frames(render_states, width, height, mask=mask, cheap=cheap, camera=camera)
    return encode_gif(frames, frame_ms(len(frames), min_window_seconds), hold_ms)
