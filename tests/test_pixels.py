"""Image observations: the CNN reward ensemble, image windows through SB3's image wrappers, their codec, and
PPO with a CNN policy on the pixel four rooms."""

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecTransposeImage

from experiments.envs import FourRoomsEnv, random_walk_windows
from labeller.scorer import SimulatedScorer
from rp_callback import codec
from rp_callback.config import RewardNetConfig, score_to_target
from rp_callback.reward_net import (
    CnnPrior,
    EnsembleCNN,
    RewardModel,
    _to_tensors,
    check_spaces,
    space_to_dict,
    window_endpoints,
)
from rp_callback.trainer import _FlatParameters, _loss_and_gradients, _net_inputs, fit_reward_model
from rp_callback.window import WindowBuffer, real_next_obs, stack_windows

# 30x30x3 (one pixel a cell): the trunk's small geometry, and quick
SMALL = FourRoomsEnv(obs="pixels", pixel_scale=1)
SCORER = SimulatedScorer("discrete", -10, 10)
TINY = {"ensemble_size": 3, "hidden": (16,), "max_epochs": 2, "min_updates_per_epoch": 2, "batch_size": 16}


def _model(form="potential", seed=0, space=SMALL.observation_space, **cfg):
    return RewardModel(space, SMALL.action_space, RewardNetConfig(form=form, **{**TINY, **cfg}), seed=seed)


def _pixel_windows(n, seed=0):
    """Pixel windows of SMALL's size (random_walk_windows draws the default scale)."""
    buf, env, gen = (
        WindowBuffer(1, 10),
        FourRoomsEnv(obs="pixels", pixel_scale=1),
        np.random.default_rng(seed),
    )
    free, out = np.argwhere(~env.walls), []
    while len(out) < n:
        env.reset()
        env._pos = tuple(int(v) for v in free[gen.integers(len(free))])
        o = env._obs()
        for _ in range(10):
            a = int(gen.integers(4))
            nxt, _, term, trunc, info = env.step(a)
            out += buf.add(
                o[None], np.array([a]), nxt[None], np.array([term or trunc]), [info], "dense_reward"
            )
            o = nxt
            if term or trunc:
                break
    return out[:n]


def _batch(n, seed=0):
    windows = _pixel_windows(n, seed)
    return stack_windows(windows), np.array([score_to_target(SCORER.score(w)) for w in windows], np.float32)


# --- spaces -----------------------------------------------------------------------------------------------
def test_images_are_taken_channel_first_or_last_uint8_or_float_and_the_rest_refused_with_a_fix():
    act = spaces.Discrete(4)
    for shape in ((30, 30, 3), (3, 30, 30), (84, 84, 4), (4, 84, 84), (12, 40, 40)):
        check_spaces(spaces.Box(0, 255, shape, np.uint8), act)
        check_spaces(spaces.Box(0.0, 1.0, shape, np.float32), act)
        assert RewardModel(spaces.Box(0, 255, shape, np.uint8), act, RewardNetConfig(**TINY)).trunk == "cnn"
    assert RewardModel(spaces.Box(0, 1, (4,)), act).trunk == "mlp"
    image = spaces.Box(0, 255, (30, 30, 3), np.uint8)
    with pytest.raises(ValueError, match="MultiInputPolicy"):
        check_spaces(spaces.Dict({"image": image, "state": spaces.Box(0, 1, (2,))}), act)
    with pytest.raises(ValueError, match="channel axis"):
        check_spaces(spaces.Box(0, 255, (30, 30), np.uint8), act)
    with pytest.raises(ValueError, match="trunk='cnn' needs image"):
        check_spaces(spaces.Box(0, 1, (4,)), act, trunk="cnn")
    with pytest.raises(ValueError, match="at least 9x9"):
        check_spaces(spaces.Box(0, 255, (8, 8, 3), np.uint8), act)
    check_spaces(spaces.Box(0, 255, (8, 8, 3), np.uint8), act, trunk="mlp")  # the MLP over the pixels
    with pytest.raises(ValueError, match="trunk must be"):
        RewardModel(image, act, trunk="resnet")  # type: ignore[arg-type]


