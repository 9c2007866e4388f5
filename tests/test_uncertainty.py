import numpy as np
import pytest

from rp_callback.config import FeedbackConfig
from rp_callback.uncertainty import UncertaintyGate


def test_budget_gate_spends_at_most_the_budget_on_schedule():
    cfg = FeedbackConfig(label_budget=100, budget_horizon=0.5, initial_fraction=0.1)
    gate = UncertaintyGate(cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    total, asked = 100_000, []
    for step in range(0, total + 1, 2048):
        gate.select(rng.random(200), step, total)
        asked.append(gate.asked)
        assert gate.asked <= gate.allowed(step, total) <= 100
    assert asked[0] == 10 and asked[-1] == 100
    assert np.all(np.diff(asked) >= 0)
    assert gate.allowed(50_000, total) == 100  # all of it by the horizon


def test_picks_the_most_uncertain_plus_a_uniform_share():
    cfg = FeedbackConfig(label_budget=1000, initial_fraction=1.0, uniform_fraction=0.25)
    gate = UncertaintyGate(cfg, np.random.default_rng(0))
    var = np.arange(100, dtype=float)
    d = gate.select(var, 0, 1000)
    assert len(d.picked) == 100  # room for all: everything is asked
    gate = UncertaintyGate(
        FeedbackConfig(label_budget=8, initial_fraction=1.0, uniform_fraction=0.25), np.random.default_rng(0)
    )
    d = gate.select(var, 0, 1000)
    assert d.picked[:6].tolist() == [99, 98, 97, 96, 95, 94]
    assert len(set(d.picked.tolist())) == 8 and all(p < 94 for p in d.picked[6:])
    assert d.threshold == 94.0


def test_return_share_takes_the_windows_the_model_pays_most_for():
    var = np.arange(100, dtype=float)  # window i: variance i
    returns = -np.arange(100, dtype=float)  # the least uncertain windows are predicted best
    cfg = FeedbackConfig(label_budget=8, initial_fraction=1.0, uniform_fraction=0.25, return_fraction=0.25)
    d = UncertaintyGate(cfg, np.random.default_rng(0)).select(var, 0, 1000, returns=returns)
    assert d.picked[:4].tolist() == [99, 98, 97, 96]  # by variance
    assert d.picked[4:6].tolist() == [0, 1]  # by predicted return, among the rest
    assert len(set(d.picked.tolist())) == 8 and all(2 <= p < 96 for p in d.picked[6:])  # uniform
    assert d.threshold == 96.0
    with pytest.raises(ValueError, match="predicted returns"):
        UncertaintyGate(cfg, np.random.default_rng(0)).select(var, 0, 1000)


def test_terminal_share_asks_first_for_the_windows_that_end_their_episode():
    var = np.arange(100, dtype=float)
    terminal = np.zeros(100, dtype=bool)
    terminal[[3, 7, 50]] = True  # three windows that reach the goal, none among the most uncertain
    cfg = FeedbackConfig(label_budget=8, initial_fraction=1.0, uniform_fraction=0.25, terminal_fraction=0.25)
    d = UncertaintyGate(cfg, np.random.default_rng(0)).select(var, 0, 1000, terminal=terminal)
    assert d.picked[:2].tolist() == [50, 7]  # a quarter of 8, most uncertain first
    assert d.picked[2:6].tolist() == [99, 98, 97, 96]  # the variance share of the other 6
    assert len(set(d.picked.tolist())) == 8 and 3 not in d.picked[2:6]
    # at least one, however few the picks; none where no candidate ends an episode
    one = FeedbackConfig(label_budget=2, initial_fraction=1.0, uniform_fraction=0.0, terminal_fraction=0.1)
    d = UncertaintyGate(one, np.random.default_rng(0)).select(var, 0, 1000, terminal=terminal)
    assert d.picked.tolist() == [50, 99]
    d = UncertaintyGate(one, np.random.default_rng(0)).select(
        var, 0, 1000, terminal=np.zeros(100, dtype=bool)
    )
    assert d.picked.tolist() == [99, 98]
    # off (the default): the same picks as without the flags
    off = FeedbackConfig(label_budget=8, initial_fraction=1.0, uniform_fraction=0.25)
    a = UncertaintyGate(off, np.random.default_rng(0)).select(var, 0, 1000, terminal=terminal)
    b = UncertaintyGate(off, np.random.default_rng(0)).select(var, 0, 1000)
    assert a.picked.tolist() == b.picked.tolist()


def test_the_first_terminal_windows_are_asked_whatever_their_variance_then_no_more():
    var = np.arange(100, dtype=float)
    terminal = np.zeros(100, dtype=bool)
    terminal[[3, 7]] = True  # two goal windows the ensemble is sure about
    cfg = FeedbackConfig(label_budget=50, initial_fraction=1.0, uniform_fraction=0.0, terminal_first=3)
    gate = UncertaintyGate(cfg, np.random.default_rng(0))
    d = gate.select(var, 0, 1000, terminal=terminal)
    assert d.picked[:2].tolist() == [7, 3] and d.picked[2:5].tolist() == [99, 98, 97]
    assert gate.terminal_asked == 2 and len(d.picked) == 50
    gate.asked = 0  # room for more: one terminal window is still owed, then none
    d = gate.select(var, 0, 1000, terminal=terminal)
    assert d.picked[0] == 7 and 3 not in d.picked.tolist() and gate.terminal_asked == 3
    gate.asked = 0
    d = gate.select(var, 0, 1000, terminal=terminal)
    assert d.picked[:3].tolist() == [99, 98, 97] and gate.terminal_asked == 3
    # never beyond what the schedule allows at that gate
    one = FeedbackConfig(label_budget=1, initial_fraction=1.0, uniform_fraction=0.0, terminal_first=3)
    d = UncertaintyGate(one, np.random.default_rng(0)).select(var, 0, 1000, terminal=terminal)
    assert d.picked.tolist() == [7] and d.forced == 1
    # threshold mode: asked whatever their variance, even when no window is above the threshold
    low = FeedbackConfig(
        gate="threshold", threshold=1e9, label_budget=50, uniform_fraction=0.0, terminal_first=3
    )
    d = UncertaintyGate(low, np.random.default_rng(0)).select(var, 0, 1000, terminal=terminal)
    assert d.picked.tolist() == [7, 3] and d.forced == 2
    # terminal_fraction's picks count toward terminal_first's
    both = FeedbackConfig(
        label_budget=40, initial_fraction=1.0, uniform_fraction=0.0, terminal_fraction=0.25, terminal_first=1
    )
    gate = UncertaintyGate(both, np.random.default_rng(0))
    d = gate.select(var, 0, 1000, terminal=terminal)
    assert d.picked[:2].tolist() == [7, 3] and d.forced == 2 and gate.terminal_asked == 2
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="terminal_first"):
            FeedbackConfig(terminal_first=bad)


