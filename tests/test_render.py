import io

import numpy as np
import pytest
from conftest import random_four_rooms_windows
from PIL import Image

from labeller.render import (
    AGENT,
    TRAIL,
    Clip,
    FourRoomsRenderer,
    NoRendererError,
    RendererEntry,
    default_renderers,
    encode_gif,
    real_states,
)


def _frames_and_durations(gif: bytes) -> tuple[int, list[int], int]:
    im = Image.open(io.BytesIO(gif))
    durations = []
    for i in range(im.n_frames):
        im.seek(i)
        durations.append(im.info["duration"])
    return im.n_frames, durations, im.info.get("loop", -1)


def test_one_frame_per_real_step_even_when_the_agent_stands_still():
    states = np.array([[28, 1], [28, 1], [28, 1], [27, 1], [27, 1], [0, 0], [0, 0]], dtype=np.int64)
    mask = np.array([True] * 5 + [False] * 2)
    real = real_states(states, mask)
    clip = FourRoomsRenderer(cell_pixels=4)(real)
    assert clip.frames.shape[0] == 5 and clip.frames.dtype == np.uint8
    n, durations, loop = _frames_and_durations(encode_gif(clip, frame_ms=100, last_frame_ms=900))
    assert n == 5
    assert durations == [100, 100, 100, 100, 900]
    assert loop == 0


def test_frame_i_shows_the_cell_recorded_at_step_i_and_a_faint_trail():
    px = 4
    states = np.array([[28, 1], [27, 1], [26, 1]])
    clip = FourRoomsRenderer(cell_pixels=px)(states)
    last = clip.frames[-1]
    assert last[26 * px + 1, 1 * px + 1] == AGENT
    assert last[27 * px + 1, 1 * px + 1] == TRAIL and last[28 * px + 1, 1 * px + 1] == TRAIL
    assert clip.frames[0][28 * px + 1, 1 * px + 1] == AGENT
    assert clip.frames[0][27 * px + 1, 1 * px + 1] != TRAIL  # the future is not drawn


def test_recorded_four_rooms_windows_render_with_their_length():
    registry = default_renderers(cell_pixels=6)
    for w in random_four_rooms_windows(4):
        real = real_states(w.render_states, w.mask)
        entry = registry.find("", real)  # the callback stores no env id for a VecEnv: found by state shape
        n, _, _ = _frames_and_durations(entry.gif(real))
        assert n == w.length


def test_registry_by_id_prefix_fallback_and_refusal():
    registry = default_renderers()
    cells = np.zeros((3, 2), dtype=np.int64)
    assert registry.find("experiments:FourRooms-v0", cells).name.startswith("four-rooms")
    # qpos/qvel states of an unknown id fall back on the Hopper renderer; other shapes have none
    assert registry.find("Hopper-v5", np.zeros((3, 12))).name.startswith("hopper")
    with pytest.raises(NoRendererError, match="no renderer"):
        registry.find("Walker2d-v5", np.zeros((3, 18)))
    with pytest.raises(NoRendererError):
        real_states(None, np.ones(3, dtype=bool))


def test_a_new_renderer_can_be_registered():
    registry = default_renderers()

    def bars(states: np.ndarray) -> Clip:
        frames = np.zeros((len(states), 8, 8), dtype=np.uint8)
        for i in range(len(states)):
            frames[i, :, : i + 1] = 1
        return Clip(frames, np.array([(0, 0, 0), (255, 255, 255)], dtype=np.uint8))

    registry.register("Hopper-v5", RendererEntry("hopper", "a hopper", lambda s: encode_gif(bars(s))))
    entry = registry.find("Hopper-v5", np.zeros((4, 12)))
    assert _frames_and_durations(entry.gif(np.zeros((4, 12))))[0] == 4


def test_cells_off_the_map_are_refused():
    with pytest.raises(NoRendererError, match="outside"):
        FourRoomsRenderer()(np.array([[3, 40]]))


def test_default_registry_plays_at_the_configured_speed():
    entry = default_renderers(cell_pixels=4, frame_ms=200, last_frame_ms=1500).find(
        "FourRooms-v0", np.zeros((3, 2))
    )
    assert "200ms" in entry.name  # playback settings are part of the cache key
    n, durations, loop = _frames_and_durations(entry.gif(np.array([[28, 1], [27, 1], [26, 1]])))
    assert (n, durations, loop) == (3, [200, 200, 1500], 0)
