"""Milliseconds per Hopper window GIF (render states -> frames -> GIF bytes), cheap visuals vs full.

Run: ``python -m benchmarks.hopper_render``. Prints a table and writes ``benchmarks/results/hopper_render.json``.
The first call's EGL and renderer start-up is timed apart; the goal is <= 150 ms for a 10-frame window.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported

import argparse
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from experiments.hopper_env import SparseHopperEnv
from labeller import render_hopper
from labeller.render_hopper import encode_gif, frame_ms, hopper_frames, hopper_gif

GOAL_MS = 150.0


def window_states(window_len: int, seed: int = 0) -> np.ndarray:
    """Render states of one window of a random-action episode, taken after the Hopper has started moving."""
    env = SparseHopperEnv()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    states = [env.step(rng.uniform(-1, 1, 3))[4]["render_state"] for _ in range(20 + window_len)]
    return np.stack(states[20:])


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def bench(window_len: int, width: int, height: int, cheap: bool, repeats: int) -> dict[str, float]:
    states = window_states(window_len)
    t0 = time.perf_counter()
    hopper_frames(states[:1], width, height, cheap=cheap)  # (re)creates the renderer for this setting
    startup_ms = 1000.0 * (time.perf_counter() - t0)
    frames = hopper_frames(states, width, height, cheap=cheap)
    gif = hopper_gif(states, width, height, cheap=cheap)
    return {
        "window_len": window_len,
        "width": width,
        "height": height,
        "cheap": cheap,
        "startup_ms": startup_ms,
        "gif_ms": _median_ms(lambda: hopper_gif(states, width, height, cheap=cheap), repeats),
        "frames_ms": _median_ms(lambda: hopper_frames(states, width, height, cheap=cheap), repeats),
        "encode_ms": _median_ms(lambda: encode_gif(frames, frame_ms(len(frames))), repeats),
        "gif_kb": len(gif) / 1024,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--out", default="benchmarks/results/hopper_render.json")
    args = parser.parse_args(argv)
    cases = [(10, 320, 240, True), (10, 320, 240, False), (25, 320, 240, True), (10, 480, 360, True)]
    cases += [(25, 480, 360, True), (10, 480, 360, False)]
    rows = [bench(*case, repeats=args.repeats) for case in cases]
    print(
        f"{'W':>3} {'size':>8} {'visuals':>8} {'GIF ms':>7} {'frames':>7} {'encode':>7} {'KB':>6} {'start-up':>9}"
    )
    for r in rows:
        print(
            f"{r['window_len']:>3} {r['width']}x{r['height']:<4} {'cheap' if r['cheap'] else 'full':>8} "
            f"{r['gif_ms']:7.1f} {r['frames_ms']:7.1f} {r['encode_ms']:7.1f} {r['gif_kb']:6.0f} {r['startup_ms']:8.0f}"
        )
    headline = rows[0]
    ok = headline["gif_ms"] <= GOAL_MS
    print(
        f"10-frame 320x240 cheap GIF: {headline['gif_ms']:.1f} ms (goal <= {GOAL_MS:.0f} ms): {'ok' if ok else 'MISSED'}"
    )
    result = {
        "goal_ms": GOAL_MS,
        "headline_ms": headline["gif_ms"],
        "meets_goal": ok,
        "speedup_cheap_vs_full_10_frames_320x240": rows[1]["gif_ms"] / headline["gif_ms"],
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "load_avg_1m": os.getloadavg()[0],
        },
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "cheap_flags": list(render_hopper.CHEAP_FLAGS) + ["vis.quality.offsamples=0"],
        "cases": rows,
    }
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
