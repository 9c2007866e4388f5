import numpy as np
import pytest
from conftest import random_four_rooms_windows

from rp_callback.examples import LabelExample


def test_an_example_round_trips_through_json_without_its_truth():
    (w,) = random_four_rooms_windows(1, window_len=6)
    data = LabelExample(w, 7, "closer, then a bump").to_json()
    assert "truth" not in data and data["score"] == 7.0
    back = LabelExample.from_json(data)
    assert (back.score, back.why, back.render_kind) == (7.0, "closer, then a bump", "")
    np.testing.assert_array_equal(back.window.render_states, w.render_states[w.mask])
    np.testing.assert_allclose(back.window.obs, w.obs[w.mask])
    assert back.window.truth is None and back.window.length == w.length and back.window.digest() == w.digest()


def test_an_example_needs_a_score_on_the_scale_and_something_to_draw():
    (w,) = random_four_rooms_windows(1)
    with pytest.raises(ValueError, match="from 1 to 10"):
        LabelExample(w, 11, "too good")
    with pytest.raises(ValueError, match="render states"):
        LabelExample(w.__class__(w.obs, w.actions, w.next_obs, w.mask), 5, "nothing to draw")
