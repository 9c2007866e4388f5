"""The four-rooms task, rubric and examples the page shows: built on the run's layout."""

import numpy as np
import pytest

from experiments import four_rooms_rubric as rubric
from experiments.envs import ROOM_NAMES, FourRoomsEnv, four_rooms_layout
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