def test_no_return_share_draws_exactly_what_it_drew_before():
    var = np.random.default_rng(3).random(50)
    cfg = FeedbackConfig(label_budget=10, initial_fraction=1.0, uniform_fraction=0.3)
    a = UncertaintyGate(cfg, np.random.default_rng(0)).select(var, 0, 1000)
    b = UncertaintyGate(cfg, np.random.default_rng(0)).select(var, 0, 1000, returns=np.zeros(50))
    assert a.picked.tolist() == b.picked.tolist()


def test_threshold_gate_asks_above_the_line_only_within_budget():
    cfg = FeedbackConfig(gate="threshold", threshold=0.5, label_budget=None, uniform_fraction=0.0)
    gate = UncertaintyGate(cfg, np.random.default_rng(0))
    d = gate.select(np.array([0.1, 0.9, 0.6, 0.4]), 0, 10)
    assert sorted(d.picked.tolist()) == [1, 2]
    capped = UncertaintyGate(
        FeedbackConfig(gate="threshold", threshold=0.0, label_budget=3, uniform_fraction=0.0),
        np.random.default_rng(0),
    )
    for _ in range(3):
        capped.select(np.ones(2), 0, 10)
    assert capped.asked == 3


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"label_budget": 0}, "label_budget"),
        ({"window_len": 0}, "window_len"),
        ({"gate": "budget", "label_budget": None}, "budget"),
        ({"uniform_fraction": 1.5}, "uniform_fraction"),
        ({"uniform_fraction": 0.5, "return_fraction": 0.6}, "return_fraction"),
        ({"return_fraction": -0.1}, "return_fraction"),
        ({"terminal_fraction": 1.5}, "terminal_fraction"),
    ],
)
def test_bad_config_says_what_to_change(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FeedbackConfig(**kwargs)


def test_refits_can_thin_out_as_the_label_set_grows(tmp_path):
    from rp_callback import TrajectoryFeedbackCallback

    cb = TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", retrain_every=10, retrain_growth=0.2)
    cb.reward_model = type("M", (), {"trained": True})()
    cb.gate = type("G", (), {"asked": 120})()  # the budget (200) not yet asked: no last labels to fit
    cb.labels.windows = [None] * 115  # type: ignore[list-item]
    cb._labels_at_fit = 100
    assert not cb._refit_due()  # 15 new labels, but 20% of 100 is 20
    cb.labels.windows = [None] * 120  # type: ignore[list-item]
    assert cb._refit_due()
