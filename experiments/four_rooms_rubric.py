"""What people scoring four-rooms windows are told: the task, the rubric, and three example windows.

The task and examples are built on the run's layout (``task(layout)``, ``examples(window_len, layout)``), so
the page shows windows of the map being scored; ``TASK`` is layout 0's, the report's map.

The rubric is the discrete simulated scorer's mapping in words: a window's net progress R (cells gained along
the shortest path, -W..W for W steps) is scored ``round(1 + 9 (R + W) / 2W)``, so each step closer is worth
about half a point, and a window that gets no closer and no farther is 5.5 (the scorer rounds it to 6), which
is also what the learned potential gives a window that changes nothing: exactly neutral.
"""

from __future__ import annotations

from collections.abc import Callable
from itertools import pairwise

import numpy as np

from experiments.envs import MOVES, ROOM_NAMES, FourRoomsEnv, four_rooms_layout
from labeller.scorer import SimulatedScorer
from rp_callback.examples import LabelExample
from rp_callback.window import Window, WindowBuffer

RUBRIC = (
    "Score how much closer the agent gets to the goal along the shortest way through the doors (not as the "
    "crow flies). Each step closer is worth about half a point up, each step away half a point down: 10 = "
    "every step closer, 1 = every step away. A window where it gets no closer and no farther (standing "
    "still, bumping into a wall, going back and forth) is neutral: 5 or 6."
)
Policy = Callable[[FourRoomsEnv], int]  # the env (its agent cell) -> the action
# The first example starts this many cells straight back from a door into the goal's room (each room is deeper).
STEPS_BEFORE_DOOR = 7
DIRECTIONS = ("up", "down", "left", "right")  # MOVES in words
SIDES = ("above", "below", "the left", "the right")  # where the cell a move from the goal leads to lies


def task(layout: int = 0) -> str:
    """The task in one line: which room the goal is in."""
    rooms = four_rooms_layout(layout)
    return f"Reach the green goal in the {ROOM_NAMES[rooms.room(rooms.goal)]} room."


TASK = task(0)


def _greedy(sign: int) -> Policy:
    """The move that changes the shortest-path distance most toward (sign -1) or away from (+1) the goal."""

    def act(env: FourRoomsEnv) -> int:
        r, c = env._pos
        after = [
            env.dist[r, c] if env.walls[r + dr, c + dc] else env.dist[r + dr, c + dc] for dr, dc in MOVES
        ]
        return int(np.argmax(sign * np.asarray(after)))

    return act


def scripted_window(start: tuple[int, int], policy: Policy, steps: int, layout: int = 0) -> Window:
    """The window of ``steps`` steps of ``policy`` from ``start`` on ``layout``, cut as a training run cuts it."""
    env = FourRoomsEnv(layout=layout)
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


def examples(window_len: int = 10, layout: int = 0) -> list[LabelExample]:
    """Three windows of ``layout`` and the scores the discrete scorer gives them (what the rubric says): through
    a door toward the goal, pressed against a wall, and walking away from the goal.

    Where they start: ``STEPS_BEFORE_DOOR`` cells straight back from the door by which the shortest way from the
    start enters the goal's room; the start, pressing against a wall (or, where it touches none, the cell that
    moving up from it leads to); the first cell near the goal, going back along that way, from which
    ``window_len`` steps away from the goal all add distance. On the report's map: (21, 13), (28, 1), (11, 25).
    """
    env = FourRoomsEnv(layout=layout)
    way = _shortest_way(env)
    door = max(i for i, cell in enumerate(way) if cell in env.rooms.doors)
    move = _move(way[door - 1], way[door])
    closer = _cell_along(way[door], move, -STEPS_BEFORE_DOOR)
    walks = (scripted_window(cell, _greedy(+1), window_len, layout) for cell in way[-3::-1])
    away = next((w for w in walks if w.truth is not None and (w.truth[w.mask] == -1).all()), None)
    cases = [
        (scripted_window(closer, _greedy(-1), window_len, layout),
         f"Every step brings it closer to the goal: {DIRECTIONS[move]} through the door, then on."),
        (scripted_window(*_against_wall(env), window_len, layout),
         "It presses against the wall and does not move: neutral, neither closer nor farther."),
        (away or scripted_window(way[-3], _greedy(+1), window_len, layout),
         "Every step takes it farther from the goal."),
    ]  # fmt: skip
    return [_scored(w, why, window_len) for w, why in cases]


