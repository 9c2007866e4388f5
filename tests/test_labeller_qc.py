"""Labeller QC: per-labeller figures from a fit and from the queue, through the API, the page and SB3's logger."""

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import fitted_four_rooms_model, random_four_rooms_windows
from fastapi.testclient import TestClient
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from experiments.envs import FourRoomsEnv
from experiments.renderers import register
from labeller.people import Panel, Person
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig, TrajectoryFeedbackCallback
from rp_callback.config import score_to_target
from rp_callback.labellers import (
    fit_figures,
    label_log,
    latest_fit_figures,
    logger_figures,
    logger_key,
    record_fit_figures,
    to_score,
)
from rp_callback.potential_map import potential_grid
from rp_callback.queue import FeedbackQueue
from rp_callback.trainer import LabelSet, fit_reward_model
from webui.app import create_app
from webui.labellers import flags
from webui.schemas import AgreementOut, LabellerOut
from webui.settings import Settings

TOKEN = "a-long-random-labeller-token"
HOSTILE = '<img src=x onerror="alert(1)">, "quoted"/and\nnewline'


def _bad_panel(n: int = 60) -> tuple[list, list[float], list[str]]:
    """Windows scored by a fair labeller, one whose scores are the fair one's upside down (a panel that
    disagrees completely), one who gives every window 7, one who scores at random, and one with one label."""
    windows = random_four_rooms_windows(n, seed=3)
    fair, rng = SimulatedScorer("discrete", -10, 10), np.random.default_rng(5)
    scores, who = [], []
    for i, w in enumerate(windows):
        s = float(fair.score(w))
        name, score = [
            ("constant", 7.0),
            ("fair", s),
            ("contrary", 11.0 - s),
            ("random", rng.integers(1, 11)),
        ][i % 4]
        scores.append(float(score)), who.append(HOSTILE if i == 0 else name)
    return windows, scores, who


def _fit(calibration: str = "affine", **net) -> tuple[RewardModel, dict]:
    windows, scores, who = _bad_panel()
    env = FourRoomsEnv()
    model = RewardModel(
        env.observation_space,
        env.action_space,
        RewardNetConfig(ensemble_size=2, max_epochs=20, calibration=calibration, **net),  # type: ignore[arg-type]
    )
    labels = LabelSet()
    for w, s, p in zip(windows, scores, who, strict=True):
        labels.add(w, s, p)
    batch, targets = labels.batch()
    fit_reward_model(model, batch, targets, np.random.default_rng(0), labellers=labels.labellers())
    pred, _ = model.predict_windows(batch)
    cal = model.calibration if calibration == "affine" else None
    return model, fit_figures(pred, targets, who, list(range(1, len(who) + 1)), cal)


