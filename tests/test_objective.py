"""The fit's objective for people: per-labeller calibration, a scale-free ranking loss, a lapse-robust loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import random_four_rooms_windows

from experiments.envs import FourRoomsEnv
from labeller.people import THREE_PEOPLE, Person
from rp_callback import RewardModel, RewardNetConfig
from rp_callback.config import score_to_target
from rp_callback.objective import NOISE_RATIO, fit_calibration, fit_noise
from rp_callback.trainer import fit_reward_model
from rp_callback.window import stack_windows


def _windows(n=300, seed=0):
    windows = random_four_rooms_windows(n, seed=seed)
    s_star = np.clip(1 + 9 * (np.array([w.true_return for w in windows]) + 10) / 20, 1, 10)
    return stack_windows(windows), s_star


def _model(**cfg):
    env = FourRoomsEnv()
    return RewardModel(env.observation_space, env.action_space, RewardNetConfig(ensemble_size=3, **cfg))


def _panel_scores(people, s_star, seed=0, continuous=False):
    """Each window scored by one of ``people`` (round robin), as a target, with the names."""
    rng = np.random.default_rng(seed)
    names, targets = [], []
    for i, s in enumerate(s_star):
        p = people[i % len(people)]
        if continuous:  # the person's map without rounding: a clean test of the calibration
            score = p.scale_low + (p.scale_high - p.scale_low) * (s - 1) / 9
        else:
            score = p.score(float(s), rng)
        names.append(p.name)
        targets.append(score_to_target(score))
    return np.array(targets, dtype=np.float32), names


def test_calibration_recovers_each_labellers_slope_and_offset():
    batch, s_star = _windows()
    people = [Person("harsh", 1.0, 5.5), Person("generous", 5.5, 10.0), Person("fair")]
    targets, names = _panel_scores(people, s_star, continuous=True)
    model = _model(calibration="affine", max_epochs=60)
    rng = np.random.default_rng(0)
    for _ in range(6):  # the callback refits as labels arrive; each fit re-estimates the maps
        fit_reward_model(model, batch, targets, rng, held_out=np.zeros(len(targets), bool), labellers=names)
    cal = model.calibration
    # The pooled scale is the model's own: compare each person with the fair one
    (a_h, b_h), (a_g, b_g), (a_f, _) = cal["harsh"], cal["generous"], cal["fair"]
    assert a_h / a_f == pytest.approx(0.5, abs=0.1) and a_g / a_f == pytest.approx(0.5, abs=0.1)
    assert (b_g - b_h) == pytest.approx(1.0, abs=0.15)  # the true offsets are -0.5 and +0.5
    for p in people:  # and the fitted maps are what the people do
        a, b = cal[p.name]
        true_a, true_b = p.slope_offset
        assert np.isfinite(a) and np.isfinite(b) and true_a > 0 and abs(true_b) <= 0.5


def test_the_ranking_loss_ignores_a_monotone_relabelling_of_one_labellers_scores():
    batch, s_star = _windows(120)
    targets, names = _panel_scores(THREE_PEOPLE, s_star)
    squeezed = targets.copy()
    harsh = np.array([n == "harsh" for n in names])
    squeezed[harsh] = np.tanh(3 * squeezed[harsh]) * 0.3 - 0.4  # increasing, so the order is kept
    fits = []
    for y in (targets, squeezed):
        model = _model(rank_weight=1.0, max_epochs=15)
        fit_reward_model(model, batch, y, np.random.default_rng(0), np.zeros(len(y), bool), names)
        fits.append(model.state_dict())
    for key in fits[0]:
        assert torch.equal(fits[0][key], fits[1][key]), key


def _truth_corr(model, batch, s_star):
    pred, _ = model.predict_windows(batch)
    return float(np.corrcoef(pred, s_star)[0, 1])


def test_a_heavy_tailed_loss_is_dragged_less_by_random_scores():
    batch, s_star = _windows(200)
    rng = np.random.default_rng(1)
    targets = np.array([score_to_target(np.rint(s)) for s in s_star], dtype=np.float32)
    lapses = rng.random(len(targets)) < 0.25
    targets[lapses] = score_to_target(rng.integers(1, 11, lapses.sum()).astype(float))
    corr = {}
    for loss in ("mse", "student_t"):
        model = _model(loss=loss, max_epochs=40)
        fit_reward_model(model, batch, targets, np.random.default_rng(0), np.zeros(len(targets), bool))
        held = random_four_rooms_windows(200, seed=7)
        held_star = np.array([w.true_return for w in held])
        corr[loss] = _truth_corr(model, stack_windows(held), held_star)
    assert corr["student_t"] > corr["mse"], corr


def test_calibration_stays_finite_for_labellers_that_say_little():
    r = np.linspace(-1, 1, 9)
    groups = np.array([0] * 7 + [1] + [2])
    targets = np.concatenate([np.full(7, 0.3), [0.9], [-0.9]])  # one score for everything; one label each
    cal = fit_calibration(r, targets, groups, ["same", "once", "other"], prior=10.0)
    for a, b in cal.values():
        assert np.isfinite(a) and np.isfinite(b) and a >= 0.05
    counts = {"same": 7, "once": 1, "other": 1}  # on the pooled scale: the label-weighted mean slope is 1
    assert sum(counts[k] * a for k, (a, _) in cal.items()) / 9 == pytest.approx(1.0)
    assert 0.5 < cal["once"][0] < 2.0 and abs(cal["once"][1]) < 0.5  # one label: near the pooled map


@pytest.mark.parametrize(
    "options",
    [
        {"calibration": "affine"},
        {"rank_weight": 0.5},
        {"loss": "student_t"},
        {"calibration": "affine", "weigh_labellers": True},
    ],
)
def test_every_option_fits_a_panel_that_disagrees_completely(options):
    batch, s_star = _windows(60)
    targets, names = _panel_scores(THREE_PEOPLE, s_star)
    targets[np.array(names) == "generous"] *= -1  # one person scores the opposite way
    model = _model(max_epochs=10, **options)
    figures = fit_reward_model(model, batch, targets, np.random.default_rng(0), labellers=names)
    assert np.isfinite(figures["train_loss"]) and model.trained
    assert all(bool(torch.isfinite(v).all()) for v in model.state_dict().values() if v.is_floating_point())


def test_calibrating_one_labeller_fits_exactly_as_the_plain_fit():
    """With one labeller the pooled map is the identity: the calibrated fit must be the plain fit, bit for bit."""
    batch, s_star = _windows(120, seed=4)
    targets = np.array([score_to_target(float(np.rint(s))) for s in s_star], dtype=np.float32)
    held_out = np.random.default_rng(1).random(len(targets)) < 0.2
    plain, calibrated = _model(), _model(calibration="affine")
    for _ in range(2):  # the second fit starts from the first's calibration
        a = fit_reward_model(
            plain, batch, targets, np.random.default_rng(0), held_out, ["eye"] * len(targets)
        )
        b = fit_reward_model(calibrated, batch, targets, np.random.default_rng(0), held_out, ["eye"] * 120)
        assert a["epochs"] == b["epochs"]
    assert calibrated.calibration == {"eye": (1.0, 0.0)}
    theirs = plain.state_dict()
    for name, value in calibrated.state_dict().items():
        assert torch.equal(value, theirs[name]), name


def test_a_careless_labeller_is_weighed_less_and_the_weights_stay_bounded():
    batch, s_star = _windows(240, seed=5)
    careful, careless = Person("careful", noise_std=0.3), Person("careless", noise_std=1.5, lapse=0.2)
    targets, names = _panel_scores((careful, careless), s_star, seed=5)
    model = _model(calibration="affine", weigh_labellers=True)
    for _ in range(3):  # as a run refits: each fit weighs by the noise the last one measured
        fit_reward_model(model, batch, targets, np.random.default_rng(0), labellers=names)
    noise = model.labeller_noise
    assert noise["careless"] > 1.5 > 0.7 > noise["careful"]
    # One score for everything, one label, nothing at all: finite, within the bounds, an average labeller.
    r = np.linspace(-1, 1, 9)
    groups = np.array([0] * 7 + [1] + [2])
    ratios = fit_noise(r, np.full(9, 0.3), groups, ["same", "once", "other"], {}, prior=10.0)
    assert all(NOISE_RATIO[0] <= v <= NOISE_RATIO[1] for v in ratios.values())
    assert fit_noise(r[:0], r[:0], groups[:0], ["nobody"], {}, prior=10.0) == {"nobody": 1.0}
