"""The fit's hand-written gradient and flat Adam give what autograd and torch's Adam give, bit for bit."""

import copy

import numpy as np
import pytest
import torch
from conftest import random_four_rooms_windows
from gymnasium import spaces

from experiments.envs import FourRoomsEnv
from labeller.scorer import SimulatedScorer
from rp_callback.config import RewardNetConfig
from rp_callback.reward_net import RewardModel, _to_tensors, still_steps, window_endpoints
from rp_callback.trainer import (
    SMALLEST_NORMAL,
    LabelSet,
    _Adam,
    _FlatParameters,
    _flush_subnormals,
    _loss_and_gradients,
    _mse,
    _net_inputs,
    _returns,
    _update_statistics,
    fit_reward_model,
    subnormal_count,
)
from rp_callback.window import stack_windows

ENV = FourRoomsEnv()
BOX_OBS = spaces.Box(-np.inf, np.inf, (11,), np.float32)  # unbounded: standardised on the labelled steps
BOX_ACT = spaces.Box(-1.0, 1.0, (3,), np.float32)

CASES = [
    pytest.param("four_rooms", "potential", {}, id="potential"),
    pytest.param("four_rooms", "free", {}, id="free"),
    pytest.param("four_rooms", "sas", {}, id="sas"),
    pytest.param("box", "sas", {"ensemble_size": 3, "hidden": (16, 16, 16)}, id="sas-box-deep"),
    pytest.param("box", "potential", {"prior_scale": 0.0, "hidden": (32,)}, id="potential-box-noprior"),
    pytest.param("four_rooms", "free", {"ensemble_size": 1, "bootstrap": False}, id="free-one-member"),
    pytest.param("four_rooms", "potential", {"still_cost": True}, id="potential-still-cost"),
]


def _endpoints(model, t):
    """What the fit gathers once for the potential form: the end states (and still steps) of every window."""
    t["start"], t["end"] = window_endpoints(t["obs"], t["next_obs"], t["mask"])
    if model.still_raw is not None:
        t["still"] = (still_steps(t["obs"], t["next_obs"]) & t["mask"]).sum(-1).float()


def _setup(env, form, extra, n):
    cfg = RewardNetConfig(form=form, **extra)
    if env == "four_rooms":
        model = RewardModel(ENV.observation_space, ENV.action_space, cfg, seed=1)
        scorer = SimulatedScorer("discrete", -10, 10)
        labels = LabelSet()
        for w in random_four_rooms_windows(n, seed=n):
            labels.add(w, scorer.score(w))
        batch, y = labels.batch()
        return model, batch, y
    model = RewardModel(BOX_OBS, BOX_ACT, cfg, seed=1)
    rng = np.random.default_rng(n)
    obs = rng.normal(size=(n, 10, 11)).astype(np.float32)
    batch = {
        "obs": obs,
        "actions": rng.uniform(-1, 1, (n, 10, 3)).astype(np.float32),
        "next_obs": np.concatenate([obs[:, 1:], rng.normal(size=(n, 1, 11)).astype(np.float32)], 1),
        "mask": np.arange(10)[None] < rng.integers(2, 11, n)[:, None],
    }
    return model, batch, rng.uniform(-1, 1, n).astype(np.float32)