def test_an_image_space_is_stored_by_its_bounds_once():
    space = spaces.Box(0, 255, (4, 84, 84), np.uint8)
    d = space_to_dict(space)
    assert d == {"type": "box", "low": 0, "high": 255, "shape": [4, 84, 84], "dtype": "uint8"}
    flat = spaces.Box(np.array([0.0, -1.0], np.float32), np.array([1.0, 2.0], np.float32), dtype=np.float32)
    assert space_to_dict(flat)["low"] == [0.0, -1.0]  # flat spaces as before


# --- the CNN ensemble -------------------------------------------------------------------------------------
@pytest.mark.parametrize("form", ["potential", "free", "sas"])
def test_the_cnn_ensemble_predicts_per_member_like_the_mlp(form):
    model = _model(form)
    assert isinstance(model.net, EnsembleCNN) and isinstance(model.prior, CnnPrior)
    batch, _ = _batch(6)
    mean, var = model.predict_windows(batch)
    assert mean.shape == var.shape == (6,) and (var > 0).all()
    t = _to_tensors(batch)
    assert t["obs"].dtype == torch.uint8 and t["obs"].shape == (6, 10, 30 * 30 * 3)  # flat rows, still uint8
    with torch.no_grad():
        ret = model.window_returns(t["obs"], t["actions"], t["next_obs"], t["mask"])
        assert ret.shape == (3, 6)
        np.testing.assert_allclose(ret.mean(0).numpy(), mean, rtol=1e-6)
        # in the space's own shape, or as float: the same values
        shaped = torch.as_tensor(batch["obs"]), torch.as_tensor(batch["next_obs"])
        again = model.window_returns(shaped[0], t["actions"], shaped[1], t["mask"])
        as_float = model.window_returns(t["obs"].float(), t["actions"], t["next_obs"].float(), t["mask"])
        assert torch.equal(ret, again) and torch.equal(ret, as_float)
        # each member's own rows (K, N, in), as a fit evaluates them, give what the shared rows give
        o, a, n = t["obs"][0], t["actions"][0], t["next_obs"][0]
        x = model.feat.obs(o) if form == "potential" else model.step_inputs(o, a, n)
        shared, per_member = model.f(x), model.f(x.expand(3, *x.shape))
        assert shared.shape == (3, 10)
        torch.testing.assert_close(per_member, shared, rtol=1e-5, atol=1e-6)
    m = batch["mask"]
    r = model.agent_reward(batch["obs"][m], batch["actions"][m], batch["next_obs"][m])
    assert r.shape == (int(m.sum()),) and not r.any()  # nothing learned yet: nothing paid


def test_the_same_seed_gives_the_same_ensemble_and_fit_and_seeds_differ():
    batch, y = _batch(24)
    models = [_model(seed=s) for s in (3, 3, 4)]
    for m in models:
        fit_reward_model(m, batch, y, np.random.default_rng(0))
    same, other = (m.state_dict() for m in models[:2]), models[2].state_dict()
    a, b = same
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["net.weights.0"], other["net.weights.0"])
    assert np.array_equal(models[0].predict_windows(batch)[0], models[1].predict_windows(batch)[0])


@pytest.mark.parametrize("form", ["potential", "free", "sas"])
def test_the_fits_gradient_through_the_cnn_is_autograds(form):
    model = _model(form)
    batch, y = _batch(12)
    t = _to_tensors(batch)
    if form == "potential":
        t["start"], t["end"] = window_endpoints(t["obs"], t["next_obs"], t["mask"])
    idx = torch.as_tensor(np.random.default_rng(0).integers(12, size=(3, 5)))
    targets = torch.as_tensor(y)
    params = [*model.net.weights, *model.net.biases, model.offset]
    model.zero_grad(set_to_none=True)
    if form == "potential":
        pred = model.endpoint_returns(t["start"][idx], t["end"][idx])
    else:
        pred = model.window_returns(t["obs"][idx], t["actions"][idx], t["next_obs"][idx], t["mask"][idx])
    ((pred - targets[idx]) ** 2).mean(1).sum().backward()
    expected = [p.grad.clone() for p in params]
    with _FlatParameters(model) as flat:
        _loss_and_gradients(model, _net_inputs(model, t), targets, idx, flat, None)
        got = [g.clone() for g in (*flat.w_grads, *flat.b_grads, flat.offset_grad)]
    for e, g in zip(expected, got, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-6)


