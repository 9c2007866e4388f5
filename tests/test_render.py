"""Frames to GIFs, and the study envs' renderers (``experiments/renderers.py``)."""

import io

import numpy as np
import pytest
from conftest import random_four_rooms_windows
from PIL import Image

from experiments.envs import four_rooms_layout, four_rooms_walls, random_walk_windows
from experiments.renderers import (
    AGENT,
    BUMP,
    FLOOR,
    GOAL_CELL,
    START,
    TRAIL,
    TRAIL_SHADES,
    WALL,
    FourRooms,
    FourRoomsRenderer,
)
from labeller.render import (
    Clip,
    NoRendererError,
    Rendered,
    RenderRequest,
    encode_gif,
    encode_rgb,
    fade_clip,
    real_states,
    slow_motion_ms,
)


def frames_and_durations(gif: bytes) -> tuple[int, list[int], int]:
    im = Image.open(io.BytesIO(gif))
    durations = []
    for i in range(im.n_frames):
        im.seek(i)
        durations.append(im.info["duration"])
    return im.n_frames, durations, im.info.get("loop", -1)


def _request(states, context=None):
    states = np.asarray(states)
    return RenderRequest(states, np.ones(len(states), dtype=bool), "FourRooms-v0", context=context)


def test_one_frame_per_real_step_even_when_the_agent_stands_still():
    states = np.array([[28, 1], [28, 1], [28, 1], [27, 1], [27, 1], [0, 0], [0, 0]], dtype=np.int64)
    mask = np.array([True] * 5 + [False] * 2)
    real = real_states(states, mask)
    clip = FourRoomsRenderer(cell_pixels=4)(real)
    assert clip.frames.shape[0] == 5 and clip.frames.dtype == np.uint8
    n, durations, loop = frames_and_durations(encode_gif(clip, frame_ms=100, last_frame_ms=900))
    assert n == 5
    assert durations == [100, 100, 100, 100, 900]
    assert loop == 0


def test_frame_i_shows_the_cell_recorded_at_step_i_and_a_faint_trail():
    px = 4
    states = np.array([[28, 1], [27, 1], [26, 1]])
    clip = FourRoomsRenderer(cell_pixels=px)(states)
    last = clip.frames[-1]
    assert last[26 * px + 1, 1 * px + 1] == AGENT
    newer, older = last[27 * px + 1, 1 * px + 1], last[28 * px + 1, 1 * px + 1]
    assert TRAIL <= older < newer < TRAIL + TRAIL_SHADES  # the trail is darker where the agent went later
    assert clip.frames[0][28 * px + 1, 1 * px + 1] == AGENT
    assert clip.frames[0][27 * px + 1, 1 * px + 1] == FLOOR  # the future is not drawn


def test_the_window_starts_with_its_start_cell_and_a_bump_shows():
    px = 4
    obs = np.array([[28, 1, 11, 27], [27, 1, 11, 27], [27, 1, 11, 27]], dtype=np.float32) / 30
    request = RenderRequest(np.array([[27, 1], [27, 1], [26, 1]]), np.ones(3, bool), "FourRooms-v0", obs=obs)
    rendered = FourRooms(cell_pixels=px)(request)
    frames = rendered.frames.frames
    assert len(frames) == 4 and rendered.context_frames == 0  # frame 0: where the window starts
    assert frames[0][28 * px + 1, 1 * px + 1] == AGENT
    assert frames[2][27 * px + 1, 1 * px + 1] == BUMP  # the second step did not move the agent
    assert frames[3][28 * px + 1, 1 * px + 1] == START


def test_recorded_four_rooms_windows_render_with_their_length():
    renderer = FourRooms(cell_pixels=6)
    for w in random_four_rooms_windows(4):
        states = real_states(w.render_states, w.mask)
        request = RenderRequest(states, w.mask, "FourRooms-v0", obs=w.obs[w.mask])
        gif = renderer(request).to_gif(300, 1200)
        assert frames_and_durations(gif)[0] == w.length + 1  # where it starts, then one frame a step


