import numpy as np
import pytest
import torch
from conftest import ImageEnv, random_four_rooms_windows
from gymnasium import spaces

from experiments.envs import FourRoomsEnv
from labeller.scorer import SimulatedScorer
from rp_callback.config import RewardNetConfig, score_to_target
from rp_callback.reward_net import STILL_RAW_INIT, RewardModel, check_spaces
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.window import stack_windows

ENV = FourRoomsEnv()


def _labelled(n, seed=0):
    scorer = SimulatedScorer("discrete", -10, 10)
    labels = LabelSet()
    for w in random_four_rooms_windows(n, seed=seed):
        labels.add(w, scorer.score(w))
    return labels


def _model(form="potential", k=5, seed=0, **kw):
    return RewardModel(
        ENV.observation_space, ENV.action_space, RewardNetConfig(form=form, ensemble_size=k, **kw), seed=seed
    )


@pytest.mark.parametrize("form", ["potential", "free", "sas"])
def test_window_return_is_the_masked_sum_of_step_rewards(form):
    model = _model(form)
    windows = random_four_rooms_windows(6)
    batch = stack_windows(windows)
    ret = model.window_returns(*(torch.as_tensor(batch[k]) for k in ("obs", "actions", "next_obs", "mask")))
    assert ret.shape == (5, 6)
    for j, w in enumerate(windows):
        m = w.mask
        r = model.step_rewards(
            torch.as_tensor(w.obs[m]), torch.as_tensor(w.actions[m]), torch.as_tensor(w.next_obs[m])
        )
        torch.testing.assert_close(ret[:, j], r.sum(1) + model.offset)


def test_potential_form_pays_nothing_for_a_wall_bump_and_telescopes():
    model = _model("potential")
    fit_reward_model(model, *_labelled(30).batch(), np.random.default_rng(0))
    s = np.array([[28, 1, 11, 27]], dtype=np.float32) / 30
    assert model.agent_reward(s, np.array([1]), s)[0] == 0.0  # bumped the border: s' == s
    path = np.array([[28 - i, 1, 11, 27] for i in range(6)], dtype=np.float32) / 30
    steps = model.agent_reward(path[:-1], np.zeros(5, dtype=np.int64), path[1:])
    whole = model.agent_reward(path[:1], np.zeros(1, dtype=np.int64), path[-1:])
    assert steps.sum() == pytest.approx(whole[0], abs=1e-4)


def test_a_still_cost_is_learned_from_a_labeller_who_scores_standing_still_as_bad():
    """still_cost: a window's return less c per step that changes nothing, and the agent is paid -c there."""
    from labeller.people import StuckIsBad

    scorer, labels = StuckIsBad(), LabelSet()
    for w in random_four_rooms_windows(120, seed=3):
        labels.add(w, scorer.score(w))
    plain, still = _model(), _model(still_cost=True)
    for m in (plain, still):
        fit_reward_model(m, *labels.batch(), np.random.default_rng(0))
    cost = still.still_cost().detach()
    start = torch.nn.functional.softplus(torch.tensor(STILL_RAW_INIT))
    assert plain.still_cost() is None and bool((cost > 1.1 * start).all())  # every member learnt bumps cost
    s = np.array([[28, 1, 11, 27]], dtype=np.float32) / 30
    assert plain.agent_reward(s, np.array([1]), s)[0] == 0.0
    paid = still.agent_reward(s, np.array([1]), s)[0]
    assert paid == pytest.approx(-float(cost.mean() / still.r_std), rel=1e-5)  # never paid to dawdle
    batch = stack_windows(labels.windows[:8])
    t = {k: torch.as_tensor(batch[k]) for k in ("obs", "actions", "next_obs", "mask")}
    n_still = ((t["next_obs"] == t["obs"]).all(-1) & t["mask"]).sum(-1)
    with torch.no_grad():
        ret = still.window_returns(t["obs"], t["actions"], t["next_obs"], t["mask"])
        flat = [t[k].reshape(8 * 10, *t[k].shape[2:]) for k in ("obs", "actions", "next_obs")]
        steps = still.step_rewards(*flat).reshape(-1, 8, 10)
    assert bool((n_still > 0).any())
    torch.testing.assert_close(ret, (steps * t["mask"]).sum(-1) + still.offset[:, None], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="still_cost is for form='potential'"):
        RewardNetConfig(form="free", still_cost=True)