def test_a_fit_learns_from_the_scores_and_fixes_the_prior_once():
    model = _model(max_epochs=12, min_updates_per_epoch=4, batch_size=16, val_fraction=0.0, patience=12)
    batch, y = _batch(16)
    before = float(((model.predict_windows(batch)[0] - y) ** 2).mean())
    fit_reward_model(model, batch, y, np.random.default_rng(0))
    mean, _ = model.predict_windows(batch)
    assert float(((mean - y) ** 2).mean()) < 0.25 * before and np.corrcoef(mean, y)[0, 1] > 0.8
    assert model.trained and bool(model.prior.fitted)
    center = model.prior.center.clone()
    fit_reward_model(model, *_batch(8, seed=1), np.random.default_rng(1))  # other windows: the prior stays
    assert torch.equal(model.prior.center, center)


def test_a_cnn_model_saves_and_loads(tmp_path):
    batch, y = _batch(20)
    for trunk, space in (
        ("cnn", SMALL.observation_space),
        ("cnn", spaces.Box(0, 255, (3, 30, 30), np.uint8)),
        ("mlp", SMALL.observation_space),
    ):
        model = RewardModel(space, SMALL.action_space, RewardNetConfig(**TINY), seed=1, trunk=trunk)
        b = batch if space.shape == (30, 30, 3) else _channels_first(batch)
        fit_reward_model(model, b, y, np.random.default_rng(0))
        model.save(tmp_path / "rp.pt")
        back = RewardModel.load(tmp_path / "rp.pt")
        assert back.trunk == trunk and back.observation_space == space
        for got, want in zip(back.predict_windows(b), model.predict_windows(b), strict=True):
            assert np.array_equal(got, want)
        m = b["mask"]
        assert np.array_equal(
            back.agent_reward(b["obs"][m], b["actions"][m], b["next_obs"][m], optimism=0.5),
            model.agent_reward(b["obs"][m], b["actions"][m], b["next_obs"][m], optimism=0.5),
        )


def _channels_first(batch):
    return {
        **batch,
        "obs": batch["obs"].transpose(0, 1, 4, 2, 3),
        "next_obs": batch["next_obs"].transpose(0, 1, 4, 2, 3),
    }


def test_channel_last_and_channel_first_models_are_one_function():
    last = _model(seed=2)
    first = _model(seed=2, space=spaces.Box(0, 255, (3, 30, 30), np.uint8))
    batch, _ = _batch(5)
    torch.testing.assert_close(
        torch.as_tensor(last.predict_windows(batch)[1]),
        torch.as_tensor(first.predict_windows(_channels_first(batch))[1]),
    )


# --- windows through SB3's image wrappers ------------------------------------------------------------------
def _wrapped(order):
    venv = DummyVecEnv([lambda: FourRoomsEnv(obs="pixels", pixel_scale=1, max_steps=7)] * 2)
    if order == "stack, transpose":
        return VecTransposeImage(VecFrameStack(venv, n_stack=3))
    return VecFrameStack(VecTransposeImage(venv), n_stack=3)


def _record(venv, steps=20):
    buf, obs, rng, seen = WindowBuffer(2, 4), venv.reset(), np.random.default_rng(0), []
    for _ in range(steps):
        actions = rng.integers(4, size=2)
        new, _, dones, infos = venv.step(actions)
        nxt = real_next_obs(new, dones, infos)
        seen.append((obs.copy(), nxt.copy(), [i["render_state"] for i in infos]))
        buf.record(obs, actions, nxt, dones, infos, truth_key="dense_reward")
        obs = new
    return buf.windows(), seen


