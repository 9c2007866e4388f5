"""The four-rooms task, rubric and examples the page shows: built on the run's layout."""

import numpy as np
import pytest

from experiments import four_rooms_rubric as rubric
from experiments.envs import MOVES, ROOM_NAMES, FourRoomsEnv, four_rooms_layout
from experiments.renderers import GOAL_CELL, WALL, FourRooms
from labeller.render import RenderRequest, real_states


def test_the_report_maps_examples_start_where_they_always_did():
    starts = [tuple(np.rint(e.window.obs[0, :2] * 30).astype(int)) for e in rubric.examples(10)]
    assert starts == [(21, 13), (28, 1), (11, 25)]
    assert [e.score for e in rubric.examples(10)] == [10, 6, 1]
    assert rubric.TASK == rubric.task(0) == "Reach the green goal in the top-right room."
    assert "up through the door" in rubric.examples(10)[0].why


@pytest.mark.parametrize("layout", [*range(1, 21), *range(100, 105)])
def test_each_layouts_examples_do_what_they_say_on_that_layout(layout):
    env = FourRoomsEnv(layout=layout)
    closer, wall, away = rubric.examples(10, layout)
    for e in (closer, wall, away):
        assert (np.rint(e.window.obs[e.window.mask, 2:] * 30) == env.goal).all()  # windows of this layout
    assert (closer.window.truth[closer.window.mask] == 1).all() and closer.score >= 9
    assert (wall.window.truth == 0).all() and wall.window.length == 10 and wall.score in (5, 6)
    assert (away.window.truth == -1).all() and away.window.length == 10 and away.score == 1
    assert any(tuple(c) in env.rooms.doors for c in closer.window.render_states[closer.window.mask])
    assert rubric.task(layout) == f"Reach the green goal in the {ROOM_NAMES[env.rooms.room(env.goal)]} room."


def test_the_examples_draw_on_their_layouts_map():
    w = rubric.examples(10, 102)[0].window
    spec = {"id": "FourRooms-v0", "kwargs": {"layout": 102}}
    request = RenderRequest(
        real_states(w.render_states, w.mask), w.mask, "FourRooms-v0", spec, obs=w.obs[w.mask]
    )
    cells = FourRooms(cell_pixels=1)(request).frames.frames[0][:30]
    assert (
        np.array_equal(cells == WALL, four_rooms_layout(102).walls())
        and cells[four_rooms_layout(102).goal] == GOAL_CELL
    )


@pytest.mark.parametrize("layout", [0, *range(100, 105)])
def test_the_goal_examples_walk_into_the_goal_from_each_open_side(layout):
    env = FourRoomsEnv(layout=layout)
    found = rubric.goal_examples(10, layout)
    sides = []
    for e in found:
        w, n = e.window, e.window.length
        assert (w.truth[w.mask] == 1).all() and e.score == 10 and n >= 5  # every step closer, at least half
        assert w.terminated  # the last step reaches the goal
        last = tuple(np.rint(w.obs[n - 1, :2] * 30).astype(int))
        assert tuple(np.rint(w.next_obs[n - 1, :2] * 30).astype(int)) == env.goal
        sides.append(tuple(np.subtract(last, env.goal)))
    open_sides = [tuple(m) for m in MOVES if not env.walls[env.goal[0] + m[0], env.goal[1] + m[1]]]
    assert sorted(sides) == sorted(open_sides)  # one from each side the goal can be entered from
    assert rubric.goal_example(10, layout).window.length == 10


def test_a_side_without_a_whole_windows_way_gets_a_shorter_walk():
    # layout 101's goal room is 11 rows by 7 columns: from above, the longest way in, each step closer, is 9
    above = rubric.goal_examples(10, 101)[0]
    assert above.window.length == 9 and above.score == 10 and "above" in above.why


def test_goal_sides_chooses_the_goal_examples_fit_examples_fits():
    from experiments.four_rooms import Args, goal_examples

    assert goal_examples(Args()) == []
    assert len(goal_examples(Args(fit_examples=True))) == 1
    assert len(goal_examples(Args(fit_examples=True, goal_sides=True))) == 4  # the report's goal is open on 4
    with pytest.raises(ValueError, match="set fit_examples as well"):
        goal_examples(Args(goal_sides=True))
    last = goal_examples(Args(fit_examples=True, goal_sides=True, goal_last=3))[4:]
    assert [(e.window.length, e.score) for e in last] == [(3, 7)] * 4  # 3 steps of 10 closer: the scorer's 7
    with pytest.raises(ValueError, match="set goal_sides as well"):
        goal_examples(Args(fit_examples=True, goal_last=3))
    with pytest.raises(ValueError, match="fewer steps than a window"):
        goal_examples(Args(fit_examples=True, goal_sides=True, goal_last=10))