def test_optimism_floor_pays_no_bonus_for_the_spread_labels_already_have():
    labels = _labelled(60, seed=2)
    m = _model(optimism_floor=1.0)  # the largest spread on a labelled state: none of them gets a bonus
    fit_reward_model(m, *labels.batch(), np.random.default_rng(0))
    batch = labels.batch()[0]
    obs = batch["obs"][batch["mask"]]
    with torch.no_grad():
        spread = (m.f_of(torch.as_tensor(obs)) - m.phi_center[:, None]).std(0, unbiased=False)
    assert float(m.phi_std_floor) == pytest.approx(float(spread.max()), rel=1e-6)
    nxt = batch["next_obs"][batch["mask"]]
    act = batch["actions"][batch["mask"]]
    torch.testing.assert_close(
        torch.as_tensor(m.agent_reward(obs, act, nxt, optimism=0.5)),
        torch.as_tensor(m.agent_reward(obs, act, nxt, optimism=0.0)),
        atol=1e-6,
        rtol=0,
    )


def test_discrete_actions_are_one_hot():
    model = _model("free")
    feats = model.feat.act(torch.tensor([0, 3, 1]), (3,))
    assert feats.tolist() == [[1, 0, 0, 0], [0, 0, 0, 1], [0, 1, 0, 0]]


def test_fit_learns_the_truth_and_variance_falls_with_labels():
    # Windows 300..400 are labelled only in the last stage; their ensemble variance falls as labels accumulate.
    everything = _labelled(400, seed=1)
    probe = stack_windows(everything.windows[300:])
    var = []
    for n in (10, 100, 400):
        labels = LabelSet()
        for w, t in zip(everything.windows[:n], everything.targets[:n], strict=True):
            labels.add(w, t * 4.5 + 5.5)
        model = _model("potential", seed=3)
        metrics = fit_reward_model(model, *labels.batch(), np.random.default_rng(0))
        var.append(float(model.predict_windows(probe)[1].mean()))
    assert var[1] <= 1.05 * var[0] and var[2] < var[1] and var[2] < var[0] / 2, var
    # on held-out windows, the fitted ensemble tracks the true window return
    test = random_four_rooms_windows(200, seed=99)
    mean, _ = model.predict_windows(stack_windows(test))
    truth = [score_to_target(SimulatedScorer("continuous", -10, 10).score(w)) for w in test]
    assert np.corrcoef(mean, truth)[0, 1] > 0.8
    assert metrics["val_loss"] < 0.1 and metrics["n_val"] == 80


def test_same_seed_same_model():
    labels = _labelled(40)
    states = []
    for _ in range(2):
        model = _model(seed=7)
        fit_reward_model(model, *labels.batch(), np.random.default_rng(5))
        states.append(model.state_dict())
    for k in states[0]:
        torch.testing.assert_close(states[0][k], states[1][k])


def test_save_load_round_trip(tmp_path):
    model = _model("sas", k=3)
    fit_reward_model(model, *_labelled(20).batch(), np.random.default_rng(0))
    model.save(tmp_path / "rp.pt")
    back = RewardModel.load(tmp_path / "rp.pt")
    assert back.config == model.config and back.trained
    batch = stack_windows(random_four_rooms_windows(5, seed=4))
    np.testing.assert_allclose(back.predict_windows(batch)[0], model.predict_windows(batch)[0], rtol=1e-6)
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(FileNotFoundError, match="no reward model"):
        RewardModel.load(tmp_path / "missing.pt")


def test_untrained_model_pays_nothing():
    model = _model()
    s = np.zeros((3, 4), dtype=np.float32)
    assert (model.agent_reward(s, np.zeros(3, dtype=np.int64), s + 0.1) == 0).all()


