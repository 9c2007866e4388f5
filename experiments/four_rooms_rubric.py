"""What people scoring four-rooms windows are told: the task, the rubric, and three example windows.

The rubric is the discrete simulated scorer's mapping in words: a window's net progress R (cells gained along
the shortest path, -W..W for W steps) is scored ``round(1 + 9 (R + W) / 2W)``, so each step closer is worth
about half a point, and a window that gets no closer and no farther is 5.5 (the scorer rounds it to 6), which
is also what the learned potential gives a window that changes nothing: exactly neutral.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from experiments.envs import MOVES, FourRoomsEnv
from labeller.scorer import SimulatedScorer
from rp_callback.examples import LabelExample
from rp_callback.window import Window, WindowBuffer

TASK = "Reach the green goal in the top-right room."
RUBRIC = (
    "Score how much closer the agent gets to the goal along the shortest way through the doors (not as the "
    "crow flies). Each step closer is worth about half a point up, each step away half a point down: 10 = "
    "every step closer, 1 = every step away. A window where it gets no closer and no farther (standing "
    "still, bumping into a wall, going back and forth) is neutral: 5 or 6."
)
Policy = Callable[[FourRoomsEnv], int]  # the env (its agent cell) -> the action


def _greedy(sign: int) -> Policy:
    """The move that changes the shortest-path distance most toward (sign -1) or away from (+1) the goal."""

    def act(env: FourRoomsEnv) -> int:
        r, c = env._pos
        after = [
            env.dist[r, c] if env.walls[r + dr, c + dc] else env.dist[r + dr, c + dc] for dr, dc in MOVES
        ]
        return int(np.argmax(sign * np.asarray(after)))

    return act


def scripted_window(start: tuple[int, int], policy: Policy, steps: int) -> Window:
    """The window of ``steps`` steps of ``policy`` from ``start``, cut as a training run cuts it."""
    env = FourRoomsEnv()
    env.reset(seed=0)
    env._pos = start
    obs = env._obs()
    buf = WindowBuffer(1, steps)
    for _ in range(steps):
        action = policy(env)
        nxt, _, term, trunc, info = env.step(action)
        done = term or trunc
        if done:
            info = dict(info, terminal_observation=nxt)
        windows = buf.add(
            obs[None], np.array([action]), nxt[None], np.array([done]), [info], truth_key="dense_reward"
        )
        if windows:
            return windows[0]
        obs = nxt
    raise AssertionError(f"{steps} steps did not make a window")  # unreachable: the buffer cuts at W steps


def examples(window_len: int = 10) -> list[LabelExample]:
    """Three windows and the scores the discrete scorer gives them (what the rubric says): through a door
    toward the goal, pressed against a wall, and walking away from the goal."""
    scorer = SimulatedScorer("discrete", -window_len, window_len)
    cases = [
        ((21, 13), _greedy(-1), "Every step brings it closer to the goal: up through the door, then on."),
        ((28, 1), lambda env: 1, "It presses against the wall and does not move: neutral, neither closer nor farther."),
        ((11, 25), _greedy(+1), "Every step takes it farther from the goal."),
    ]  # fmt: skip
    out = []
    for start, policy, why in cases:
        w = scripted_window(start, policy, window_len)
        score = scorer.score(w)
        assert score is not None
        out.append(LabelExample(w, score, why))
    return out
