import numpy as np
import pytest
from conftest import random_four_rooms_windows

from labeller.scorer import SimulatedScorer
from rp_callback.queue import FeedbackQueue
from rp_callback.window import Window


def test_discrete_reaches_all_of_1_to_10_and_only_those():
    s = SimulatedScorer("discrete", low=-10, high=10)
    scores = {s.score_return(r) for r in np.linspace(-12, 12, 2001)}
    assert scores == {float(i) for i in range(1, 11)}
    assert s.score_return(-10) == 1 and s.score_return(10) == 10 and s.score_return(0) in (5.0, 6.0)


def test_continuous_is_the_affine_map_clipped():
    s = SimulatedScorer("continuous", low=-10, high=0)
    assert s.score_return(-10) == 1 and s.score_return(0) == 10 and s.score_return(-5) == pytest.approx(5.5)
    assert s.score_return(-50) == 1 and s.score_return(3) == 10


def test_noisy_is_integer_clipped_and_seeded():
    a = SimulatedScorer("noisy", -10, 10, noise_std=2.0, seed=3)
    b = SimulatedScorer("noisy", -10, 10, noise_std=2.0, seed=3)
    xs = [a.score_return(r) for r in np.linspace(-10, 10, 500)]
    assert xs == [b.score_return(r) for r in np.linspace(-10, 10, 500)]
    assert set(xs) <= {float(i) for i in range(1, 11)}
    clean = [SimulatedScorer("discrete", -10, 10).score_return(r) for r in np.linspace(-10, 10, 500)]
    assert 1.0 < np.std(np.subtract(xs, clean)) < 2.5


def test_bad_settings_and_missing_truth():
    with pytest.raises(ValueError, match="mode"):
        SimulatedScorer("perfect")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="noise_std"):
        SimulatedScorer("noisy")
    with pytest.raises(ValueError, match="high"):
        SimulatedScorer(low=1, high=1)
    w = Window(np.zeros((2, 1)), np.zeros(2), np.zeros((2, 1)), np.ones(2, bool))
    with pytest.raises(ValueError, match="truth_key"):
        SimulatedScorer().score(w)


def test_label_pending_goes_through_the_queue(tmp_path):
    q = FeedbackQueue(tmp_path / "q.sqlite")
    run = q.ensure_run("r")
    windows = random_four_rooms_windows(6)
    q.enqueue(run, windows, [0.0] * 6)
    s = SimulatedScorer("discrete", -10, 10)
    assert s.label_pending(q, run) == 6
    got = q.labels_since(0, run)
    assert [g.score for g in got] == [s.score(w) for w in windows]
    assert {q.window_row(g.window_id).status for g in got} == {"labelled"}