def test_spaces_are_checked_with_a_fix():
    with pytest.raises(ValueError, match="FlattenObservation"):
        check_spaces(ImageEnv.observation_space, ImageEnv.action_space)
    with pytest.raises(ValueError, match="Discrete or Box"):
        check_spaces(spaces.Box(0, 1, (3,)), spaces.MultiBinary(3))
    with pytest.raises(ValueError, match="form"):
        RewardNetConfig(form="linear")  # type: ignore[arg-type]


def test_unbounded_observations_are_standardised():
    space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
    model = RewardModel(space, spaces.Box(-1, 1, (1,)), RewardNetConfig(form="free", ensemble_size=2))
    obs = np.random.default_rng(0).normal(5.0, 3.0, size=(500, 2))
    model.feat.fit(obs)
    z = model.feat.obs(torch.as_tensor(obs, dtype=torch.float32))
    assert abs(float(z.mean())) < 0.1 and abs(float(z.std()) - 1) < 0.1


def test_potential_shaping_pays_nothing_for_dawdling_and_reaching_the_goal_wins():
    """The report's RP-shaped agents stopped short of the goal; the potential form cannot pay for that."""
    model = _model("potential")
    fit_reward_model(model, *_labelled(300).batch(), np.random.default_rng(0))
    scale = 0.1

    def shaped_return(cells, reached_goal):
        obs = np.array([[r, c, 11, 27] for r, c in cells], dtype=np.float32) / 30
        r_hat = model.agent_reward(obs[:-1], np.zeros(len(cells) - 1, dtype=np.int64), obs[1:])
        return float(reached_goal) + scale * float(r_hat.sum())

    # a loop that comes back to where it started earns exactly nothing, however long it is
    loop = [(5, 20), (5, 21), (6, 21), (6, 20), (5, 20)] * 10
    assert shaped_return(loop, False) == pytest.approx(0.0, abs=1e-4)
    # going into the goal beats stopping one cell short and bumping a wall until the time limit
    start = (11, 20)
    to_goal = [(11, c) for c in range(20, 28)]
    stall = [(11, c) for c in range(20, 27)] + [(11, 26)] * 100
    assert to_goal[0] == start and stall[0] == start
    assert shaped_return(to_goal, True) > shaped_return(stall, False) + 0.5


def test_batched_inference_does_not_change_a_rows_value(monkeypatch):
    """Chunked evaluation and the once-per-distinct-state shortcut give the same bits as one plain forward."""
    import rp_callback.reward_net as rn

    m = _model()
    fit_reward_model(m, *_labelled(100).batch(), np.random.default_rng(0))
    batch = stack_windows(random_four_rooms_windows(300, seed=3))
    real = batch["mask"]
    obs, act, nxt = batch["obs"][real], batch["actions"][real], batch["next_obs"][real]
    assert len(np.unique(obs, axis=0)) < len(obs) // 2  # gridworld states repeat: the shortcut is taken
    fast = m.agent_reward(obs, act, nxt, optimism=0.5)
    mean_fast, var_fast = m.predict_windows(batch)
    monkeypatch.setattr(rn, "EVAL_CHUNK", 10**9)
    monkeypatch.setattr(rn, "MIN_DISTINCT", 10**9)
    np.testing.assert_array_equal(fast, m.agent_reward(obs, act, nxt, optimism=0.5))
    mean_slow, var_slow = m.predict_windows(batch)
    np.testing.assert_array_equal(mean_fast, mean_slow)
    np.testing.assert_array_equal(var_fast, var_slow)


@pytest.mark.parametrize("form", ["potential", "free", "sas"])
def test_inference_in_place_gives_the_bits_of_the_training_forward(form):
    """Without autograd the nets add and rectify in place (EnsembleMLP.forward); the values are the same."""
    m = _model(form, k=3)
    m.n_labels.fill_(1)
    d = m.net.weights[0].shape[1]
    gen = torch.Generator().manual_seed(0)
    for shape in [(1, d), (7, d), (256, d), (1000, d), (3, 1, d), (3, 200, d)]:  # shared, and per member
        x = torch.randn(*shape, generator=gen)
        trained = m.f(x)
        assert trained.requires_grad
        with torch.no_grad():
            assert torch.equal(m.f(x), trained.detach()), shape