def _scored(window: Window, why: str, window_len: int) -> LabelExample:
    """``window`` with the score the discrete scorer (what the rubric says) gives it, and ``why``."""
    score = SimulatedScorer("discrete", -window_len, window_len).score(window)
    assert score is not None
    return LabelExample(window, score, why)


def goal_example(window_len: int = 10, layout: int = 0) -> LabelExample:
    """The last ``window_len`` steps of the shortest way, into the goal: every step closer, so a 10."""
    env = FourRoomsEnv(layout=layout)
    way = _shortest_way(env)
    w = scripted_window(way[max(0, len(way) - 1 - window_len)], _greedy(-1), window_len, layout)
    return _scored(
        w, "It walks the last steps into the goal, every one closer: the best a window can be.", window_len
    )


def goal_examples(window_len: int = 10, layout: int = 0, steps: int | None = None) -> list[LabelExample]:
    """A window into the goal from each of its open sides, every step closer.

    Each is the longest such way, up to ``window_len`` steps, that enters the goal from its side (straight where
    the walls let it); a side from which none is half a window long is left out. A way shorter than the window
    ends the episode early, as the run's windows into the goal do, and scores what the scorer gives its
    progress (8 for 6 steps of 10). Between them they say the goal is the top from every side, so the model
    does not carry one approach's rise on past the goal. With ``steps`` (fewer than ``window_len``), each
    is the last ``steps`` steps into the goal instead (a side without such a way is left out): they say how
    much the last steps alone are worth.
    """
    env = FourRoomsEnv(layout=layout)
    longest = window_len if steps is None else steps
    found = []
    for side in range(len(MOVES)):
        way = _way_in(env, side, longest)
        if len(way) - 1 >= (window_len // 2 if steps is None else steps):
            w = scripted_window(way[0], _following(way), window_len, layout)
            what = "walks" if steps is None else f"takes the last {steps} steps"
            found.append(
                _scored(w, f"It {what} into the goal from {SIDES[side]}, every step closer.", window_len)
            )
    return found


def _move(a: tuple[int, int], b: tuple[int, int]) -> int:
    """The move (index into ``MOVES``) that takes cell ``a`` to its neighbour ``b``."""
    return int(np.flatnonzero((np.subtract(b, a) == MOVES).all(1))[0])


def _following(way: list[tuple[int, int]]) -> Policy:
    """The policy that walks ``way``, one cell a step, from its first cell."""
    moves = iter([_move(a, b) for a, b in pairwise(way)])
    return lambda env: next(moves)


def _way_in(env: FourRoomsEnv, side: int, steps: int) -> list[tuple[int, int]]:
    """The longest way of up to ``steps`` steps, each a cell closer, that enters the goal from ``side``: its
    cells, the goal last (only the goal where that side is a wall). Goes straight where it can."""
    best: list[tuple[int, int]] = [env.goal]

    def extend(way: list[tuple[int, int]], move: int) -> bool:  # True once a way of ``steps`` steps is found
        nonlocal best
        if len(way) > len(best):
            best = list(way)
        if len(way) > steps:
            return True
        cell = way[-1]
        for a in [move, *(a for a in range(len(MOVES)) if a != move)] if len(way) > 1 else [side]:
            nxt = _cell_along(cell, a, 1)
            if not env.walls[nxt] and env.dist[nxt] == env.dist[cell] + 1 and extend([*way, nxt], a):
                return True
        return False

    extend(best, side)
    return best[::-1]


def _shortest_way(env: FourRoomsEnv) -> list[tuple[int, int]]:
    """The cells from the start to the goal, each step the first move in ``MOVES`` order that gets closer."""
    way = [env.start]
    while way[-1] != env.goal:
        r, c = way[-1]
        way.append(
            next((r + dr, c + dc) for dr, dc in MOVES if env.dist[r + dr, c + dc] == env.dist[r, c] - 1)
        )
    return way


def _cell_along(cell: tuple[int, int], move: int, steps: int) -> tuple[int, int]:
    return int(cell[0] + steps * MOVES[move][0]), int(cell[1] + steps * MOVES[move][1])


def _against_wall(env: FourRoomsEnv) -> tuple[tuple[int, int], Policy]:
    """A cell beside a wall and the policy that keeps moving into it: the start, if it touches a wall."""
    cell = env.start
    while not any(env.walls[_cell_along(cell, a, 1)] for a in range(4)):
        cell = _cell_along(cell, 0, 1)
    bump = next(a for a in range(4) if env.walls[_cell_along(cell, a, 1)])
    return cell, lambda env: bump