def _numbers(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _numbers(v)
    elif isinstance(x, list):
        for v in x:
            yield from _numbers(v)
    elif isinstance(x, float):
        yield x


def test_to_score_inverts_the_label_scale():
    assert to_score(np.array([score_to_target(s) for s in (1.0, 5.5, 10.0)])).tolist() == [1.0, 5.5, 10.0]


@pytest.mark.parametrize("calibration", ["affine", "none"])
def test_bad_input_gives_finite_figures_for_every_labeller(calibration):
    _, figs = _fit(calibration)
    json.dumps(figs, allow_nan=False)  # no NaN anywhere
    assert all(math.isfinite(v) for v in _numbers(figs))
    per = figs["labellers"]
    assert set(per) == {HOSTILE, "constant", "fair", "contrary", "random"} and per[HOSTILE]["used"] == 1
    assert per["constant"]["used"] == 14 and per["fair"]["rms"] is not None
    if calibration == "affine":
        assert {"scale", "offset", "rms_calibrated"} <= set(per["contrary"])
        assert per["contrary"]["scale"] > 0  # a map stays increasing, even for scores upside down
    else:
        assert "scale" not in per["fair"]
    w = figs["windows"]
    assert len(w["id"]) == len(w["given"]) == len(w["predicted"]) == len(w["labeller"]) == 60
    assert figs["names"][w["labeller"][0]] == HOSTILE


def test_the_figures_are_the_rms_and_mean_of_given_minus_predicted_score():
    pred = np.array([0.0, 0.0, score_to_target(7.0)])
    targets = np.array([score_to_target(s) for s in (6.0, 5.0, 7.0)])
    figs = fit_figures(pred, targets, ["a", "a", "b"], [1, 2, 3], {"a": (0.5, -0.1)})
    a = figs["labellers"]["a"]
    assert a["used"] == 2 and a["rms"] == pytest.approx(0.5) and a["bias"] == pytest.approx(0.0)
    assert (a["scale"], a["offset"]) == (0.5, pytest.approx(-0.45))  # 0.1 target units are 0.45 points
    assert a["rms_calibrated"] == pytest.approx(np.sqrt(((6 - 5.05) ** 2 + (5 - 5.05) ** 2) / 2))
    assert figs["labellers"]["b"]["rms"] == pytest.approx(0.0) and figs["labellers"]["b"]["scale"] == 1.0
    nan = fit_figures(np.array([np.nan]), np.array([0.0]), ["a"], [1])
    assert nan["labellers"]["a"]["rms"] is None and nan["windows"]["predicted"] == [None]
    with pytest.raises(ValueError, match="one target, labeller and window id"):
        fit_figures(pred, targets, ["a"], [1, 2, 3])


def test_logger_keys_are_safe_short_and_distinct():
    names = ["ada", "a b", "a_b", "a/b", "", "x" * 80, "x" * 81, HOSTILE, "日本"]
    keys = [logger_key(n) for n in names]
    assert keys[0] == "ada" and len(set(keys)) == len(keys)
    assert all(len(k) <= 24 and all(c.isalnum() and c.isascii() or c in "_.-" for c in k) for k in keys)
    assert logger_key("a b") == logger_key("a b")  # stable across fits and processes
    figs = fit_figures(np.zeros(2), np.zeros(2), ["a b", HOSTILE], [1, 2])
    assert all(k.startswith("labeller/") and k.count("/") == 2 for k in logger_figures(figs))


def test_fit_figures_are_stored_per_fit_and_the_newest_is_read(db_url):
    q = FeedbackQueue(db_url)
    run = q.ensure_run("rooms")
    assert latest_fit_figures(q, run) is None  # no table yet: nothing to read, nothing created by reading
    record_fit_figures(q, run, 100, {"fit": 1, "labellers": {}})
    record_fit_figures(q, run, 200, {"fit": 2, "labellers": {HOSTILE: {"rms": 1.5}}})
    other = q.ensure_run("other")
    record_fit_figures(q, other, 300, {"fit": 1})
    latest = latest_fit_figures(FeedbackQueue(db_url), run)  # another process's view
    assert latest is not None and latest.step == 200 and latest.figures["labellers"][HOSTILE]["rms"] == 1.5
    with pytest.raises(ValueError):
        record_fit_figures(q, run, 400, {"rms": float("nan")})  # refused, not stored as invalid JSON
    assert latest_fit_figures(q, run).step == 200  # type: ignore[union-attr]


def _qc_queue(db, calibration: str = "none") -> FeedbackQueue:
    """A run whose windows were scored by the bad panel through the queue, and the figures of a real fit."""
    q = FeedbackQueue(db)
    run = q.ensure_run("rooms", env_id="FourRooms-v0", label_budget=80)
    windows, scores, who = _bad_panel()
    ids = q.enqueue(run, windows, priorities=[0.0] * len(windows))
    for i, (wid, s, p) in enumerate(zip(ids, scores, who, strict=True)):
        q.label(wid, s, p, seconds=2.0 + i % 5)
    model, figs = _fit(calibration)
    figs["windows"]["id"] = ids
    figs["potential"] = potential_grid(model, windows)
    record_fit_figures(q, run, 4096, {"fit": 1, **figs})
    extra = q.enqueue(run, random_four_rooms_windows(1, seed=9), [0.0])
    q.label(extra[0], 4, "late")  # given after the fit
    return q


def test_the_potential_over_a_grid_map_is_the_models_phi_of_each_visited_cell():
    model, windows = fitted_four_rooms_model(), random_four_rooms_windows(60)  # its own training windows
    grid = potential_grid(model, windows)
    assert grid is not None and (grid["rows"], grid["cols"]) <= (30, 30)
    phi = np.array(grid["phi"], dtype=float)  # None: a cell no window visited
    seen = np.isfinite(phi)
    assert seen.sum() > 100 and not seen[0, 0]  # a wall
    truth = -FourRoomsEnv().dist[: grid["rows"], : grid["cols"]].astype(float)
    assert np.corrcoef(phi[seen], truth[seen])[0, 1] > 0.5  # uphill to the goal, as the scores said
    r, c = windows[0].render_states[0]
    with torch.no_grad():
        f = model.f_of(torch.as_tensor(windows[0].next_obs[:1]))
        assert phi[r, c] == pytest.approx(float((f - model.phi_center[:, None]).mean()), abs=1e-4)
    assert potential_grid(_fit("none", form="sas")[0], windows) is None  # no potential, no map
    floats = [replace(w, render_states=w.render_states.astype(np.float32)) for w in windows]
    assert potential_grid(model, floats) is None  # not grid cells
    assert potential_grid(model, [replace(w, render_states=None) for w in windows]) is None


def _row(name, scatter, bias=0.0, scale=1.0, labels=50):
    """A labeller's figures: ``scatter`` after their map (``scale`` given: calibrated) or their offset."""
    rms = float(np.hypot(scatter, bias))
    return LabellerOut(
        name=name,
        labels=labels,
        labels_used=labels,
        median_seconds=3.0,
        distinct_scores=6,
        mean_score=5.5,
        rms=rms,
        bias=bias,
        rms_calibrated=None if scale is None else scatter,
        scale=scale,
        offset=bias,
        flags=[],
    )


def test_flags_pick_out_the_careless_labeller_of_a_panel():
    # What a four-rooms PPO run with the three-person panel (harsh, generous, careless) gave, with calibration ...
    harsh, generous, careless = _row("harsh", 0.79, -2.3), _row("generous", 0.78, 2.1), _row("careless", 1.41)
    assert flags(harsh, [0.78, 1.41], calibrated=True) == []  # the offset is calibration's to absorb
    assert flags(generous, [0.79, 1.41], calibrated=True) == []
    (far,) = flags(careless, [0.79, 0.78], calibrated=True)
    assert "cannot explain" in far and "1.4" in far and "0.8" in far
    # ... and without: RMS 2.38, 1.97 and 1.71 from the model, offsets -2.22, +1.76 and +0.44.
    harsh, generous = _row("harsh", 0.86, -2.22, None), _row("generous", 0.88, 1.76, None)
    careless = _row("careless", 1.65, 0.44, None)
    assert flags(harsh, [0.88, 1.65], calibrated=False) == ["scores 2.2 points below the model on average"]
    assert flags(generous, [0.86, 1.65], calibrated=False) == ["scores 1.8 points above the model on average"]
    assert "cannot explain" in flags(careless, [0.86, 0.88], calibrated=False)[0]
    assert flags(_row("alike", 1.0), [0.9, 1.1], calibrated=True) == []  # similar people: no flag
    assert "barely follow" in flags(_row("reversed", 0.9, scale=0.05), [0.8], calibrated=True)[0]


def test_a_labeller_far_from_their_own_earlier_scores_is_flagged():
    row = _row("ada", 1.0)
    row.test_retest = AgreementOut(pairs=4, mean_abs_diff=2.5, correlation=0.1)
    (flag,) = flags(row, [1.0], calibrated=True)
    assert "shown a window again" in flag and "2.5 points" in flag and "4 windows" in flag
    row.test_retest = AgreementOut(pairs=2, mean_abs_diff=4.0)
    assert flags(row, [1.0], calibrated=True) == []  # two windows are too few to judge
    row.test_retest = AgreementOut(pairs=9, mean_abs_diff=1.1)  # a noise of one point: no flag
    assert flags(row, [1.0], calibrated=True) == []


def _client(db, **kw):
    return TestClient(create_app(Settings(db=db, **kw), renderers=[register]))


def test_the_api_serves_each_labellers_figures_and_flags_the_bad_ones(tmp_path):
    db = tmp_path / "q.sqlite"
    _qc_queue(db)
    client = _client(db)
    res = client.get("/api/runs/1/labellers")
    assert res.status_code == 200 and "NaN" not in res.text
    out = res.json()
    assert (out["run"], out["fit_step"], out["calibrated"]) == ("rooms", 4096, False)
    by = {row["name"]: row for row in out["labellers"]}
    assert set(by) == {HOSTILE, "constant", "fair", "contrary", "random", "late"}
    assert [row["name"] for row in out["labellers"]][:3] == [
        "contrary",
        "fair",
        "random",
    ]  # most labels first
    fair, constant, careless = by["fair"], by["constant"], by["random"]
    assert (fair["labels"], fair["labels_used"], fair["median_seconds"]) == (15, 15, 4.0)
    assert fair["rms"] >= 0 and fair["bias"] is not None and fair["scale"] is None
    assert any("same score (7)" in f for f in constant["flags"])
    assert any("cannot explain" in f for f in careless["flags"])
    assert not any("cannot explain" in f for f in fair["flags"])
    assert any("one label" in f for f in by[HOSTILE]["flags"])
    assert by["late"]["labels_used"] == 0 and by["late"]["rms"] is None
    assert (out["labels"], out["repeats"], out["test_retest"]["pairs"], fair["with_others"]["pairs"]) == (
        61,
        0,
        0,
        0,
    )
    assert client.get("/api/stats").json()["run_id"] == 1


def test_a_calibrated_fit_serves_each_labellers_scale_and_offset(db_url):
    _qc_queue(db_url, "affine")
    res = _client(db_url).get("/api/runs/1/labellers")
    assert res.status_code == 200 and "NaN" not in res.text and res.json()["calibrated"]
    by = {row["name"]: row for row in res.json()["labellers"]}
    for name in (HOSTILE, "constant", "fair", "contrary", "random"):
        row = by[name]
        assert row["scale"] > 0 and row["offset"] is not None and row["rms_calibrated"] is not None, name
    assert by["late"]["scale"] is None  # not in the fit
    assert any("same score" in f for f in by["constant"]["flags"])
    assert any("one label" in f for f in by[HOSTILE]["flags"])
    assert not any("on average" in f and "above" in f for f in by["constant"]["flags"])  # calibration's job
    contrary = by["contrary"]
    assert contrary["scale"] > 0.1 or any("barely follow" in f for f in contrary["flags"])


def test_the_figures_before_any_fit_and_for_an_unknown_run(tmp_path):
    db = tmp_path / "q.sqlite"
    q = FeedbackQueue(db)
    run = q.ensure_run("rooms")
    (wid,) = q.enqueue(run, random_four_rooms_windows(1), [0.0])
    q.label(wid, 9, "ada")  # no seconds sent
    client = _client(db)
    (ada,) = client.get(f"/api/runs/{run}/labellers").json()["labellers"]
    assert (ada["labels"], ada["labels_used"], ada["median_seconds"], ada["rms"]) == (1, None, None, None)
    diag = client.get(f"/api/runs/{run}/diagnostics").json()
    assert diag["labellers"] == ["ada"] and diag["histograms"] == [[0] * 8 + [1, 0]]
    assert (diag["fit_step"], diag["given"], diag["predicted"]) == (None, [], [])
    assert client.get("/api/runs/99/labellers").status_code == 404
    assert _client(db, run="other").get(f"/api/runs/{run}/diagnostics").status_code == 404


def test_diagnostics_serve_labels_over_time_histograms_and_predicted_against_given(tmp_path):
    db = tmp_path / "q.sqlite"
    q = _qc_queue(db)
    res = _client(db).get("/api/runs/1/diagnostics")
    assert res.status_code == 200 and "NaN" not in res.text
    d = res.json()
    assert d["labellers"] == sorted([HOSTILE, "constant", "fair", "contrary", "random", "late"])
    log = label_log(q, 1)
    assert sum(len(t) for t in d["label_times"]) == len(log.score) == 61
    assert all(t == sorted(t) and t[0] >= 0 for t in d["label_times"])
    constant = d["labellers"].index("constant")
    assert d["histograms"][constant][6] == 14 and sum(d["histograms"][constant]) == 14
    assert len(d["given"]) == len(d["predicted"]) == len(d["labeller"]) == 60
    assert {d["labellers"][i] for i in d["labeller"]} == {HOSTILE, "constant", "fair", "contrary", "random"}
    assert all(1 <= g <= 10 for g in d["given"])
    pot = d["potential"]
    assert pot is not None and len(pot["phi"]) == pot["rows"] and len(pot["phi"][0]) == pot["cols"]


def test_labeller_figures_need_the_token_where_one_is_set(tmp_path):
    db = tmp_path / "q.sqlite"
    _qc_queue(db)
    client = _client(db, token=TOKEN)
    for path in ("/api/runs/1/labellers", "/api/runs/1/diagnostics"):
        assert client.get(path).status_code == 401
        assert client.get(path, headers={"X-Labeller-Token": TOKEN}).status_code == 200


def test_the_page_has_the_labellers_table_and_a_closed_diagnostics_section(tmp_path):
    db = tmp_path / "q.sqlite"
    _qc_queue(db)
    client = _client(db)
    page = client.get("/").text
    assert 'id="labellers"' in page and '<details id="diagnostics"' in page and " open" not in page
    assert 'id="repeats-note"' in page and 'id="agreement-note"' in page and ">again</th>" in page
    js = client.get("/static/labeller.js").text
    assert not re.search(r"\.(inner|outer)HTML|insertAdjacentHTML|document\.write", js)  # names: text only
    assert HOSTILE not in page


def test_a_run_logs_each_labellers_figures_and_stores_them_for_the_page(tmp_path):
    env = make_vec_env("FourRooms-v0", n_envs=4, seed=0)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, seed=0)
    model.set_logger(configure(str(tmp_path / "log"), ["stdout", "csv", "json"]))
    people = (
        Person("harsh", 1.0, 5.5),
        Person("a long name, with commas/and slashes"),
        Person("constant", 7, 7.5, levels=2),
    )
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=Panel(people, seed=0),
        label_budget=30,
        seed=0,
        max_epochs=5,
        calibration="affine",
    )
    model.learn(2048, callback=fb)
    header = (tmp_path / "log" / "progress.csv").read_text().splitlines()[0].split(",")
    for name in ("harsh", "constant", logger_key(people[1].name)):
        for fig in ("used", "rms", "bias", "scale", "offset", "rms_calibrated"):
            assert f"feedback/labeller/{name}/{fig}" in header, (name, fig)
    assert not any("commas" in k and "/and" in k for k in header)  # the name's own "/" never reaches a key
    stored = latest_fit_figures(fb.queue, fb.run_id)
    assert stored is not None and stored.figures["calibrated"] and stored.figures["fit"] >= 1
    assert set(stored.figures["labellers"]) == {p.name for p in people}
    assert sum(f["used"] for f in stored.figures["labellers"].values()) == len(fb.labels)
    ids = {s.window_id for s in fb.queue.labels_since(0, fb.run_id)}
    assert set(stored.figures["windows"]["id"]) <= ids
    assert stored.figures["potential"]["rows"] <= 30  # four rooms' render state is the agent's cell
