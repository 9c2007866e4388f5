"""Simulated people: their use of the scale, and a panel whose labels carry each person's name."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_four_rooms_windows

from labeller.people import THREE_PEOPLE, Panel, Person, StuckIsBad, make_scorer
from rp_callback.queue import FeedbackQueue
from rp_callback.window import Window


def test_a_person_uses_their_part_of_the_scale_with_their_levels_and_lapses():
    rng = np.random.default_rng(0)
    s_star = np.linspace(1, 10, 400)
    harsh = [Person("h", 1.0, 5.5).score(s, rng) for s in s_star]
    assert min(harsh) == 1 and max(harsh) <= 6 and all(float(x).is_integer() for x in harsh)
    coarse = {Person("c", levels=3).score(s, rng) for s in s_star}
    assert coarse == {1.0, 6.0, 10.0}  # 1, 5.5 (rounds to 6) and 10
    lapsing = np.array([Person("l", 8.0, 10.0, lapse=0.5).score(s, rng) for s in s_star])
    assert 0.25 < (lapsing < 8).mean() < 0.45  # half are random, of which 7 in 10 fall below 8: 0.35
    a, b = Person("g", 5.5, 10.0).slope_offset
    assert (a, b) == pytest.approx((0.5, 0.5))


def test_bad_people_are_refused():
    with pytest.raises(ValueError, match="scale_low"):
        Person("x", 6.0, 5.0)
    with pytest.raises(ValueError, match="distinct names"):
        Panel([Person("a"), Person("a")])


def test_a_panel_labels_each_window_under_one_persons_name(tmp_path):
    queue = FeedbackQueue(tmp_path / "q.sqlite")
    run = queue.ensure_run("r")
    queue.enqueue(run, random_four_rooms_windows(60), [0.0] * 60)
    panel = Panel(THREE_PEOPLE, -10, 10, seed=0)
    assert panel.label_pending(queue, run) == 60
    scored = queue.labels_since(0, run)
    names = [s.labeller for s in scored]
    assert set(names) == {"harsh", "generous", "careless"} and min(names.count(n) for n in set(names)) >= 10
    harsh = [s.score for s in scored if s.labeller == "harsh"]
    generous = [s.score for s in scored if s.labeller == "generous"]
    assert max(harsh) <= 6 and min(generous) >= 5


def test_standing_still_is_scored_low_by_the_stuck_is_bad_person():
    still = np.tile(np.array([[0.5, 0.5, 0.4, 0.9]], dtype=np.float32), (10, 1))
    w = Window(still, np.zeros(10, np.int64), still.copy(), np.ones(10, bool), truth=np.zeros(10))
    assert StuckIsBad().score(w) == 1.0
    assert make_scorer("discrete").score(w) == 6.0  # neutral: zero progress sits mid-scale (5.5, rounded)
    with pytest.raises(ValueError, match="choose one of"):
        make_scorer("psychic")