@pytest.mark.parametrize("order", ["stack, transpose", "transpose, stack"])
def test_frame_stacked_transposed_windows_are_what_the_agent_sees_in_the_models_layout(order):
    venv = _wrapped(order)
    assert venv.observation_space.shape == (9, 30, 30)  # channel first, three RGB frames stacked
    windows, seen = _record(venv)
    assert windows and all(w.obs.dtype == w.next_obs.dtype == np.uint8 for w in windows)
    for w in windows:
        row = w.start_step // 2
        for t in range(w.length):
            obs, nxt, states = seen[row + t]
            assert np.array_equal(w.obs[t], obs[w.env_index]) and np.array_equal(
                w.next_obs[t], nxt[w.env_index]
            )
            cell = tuple(int(v) for v in states[w.env_index])  # the newest frame is the last 3 channels
            assert np.array_equal(w.next_obs[t, 6:], SMALL._pixels(cell).transpose(2, 0, 1))
    assert any(w.episode_end for w in windows)  # a window's last next obs is the stacked terminal one
    model = RewardModel(venv.observation_space, venv.action_space, RewardNetConfig(**TINY))
    full = [w for w in windows if w.length == 4]
    mean, _ = model.predict_windows(stack_windows(full))
    with torch.no_grad():
        one = [
            model.window_returns(*(torch.as_tensor(a[None]) for a in (w.obs, w.actions, w.next_obs, w.mask)))
            for w in full
        ]
    np.testing.assert_allclose(mean, torch.cat(one, 1).mean(0).numpy(), atol=1e-4)  # each window alone


def test_both_wrapper_orders_record_the_same_windows():
    (a, _), (b, _) = (_record(_wrapped(order)) for order in ("stack, transpose", "transpose, stack"))
    assert [w.digest() for w in a] == [w.digest() for w in b]


# --- the codec ----------------------------------------------------------------------------------------------
def test_image_windows_round_trip_exactly_and_small():
    windows = random_walk_windows(20, seed=0, obs="pixels")  # 60x60x3, the default
    stacked, _ = _record(_wrapped("stack, transpose"))
    for w in [*windows, *stacked]:
        assert codec.compressible(w.obs)
        obs_bytes, next_bytes = codec.encode(w.obs), codec.encode(w.next_obs, reference=w.obs)
        obs = codec.decode(obs_bytes)
        nxt = codec.decode(next_bytes, reference=obs)
        assert obs.dtype == np.uint8 and np.array_equal(obs, w.obs) and np.array_equal(nxt, w.next_obs)
        assert len(obs_bytes) + len(next_bytes) < 0.02 * (w.obs.nbytes + w.next_obs.nbytes)
    with pytest.raises(ValueError, match="reference"):
        codec.decode(codec.encode(windows[0].next_obs, reference=windows[0].obs))


def test_the_codec_takes_any_array_and_reads_npy():
    import io

    rng = np.random.default_rng(0)
    arrays = [
        rng.integers(0, 255, (10, 4, 84, 84), dtype=np.uint8),
        rng.integers(0, 255, (3, 9, 9, 2), dtype=np.uint8),
        rng.normal(size=(10, 3, 12, 12)).astype(np.float32),
        rng.normal(size=(10, 4)),
        np.zeros((0, 3, 10, 10), np.uint8),
        np.arange(7),
        np.float64(2.5),
    ]
    for x in arrays:
        assert codec.decode(codec.encode(x)).dtype == np.asarray(x).dtype
        assert np.array_equal(codec.decode(codec.encode(x)), x)
        buf = io.BytesIO()
        np.save(buf, x)
        assert np.array_equal(codec.decode(buf.getvalue()), x)
    assert not codec.compressible(arrays[3]) and not codec.compressible(arrays[2])
    with pytest.raises(ValueError, match="not an encoded array"):
        codec.decode(b"junk")


def _feedback(tmp_path, label_budget):
    """A callback that scores every window it is allowed to and fits a tiny model every 4 labels, in-process."""
    from rp_callback import TrajectoryFeedbackCallback

    return TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=SCORER,
        label_budget=label_budget,
        initial_fraction=1.0,
        budget_horizon=0.3,
        retrain_every=4,
        background_fit=False,
        **TINY,
    )