def test_distinct_rows_shortcut_is_checked():
    from rp_callback.reward_net import MIN_DISTINCT, _distinct

    rng = np.random.default_rng(0)
    cells = torch.as_tensor(rng.integers(0, 30, (MIN_DISTINCT * 2, 2)).astype(np.float32))
    x = cells[torch.as_tensor(rng.integers(len(cells), size=5000))]
    first, inverse = _distinct(x)
    assert torch.equal(x[first][inverse], x) and len(first) <= len(cells)
    assert _distinct(torch.randn(5000, 4)) is None  # continuous states: nothing to share
    assert _distinct(torch.zeros(5000, 4)) is None  # one state: too few to be worth it
    nan = x.clone()
    nan[::2] = float("nan")
    assert _distinct(nan) is None  # NaN never equals itself: the check refuses the shortcut


@pytest.mark.parametrize("form", ["sas", "potential"])
def test_more_torch_threads_give_the_same_rewards(form):
    """The replay re-shaping may run on every core (benchmarks.core_bench); a row's reward must not depend on it."""
    space = spaces.Box(-np.inf, np.inf, (11,), np.float32)
    acts = spaces.Box(-1.0, 1.0, (3,), np.float32)
    m = RewardModel(space, acts, RewardNetConfig(form=form), window_len=25)
    m.n_labels.fill_(1)
    rng = np.random.default_rng(0)
    walk = np.cumsum(rng.normal(0, 0.05, (5001, 11)), axis=0).astype(np.float32)
    a = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = m.agent_reward(walk[:-1], a, walk[1:])
        torch.set_num_threads(2)
        two = m.agent_reward(walk[:-1], a, walk[1:])
    finally:
        torch.set_num_threads(before)
    np.testing.assert_array_equal(one, two)


def test_repeated_states_are_evaluated_once_with_the_same_values():
    """``f_of`` (step rewards, the fit's statistics) runs the members once per distinct row of a batch."""
    m = _model("potential")
    m.n_labels.fill_(1)
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 30, (200, ENV.observation_space.shape[0])).astype(np.float32)
    o = torch.as_tensor(cells[rng.integers(len(cells), size=3000)])
    n = torch.as_tensor(cells[rng.integers(len(cells), size=3000)])
    with torch.no_grad():
        every_row = m.f(m.feat.obs(o))
        assert torch.equal(m.f_of(o), every_row)
        assert torch.equal(m.step_rewards(o, o[:, 0], n), m.f(m.feat.obs(n)) - every_row)


@pytest.mark.parametrize("k", [1, 2, 5, 10])
def test_agents_potential_on_repeated_states_is_every_rows(k):
    """``_phi_of`` (the potential the agent is paid) takes the members' std once per distinct state: the same
    bits as taking it on every row of ``f_of``'s values, for batches of every width, at 1 and 2 threads."""
    m = RewardModel(ENV.observation_space, ENV.action_space, RewardNetConfig(ensemble_size=k), seed=k)
    m.phi_center.copy_(torch.linspace(-0.3, 0.4, k))
    rng = np.random.default_rng(k)
    before = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for n_cells, n in [(40, 100), (37, 257), (108, 2048), (300, 2047), (500, 10_000)]:
                cells = rng.integers(0, 30, (n_cells, ENV.observation_space.shape[0])).astype(np.float32)
                o = torch.as_tensor(cells[rng.integers(n_cells, size=n)])
                for optimism in (0.0, 0.5, 2.0):
                    with torch.no_grad():
                        every_row = m._phi_stats(m.f_of(o), optimism=optimism)
                        assert torch.equal(m._phi_of(o, optimism), every_row), (threads, n, optimism)
    finally:
        torch.set_num_threads(before)