def _autograd_fit(model, batch, targets, rng):
    """The fit as plain autograd and torch's Adam over the separate parameters: the reference."""
    cfg = model.config
    n = len(targets)
    order = rng.permutation(n)
    n_val = int(round(n * cfg.val_fraction)) if n >= 10 else 0
    val_idx, train_idx = order[:n_val], order[n_val:]
    model.restandardize(batch["obs"][train_idx][batch["mask"][train_idx]])  # as the fit does
    t = _to_tensors(batch)
    if cfg.form == "potential":
        _endpoints(model, t)
    y = torch.as_tensor(targets)
    k, n_tr = cfg.ensemble_size, len(train_idx)
    members = np.stack(
        [
            rng.choice(train_idx, n_tr, replace=True)
            if cfg.bootstrap and k > 1
            else rng.permutation(train_idx)
            for _ in range(k)
        ]
    )
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    best_loss, best_state, bad = float("inf"), None, 0
    bs = min(cfg.batch_size, n_tr)
    for _ in range(cfg.max_epochs):
        losses = []
        for _ in range(max(-(-n_tr // bs), cfg.min_updates_per_epoch)):
            idx = torch.as_tensor(np.take_along_axis(members, rng.integers(n_tr, size=(k, bs)), axis=1))
            loss = ((_returns(model, t, idx) - y[idx]) ** 2).mean(1).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item() / k)
        for q in model.parameters():  # subnormals to zero, as the fit does at each epoch's end
            _flush_subnormals(q.data, opt.state[q]["exp_avg"], opt.state[q]["exp_avg_sq"])
        monitor = _mse(model, t, y, val_idx) if n_val else float(np.mean(losses))
        if monitor < best_loss:
            best_loss, best_state, bad = monitor, copy.deepcopy(model.state_dict()), 0
        else:
            bad += 1
            if bad >= cfg.patience:
                break
    model.load_state_dict(best_state)
    _update_statistics(model, t, batch["mask"].astype(bool), n)


@pytest.mark.parametrize(("env", "form", "extra"), CASES)
def test_the_written_out_gradient_is_autograds(env, form, extra):
    model, batch, y = _setup(env, form, extra, 60)
    model.feat.fit(batch["obs"][batch["mask"]])
    t = _to_tensors(batch)
    if form == "potential":
        _endpoints(model, t)
    targets = torch.as_tensor(y)
    gen = np.random.default_rng(0)
    params = [*model.net.weights, *model.net.biases, model.offset]
    if model.still_raw is not None:
        with torch.no_grad():
            model.still_raw.fill_(-1.0)  # a cost the gradient is not tiny at
        params.append(model.still_raw)
    for bs in (1, 7, 48):
        idx = torch.as_tensor(gen.integers(60, size=(model.config.ensemble_size, bs)))
        model.zero_grad(set_to_none=True)
        loss = ((_returns(model, t, idx) - targets[idx]) ** 2).mean(1).sum()
        loss.backward()
        with _FlatParameters(model) as flat:
            written = _loss_and_gradients(model, _net_inputs(model, t), targets, idx, flat)
            extra = [flat.still_grad] if flat.still_grad is not None else []
            grads = [g.clone() for g in (*flat.w_grads, *flat.b_grads, flat.offset_grad, *extra)]
        assert torch.equal(written, loss.detach())
        for p, g in zip(params, grads, strict=True):
            assert torch.equal(g, p.grad), (bs, p.shape)


@pytest.mark.parametrize(("env", "form", "extra"), CASES)
def test_a_fit_is_the_autograd_fit_bit_for_bit(env, form, extra):
    """Fresh fit, then a warm refit: the same weights, statistics, losses and generator state."""
    ours, batch, y = _setup(env, form, extra, 80)
    ref = copy.deepcopy(ours)
    rng_ours, rng_ref = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(2):
        assert fit_reward_model(ours, batch, y, rng_ours)["epochs"] > 1
        _autograd_fit(ref, batch, y, rng_ref)
        assert rng_ours.bit_generator.state == rng_ref.bit_generator.state
        theirs = ref.state_dict()
        for name, value in ours.state_dict().items():
            assert torch.equal(value, theirs[name]), name


@pytest.mark.parametrize("weight_decay", [0.0, 1e-4, 0.1])
def test_the_written_out_adam_is_torchs(weight_decay):
    """Steps on gradients from 1e-3 to 1e3 in size: the same parameters and moments as torch's Adam, every step."""
    gen = torch.Generator().manual_seed(0)
    ours = torch.nn.Parameter(torch.randn(1000, generator=gen))
    theirs = torch.nn.Parameter(ours.detach().clone())
    opt = _Adam(ours, lr=3e-3, weight_decay=weight_decay)
    ref = torch.optim.Adam([theirs], lr=3e-3, weight_decay=weight_decay)
    for i in range(300):
        grad = torch.randn(1000, generator=gen) * 10.0 ** (i % 7 - 3)
        ours.grad, theirs.grad = grad.clone(), grad.clone()
        opt.step()
        ref.step()
        assert torch.equal(ours, theirs), i
    assert torch.equal(opt.exp_avg, ref.state[theirs]["exp_avg"])
    assert torch.equal(opt.exp_avg_sq, ref.state[theirs]["exp_avg_sq"])
    ours.grad = None
    with pytest.raises(RuntimeError, match="needs the parameter's gradient"):
        opt.step()


def test_a_fit_runs_on_fit_threads_and_gives_the_caller_its_thread_count_back(monkeypatch):
    import rp_callback.trainer as trainer

    seen = []
    fit = trainer._fit
    monkeypatch.setattr(trainer, "_fit", lambda *a: seen.append(torch.get_num_threads()) or fit(*a))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        for threads in (1, 0):  # 0: the caller's
            model, batch, y = _setup("four_rooms", "potential", {"fit_threads": threads}, 20)
            fit_reward_model(model, batch, y, np.random.default_rng(0))
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert seen == [1, 2]
    with pytest.raises(ValueError, match="fit_threads"):
        RewardNetConfig(fit_threads=-1)


def test_a_fit_gives_the_parameters_their_own_storage_back():
    model, batch, y = _setup("four_rooms", "potential", {}, 40)
    before = [p.data_ptr() for p in model.parameters()]
    fit_reward_model(model, batch, y, np.random.default_rng(0))
    assert [p.data_ptr() for p in model.parameters()] == before
    assert all(p.untyped_storage().nbytes() == p.numel() * 4 for p in model.parameters())


def test_a_model_with_other_trainable_parameters_is_refused():
    model, batch, y = _setup("four_rooms", "potential", {}, 20)
    model.extra = torch.nn.Parameter(torch.zeros(3))
    with pytest.raises(TypeError, match="weights, biases and offsets .and still costs.: all of them"):
        fit_reward_model(model, batch, y, np.random.default_rng(0))


def test_a_fit_leaves_no_subnormal_and_predicts_what_keeping_them_would(monkeypatch):
    """Dead units' weights decay into subnormals, which the CPU computes with slowly: the fit zeroes them."""
    import rp_callback.trainer as trainer

    model, batch, y = _setup("four_rooms", "potential", {}, 80)
    with torch.no_grad():  # two dead hidden units whose weights have decayed to subnormals
        model.net.weights[1][:, :, :2] = 1e-39
        model.net.weights[2][:, :2] = -1e-39
        model.net.biases[1][..., :2] = -1.0
    kept = copy.deepcopy(model)
    fit_reward_model(model, batch, y, np.random.default_rng(0))
    assert subnormal_count(*model.parameters()) == 0
    monkeypatch.setattr(trainer, "_flush_subnormals", lambda *tensors: None)
    fit_reward_model(kept, batch, y, np.random.default_rng(0))
    assert subnormal_count(*kept.parameters()) > 0
    probe = stack_windows(random_four_rooms_windows(200, seed=9))
    for a, b in zip(model.predict_windows(probe), kept.predict_windows(probe), strict=True):
        np.testing.assert_array_equal(a, b)
    real = probe["mask"]
    steps = (probe["obs"][real], probe["actions"][real], probe["next_obs"][real])
    np.testing.assert_array_equal(model.agent_reward(*steps), kept.agent_reward(*steps))


def test_flushing_zeroes_subnormals_only():
    x = torch.tensor(
        [0.0, -0.0, 1e-39, -1e-39, SMALLEST_NORMAL, -SMALLEST_NORMAL, 1.0, float("nan"), float("inf")]
    )
    _flush_subnormals(x)
    expected = [0.0, -0.0, 0.0, 0.0, SMALLEST_NORMAL, -SMALLEST_NORMAL, 1.0, float("nan"), float("inf")]
    np.testing.assert_array_equal(x.numpy(), np.array(expected, dtype=np.float32))


def test_a_window_scored_again_stays_on_its_first_side_of_the_split():
    """A repeat is a second score of a window already held out or trained on: it goes to the same side, and a
    label set without repeats draws its sides as before (one draw per window)."""
    windows = random_four_rooms_windows(60, seed=9)
    once, twice = LabelSet(seed=4), LabelSet(seed=4)
    for w in windows:
        once.add(w, 5.0)
        twice.add(w, 5.0)
    for w in windows[:30]:  # the first 30 scored again
        twice.add(w, 6.0)
    sides = twice.held_out()
    np.testing.assert_array_equal(sides[:60], once.held_out())
    np.testing.assert_array_equal(sides[60:], sides[:30])
    assert 0 < sides[:60].sum() < 60


def test_a_window_added_for_training_is_never_held_out_and_draws_no_side():
    """An example fit as a label (``fit_examples``) trains every fit, and the run's own windows get the sides
    they would have got without it."""
    windows = random_four_rooms_windows(40, seed=3)
    plain, with_examples = LabelSet(seed=4), LabelSet(seed=4)
    for w in windows[:5]:
        with_examples.add(w, 10.0, "examples", train=True)
    for w in windows[5:]:
        plain.add(w, 5.0)
        with_examples.add(w, 5.0)
    sides = with_examples.held_out()
    assert not sides[:5].any() and 0 < sides[5:].sum() < 35
    np.testing.assert_array_equal(sides[5:], plain.held_out())