def test_context_frames_come_first_faded_and_leave_no_trail():
    px = 4
    rendered = FourRooms(cell_pixels=px)(_request([[26, 1], [25, 1]], context=np.array([[28, 1], [27, 1]])))
    clip = rendered.frames
    assert isinstance(clip, Clip) and rendered.context_frames == 2 and len(clip.frames) == 4
    assert clip.frames[2][27 * px + 1, 1 * px + 1] != TRAIL  # the context leaves no trail in the window
    faded = fade_clip(clip, 2)
    assert len(faded.palette) == 2 * len(clip.palette)
    assert (faded.frames[:2] >= len(clip.palette)).all() and (faded.frames[2:] < len(clip.palette)).all()
    assert (faded.palette[len(clip.palette) :] >= clip.palette).all()  # lighter
    assert frames_and_durations(rendered.to_gif(200, 1000))[0] == 4


def test_cells_off_the_map_are_refused():
    with pytest.raises(NoRendererError, match="outside"):
        FourRoomsRenderer()(np.array([[3, 40]]))


def test_rgb_frames_encode_with_the_context_faded():
    frames = np.zeros((5, 12, 16, 3), dtype=np.uint8)
    frames[:, :, :, 0] = np.arange(5)[:, None, None] * 40
    gif = encode_rgb(frames, 40, 600, n_context=2)
    n, durations, _ = frames_and_durations(gif)
    assert n == 5 and durations == [40, 40, 40, 40, 600]
    im = Image.open(io.BytesIO(gif))
    first = np.asarray(im.convert("RGB"), dtype=int)
    im.seek(3)
    window = np.asarray(im.convert("RGB"), dtype=int)
    assert first.mean() > 120 > window.mean()  # faded toward white


def test_rendered_accepts_gif_bytes_or_frames_and_refuses_anything_else():
    gif = encode_rgb(np.zeros((2, 4, 4, 3), dtype=np.uint8), 100, 100)
    assert Rendered("x", gif=gif).to_gif(300, 1200) == gif
    with pytest.raises(NoRendererError, match="not a GIF"):
        Rendered("x", gif=b"PNG").to_gif(300, 1200)
    with pytest.raises(NoRendererError, match="neither"):
        Rendered("x").to_gif(300, 1200)


def test_slow_motion_plays_a_window_for_at_least_a_second():
    assert slow_motion_ms(0.008, 25) == 40  # Hopper: 25 steps, 5x slower
    assert slow_motion_ms(0.02, 10) == 100  # CartPole
    assert slow_motion_ms(0.2, 10) == 200  # Acrobot: real time is slow enough


def test_a_window_is_drawn_on_its_runs_layout_and_a_goal_of_another_map_is_refused():
    px = 2
    rooms = four_rooms_layout(7)
    w = random_walk_windows(1, seed=0, layout=7)[0]
    states, obs = real_states(w.render_states, w.mask), w.obs[w.mask]
    spec = {"id": "FourRooms-v0", "kwargs": {"truth": "progress", "layout": 7}}
    clip = FourRooms(cell_pixels=px)(RenderRequest(states, w.mask, "FourRooms-v0", spec, obs=obs)).frames
    cells = clip.frames[0][: 30 * px : px, ::px]  # one pixel per cell
    assert np.array_equal(cells == WALL, rooms.walls()) and cells[rooms.goal] == GOAL_CELL
    assert not np.array_equal(rooms.walls(), four_rooms_walls())
    with pytest.raises(NoRendererError, match="layout 0"):  # a spec without the layout: the report's map
        FourRooms(cell_pixels=px)(RenderRequest(states, w.mask, "FourRooms-v0", obs=obs))
    with pytest.raises(NoRendererError, match="layout"):
        FourRooms()(RenderRequest(states, w.mask, "FourRooms-v0", {"kwargs": {"layout": -3}}, obs=obs))