# --- PPO with a CNN policy ----------------------------------------------------------------------------------
def test_ppo_with_a_cnn_policy_learns_with_the_callback_on_pixel_four_rooms(tmp_path):
    env = make_vec_env("FourRooms-v0", n_envs=2, seed=0, env_kwargs={"obs": "pixels"})  # 60x60x3
    model = PPO(
        "CnnPolicy",
        env,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        seed=0,
        policy_kwargs={"features_extractor_kwargs": {"features_dim": 32}},
    )
    fb = _feedback(tmp_path, label_budget=12)
    model.learn(384, callback=fb)
    assert fb.reward_model.trunk == "cnn" and fb.reward_model.trained
    assert fb.figures["fits"] >= 1 and 0 < len(fb.labels) <= 12
    window = fb.labels.windows[0]
    assert window.obs.shape == (10, 3, 60, 60) and window.obs.dtype == np.uint8


def test_a_queued_image_window_is_stored_compressed_and_comes_back_exactly(tmp_path):
    from rp_callback.queue import FeedbackQueue

    windows = random_walk_windows(6, seed=1, obs="pixels")
    q = FeedbackQueue(tmp_path / "q.sqlite")
    run = q.ensure_run("pixels", env_id="FourRooms-v0", label_budget=10)
    ids = q.enqueue(run, windows, [1.0] * len(windows))
    with q.engine.connect() as conn:
        stored = conn.exec_driver_sql("SELECT obs, next_obs FROM windows ORDER BY id").all()
    raw = sum(w.obs.nbytes + w.next_obs.nbytes for w in windows)
    assert sum(len(a) + len(b) for a, b in stored) < 0.05 * raw  # a 60x60x3 window: under 5% of its bytes
    for window_id, w in zip(ids, windows, strict=True):
        arrays = q.replay_arrays(window_id)
        assert arrays.obs.dtype == np.uint8 and np.array_equal(arrays.obs, w.obs)
        assert np.array_equal(arrays.next_obs, w.next_obs)
    q.label(ids[0], 7.0, "a")
    ((_, back),) = q.labelled(run)
    assert back.digest() == windows[0].digest()  # what the trainer fits on is the window it queued


def test_a_reinitialised_fit_keeps_the_models_trunk():
    batch, targets = _batch(12)
    mlp = _model(space=SMALL.observation_space, reinit=True)
    flat = RewardModel(SMALL.observation_space, SMALL.action_space, mlp.config, seed=0, trunk="mlp")
    fit_reward_model(flat, batch, targets, np.random.default_rng(0))  # a fresh model of its own trunk
    assert flat.trunk == "mlp" and flat.trained


def test_dqn_on_pixels_relabels_its_replay_buffer_and_explore_is_refused(tmp_path):
    from stable_baselines3 import DQN

    from rp_callback import TrajectoryFeedbackCallback

    env = make_vec_env("FourRooms-v0", n_envs=1, seed=0, env_kwargs={"obs": "pixels"})
    model = DQN(
        "CnnPolicy",
        env,
        buffer_size=600,
        learning_starts=100,
        batch_size=16,
        seed=0,
        policy_kwargs={"features_extractor_kwargs": {"features_dim": 32}},
    )
    fb = _feedback(tmp_path, label_budget=8)
    model.learn(400, callback=fb)
    assert fb.reward_model.trunk == "cnn" and fb.reward_model.trained
    stored = model.replay_buffer.rewards[: model.replay_buffer.pos]
    assert np.abs(stored).max() > 0  # the sparse env pays 0 off the goal: the learned reward was added
    with pytest.raises(ValueError, match="explore"):
        PPO("CnnPolicy", env, n_steps=16, batch_size=16).learn(
            16,
            callback=TrajectoryFeedbackCallback(
                db=tmp_path / "e.sqlite", explore=0.1, checkpoint_path=tmp_path / "e.pt"
            ),
        )


def test_the_trunk_is_a_config_field_the_callback_takes(tmp_path):
    assert RewardNetConfig().trunk == "auto"
    with pytest.raises(ValueError, match="trunk"):
        RewardNetConfig(trunk="resnet")  # type: ignore[arg-type]
    model = RewardModel(SMALL.observation_space, SMALL.action_space, RewardNetConfig(trunk="mlp", **TINY))
    assert model.trunk == "mlp"  # the config's, where no trunk= is given
    model.save(tmp_path / "rp.pt")
    assert RewardModel.load(tmp_path / "rp.pt").trunk == "mlp"
