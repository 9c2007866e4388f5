"""Smoke runs of the study scripts: they run end to end and write well-formed outputs (not the results)."""

import csv
import json
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest
import torch

from experiments import core_study, four_rooms
from experiments.cli import parse_args
from experiments.outputs import per_condition, write_csv


def _tiny(tmp_path, name, **kw):
    """A four-rooms run of a few rollouts (settings only for speed)."""
    base = dict(
        n_steps=128,
        n_epochs=1,
        eval_every=0,
        eval_episodes=2,
        runs=str(tmp_path),
        name=name,
        progress_bar=False,
    )
    return four_rooms.Args(**{**base, **kw})


@dataclass
class _Flags:
    steps: int = 10
    rate: float = 0.5
    mode: Literal["a", "b"] = "a"
    bar: bool = True
    quick: bool = False
    widths: tuple[int, ...] = (64, 64)
    cap: int | None = None
    name: str = ""


def test_the_command_line_reads_bools_tuples_choices_and_none():
    assert parse_args(_Flags, []) == _Flags()
    argv = ["--steps", "3", "--rate", "2", "--mode", "b", "--no-bar", "--quick", "--widths", "8", "16"]
    argv += ["--cap", "7"]
    a = parse_args(_Flags, argv)
    assert a == _Flags(steps=3, rate=2.0, mode="b", bar=False, quick=True, widths=(8, 16), cap=7)
    assert parse_args(_Flags, ["--widths"]).widths == () and parse_args(_Flags, ["--cap", "none"]).cap is None
    assert parse_args(_Flags, [], defaults={"name": "x"}).name == "x"
    with pytest.raises(SystemExit):
        parse_args(_Flags, ["--mode", "c"])


def test_both_scripts_parse_their_arguments_through_the_one_helper():
    argv = ["--scorer", "noisy", "--no-progress-bar", "--resume", "--prior-scale", "0.1"]
    a = parse_args(four_rooms.Args, argv)
    assert (a.scorer, a.progress_bar, a.resume, a.prior_scale) == ("noisy", False, True, 0.1)
    s = parse_args(core_study.StudyArgs, ["--quick"], defaults={"out": "results/x"})
    assert s.quick and s.out == "results/x" and s.seeds == 3


def test_periodic_eval_runs_at_its_steps_and_logs_what_the_study_measures():
    from stable_baselines3 import PPO

    from experiments.callbacks import PeriodicEval

    seen = []

    def evaluate(m):
        seen.append(m)
        return {"evaluations": float(len(seen))}

    model = PPO("MlpPolicy", "FourRooms-v0", n_steps=64, batch_size=64, n_epochs=1, seed=0)
    evaluator = PeriodicEval(evaluate, 100, step_key="step", at_start=True, at_end=True)
    model.learn(256, callback=evaluator)
    assert [r["step"] for r in evaluator.curve] == [0.0, 100.0, 200.0, 256.0] and seen[0] is model
    assert evaluator.curve[-1]["evaluations"] == 4.0 and evaluator.seconds > 0
    quiet = PeriodicEval(lambda m: {}, 0)  # every=0: no evaluation during training, none added at the end
    model.learn(64, callback=quiet)
    assert quiet.curve == []


def test_per_condition_keeps_the_order_conditions_first_appear_in():
    runs = [{"condition": "b", "x": 1.0}, {"condition": "a", "x": 2.5}, {"condition": "b", "x": 3.0}]
    counts = per_condition(runs, lambda rs: {"n": len(rs)})
    assert list(counts.items()) == [("b", {"n": 2}), ("a", {"n": 1})]


def test_csv_rows_in_the_given_columns(tmp_path):
    write_csv(tmp_path / "a.csv", [{"k": 1.5, "n": 2}, {"n": 3}], columns=["n", "k"])
    assert (tmp_path / "a.csv").read_text() == "n,k\n2,1.5\n3,\n"
    write_csv(tmp_path / "b.csv", [{"x": 0.1234567}], fmt=lambda v: f"{v:g}", line_end="\r\n")
    assert (tmp_path / "b.csv").read_bytes() == b"x\r\n0.123457\r\n"
    write_csv(tmp_path / "c.csv", [])
    assert not (tmp_path / "c.csv").exists()


def test_four_rooms_headless_run_writes_its_run_directory(tmp_path):
    args = _tiny(tmp_path, "t", steps=2048, budget=20, eval_every=1024, eval_episodes=3)
    summary = four_rooms.main(args)
    out = tmp_path / "t"
    for name in ("feedback.sqlite", "rp.pt", "metrics.csv", "eval.csv", "summary.json"):
        assert (out / name).exists(), name
    saved = json.loads((out / "summary.json").read_text())
    assert saved["transitions"] == summary["transitions"] >= 2048
    assert 0 < saved["labels_used"] <= 20 and saved["eval_episodes"] >= 20
    assert 0.0 <= saved["success"] <= 1.0
    header = next(csv.reader((out / "metrics.csv").open()))
    assert "feedback/labels_used" in header and "rollout/ep_rew_mean" in header


def test_offline_mode_trains_on_a_frozen_reward_model(tmp_path):
    four_rooms.main(_tiny(tmp_path, "collect", steps=1024, budget=10))
    offline = _tiny(tmp_path, "offline", steps=1024, reward_model=str(tmp_path / "collect" / "rp.pt"))
    summary = four_rooms.main(offline)
    assert summary["labels_used"] == 0 and not (tmp_path / "offline" / "feedback.sqlite").exists()


def test_core_study_quick_writes_results(tmp_path):
    args = core_study.StudyArgs(
        conditions="sparse,feedback-potential-b100",
        quick=True,
        out=str(tmp_path / "out"),
        runs=str(tmp_path / "runs"),
    )
    results = core_study.run(args)
    out = tmp_path / "out"
    assert set(results["aggregate"]) == {"sparse", "feedback-potential-b100"}
    for name in ("results.json", "results.csv", "curves.png", "table.md"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    assert len(list(csv.reader((out / "results.csv").open()))) == 3


def test_core_study_runs_each_condition_on_each_layout_asked_for(tmp_path):
    out, runs = tmp_path / "out", tmp_path / "r"
    args = core_study.StudyArgs("sparse,pinned", layouts="100,101", quick=True, out=str(out), runs=str(runs))
    table = {"sparse": {"reward": "sparse"}, "pinned": {"reward": "sparse", "layout": 102}}
    results = core_study.run(args, table)
    assert list(results["aggregate"]) == [
        "sparse/layout-100", "sparse/layout-101", "pinned/layout-102", "sparse/layouts-100,101",
    ]  # fmt: skip
    assert results["aggregate"]["sparse/layouts-100,101"]["seeds"] == 2
    assert [r["layout"] for r in csv.DictReader((out / "results.csv").open())] == ["100", "101", "102"]
    summary = json.loads((runs / "pinned-layout102-s0" / "summary.json").read_text())
    assert summary["layout"] == summary["args"]["layout"] == 102


def test_unknown_condition_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="unknown condition"):
        core_study.run(core_study.StudyArgs(conditions="nope", quick=True, out=str(tmp_path)))


def test_a_run_resumes_with_its_agent_labels_and_spent_budget(tmp_path):
    four_rooms.main(_tiny(tmp_path, "r", steps=2048, budget=30, checkpoint_every=1024))
    from rp_callback.queue import FeedbackQueue

    queue = FeedbackQueue(tmp_path / "r" / "feedback.sqlite", create=False)
    before = queue.counts()["labels"]
    assert before > 0 and (tmp_path / "r" / "agent.json").exists()
    summary = four_rooms.main(_tiny(tmp_path, "r", steps=4096, budget=30, checkpoint_every=1024, resume=True))
    assert 4096 <= summary["transitions"] < 4096 + 2048  # continued from the checkpoint, not from 0
    after = queue.counts()
    assert after["labels"] >= before and summary["labels_used"] == after["labels"]
    assert sum(v for k, v in after.items() if k != "labels") <= 30  # the budget was not spent twice
    assert not list((tmp_path / "r").glob("*.tmp*"))


def test_reward_maps_quick_writes_a_figure_and_summary(tmp_path):
    from experiments import reward_maps

    summary = reward_maps.run(reward_maps.MapArgs(quick=True, out=str(tmp_path)))
    assert (tmp_path / "maps.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "summary.json").read_text())["mean_corr"] == summary["mean_corr"]
    assert -1.0 <= summary["mean_corr"]["10"] <= 1.0


def test_peak_distance_is_how_far_from_the_goal_phi_is_highest(monkeypatch):
    from experiments import reward_maps
    from experiments.envs import FourRoomsEnv

    env = FourRoomsEnv()
    truth = np.where(env.walls, np.nan, -env.dist.astype(float))
    monkeypatch.setattr(reward_maps, "potential_map", lambda model, env: truth)
    assert reward_maps.peak_distance(None, env) == 0  # the true potential peaks at the goal
    ridge = truth.copy()
    ridge[env.dist == 3] = 1.0  # a ridge three steps short of it, higher than the goal
    assert reward_maps.peak_distance(None, env) == 0
    monkeypatch.setattr(reward_maps, "potential_map", lambda model, env: ridge)
    assert reward_maps.peak_distance(None, env) == 3


def test_local_maxima_are_the_cells_no_neighbour_beats_and_the_true_potential_has_none(monkeypatch):
    from experiments import reward_maps
    from experiments.envs import FourRoomsEnv

    env = FourRoomsEnv()
    truth = np.where(env.walls, np.nan, -env.dist.astype(float))
    monkeypatch.setattr(reward_maps, "potential_map", lambda model, env: truth)
    assert reward_maps.local_maxima(None, env) == []
    bump = truth.copy()
    bump[15, 28] = -1.0  # below the goal room's wall: higher than its neighbours, lower than the goal
    monkeypatch.setattr(reward_maps, "potential_map", lambda model, env: bump)
    assert reward_maps.local_maxima(None, env) == [(15, 28)]


def test_goal_labels_counts_the_labelled_windows_that_end_at_the_goal(tmp_path):
    from experiments.envs import SIZE, FourRoomsEnv
    from experiments.four_rooms import Args
    from rp_callback.queue import FeedbackQueue
    from rp_callback.window import Window

    goal = np.array(FourRoomsEnv().goal, dtype=np.float32)

    def window(last_cell):
        obs = np.tile(np.r_[goal - 2, goal] / SIZE, (3, 1)).astype(np.float32)
        nxt = obs.copy()
        nxt[-1, :2] = np.asarray(last_cell, dtype=np.float32) / SIZE
        return Window(obs, np.zeros(3, np.int64), nxt, np.ones(3, bool))

    args = Args(runs=str(tmp_path), name="r", reward="feedback")
    assert np.isnan(core_study.goal_labels(args))  # no queue (yet): unknown, not 0
    queue = FeedbackQueue(tmp_path / "r" / "feedback.sqlite")
    run = queue.ensure_run("r", env_id="FourRooms-v0", label_budget=3)
    ids = queue.enqueue(run, [window(goal), window(goal - 1), window(goal)], [1.0, 0.5, 0.2])
    for i in ids[:2]:
        queue.label(i, 7, "a")  # the third, at the goal too, is never labelled
    assert core_study.goal_labels(args) == 1.0


def _study_outputs_ok(out, conditions):
    results = json.loads((out / "results.json").read_text())
    assert set(results["aggregate"]) == set(conditions)
    for name in ("results.csv", "curves.png", "table.md"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"
    # where the numbers were made: a seed's run is the same run on this CPU and these versions only
    assert set(results["machine"]) == {"cpu", "python", "torch", "numpy", "commit"}
    assert results["machine"]["cpu"] and results["machine"]["torch"] == torch.__version__
    return results


@pytest.mark.parametrize(
    "module, conditions",
    [
        ("study_window", ["w1", "w10"]),
        ("study_gate", ["random-b200", "threshold-0.03"]),
        ("study_scorer", ["noisy-1", "thr-report-mean"]),
        ("study_episode", ["episodes-b100"]),
        ("study_fewer", ["b100-explore", "panel-return"]),
    ],
)
def test_study_quick_runs_write_their_outputs(tmp_path, module, conditions):
    import importlib

    study = importlib.import_module(f"experiments.{module}")
    argv = [
        "--quick",
        "--conditions",
        ",".join(conditions),
        "--out",
        str(tmp_path / "o"),
        "--runs",
        str(tmp_path / "r"),
    ]
    study.main(argv)
    results = _study_outputs_ok(tmp_path / "o", conditions)
    assert all(r["labels_used"] > 0 for r in results["runs"])
    assert (tmp_path / "o" / "curves_vs_labels.png").exists()
    if module == "study_window":
        acc = json.loads((tmp_path / "o" / "accuracy.json").read_text())
        assert set(acc["mean"]) == {"1", "3", "5", "10", "20"}


def test_report_mean_scorer_has_a_ten_times_narrower_scale():
    from experiments.envs import random_walk_windows
    from experiments.four_rooms import ReportMeanScorer
    from labeller.scorer import SimulatedScorer

    windows = [w for w in random_walk_windows(300, seed=3) if w.length == 10]
    report = np.array([ReportMeanScorer(-10, 10).score(w) for w in windows]) - 5.5
    ours = np.array([SimulatedScorer("continuous", -10, 10).score(w) for w in windows]) - 5.5
    assert 0.08 < report.std() / ours.std() < 0.12  # the report's discrete user: a 10x smaller label scale
    assert np.abs(report).max() <= 0.45 + 1e-9


def test_offline_study_quick_collects_fits_and_trains(tmp_path):
    from experiments import study_offline

    results = study_offline.main(["--quick", "--out", str(tmp_path / "o"), "--runs", str(tmp_path / "r")])
    _study_outputs_ok(tmp_path / "o", ["offline-n20"])
    assert results["collection"][0]["windows"] == 20 and (tmp_path / "r" / "rp-n20-s0.pt").exists()
    assert results["runs"][0]["labels_used"] == 0  # the RP was frozen: no label asked


def test_results_page_renders_tables_from_output_files_and_flags_missing_ones(tmp_path):
    from experiments import results_md

    (tmp_path / "results" / "x").mkdir(parents=True)
    (tmp_path / "results" / "x" / "table.md").write_text("| a |\n|---|\n| 1 |\n")
    page = results_md.render(
        "<!-- table: results/x/table.md -->\n<!-- table: results/none/table.md -->", root=tmp_path
    )
    assert "| 1 |" in page and "results/none/table.md` is missing" in page
    with pytest.raises(ValueError, match="unknown marker"):
        results_md.render("<!-- bogus: results/x/table.md -->", root=tmp_path)


def test_benchmark_report_renders_the_committed_outputs(capsys):
    from benchmarks import report

    report.main([])
    out = capsys.readouterr().out
    assert "PPO four rooms (8 envs)" in out and "| run time beside plain PPO |" in out
    assert "| retraining, the library's defaults |" in out  # the whole runs (cadence.json)


def test_scratch_tradeoff_times_both_stopping_rules_and_the_report_reads_it():
    from benchmarks import core_bench, report

    t = core_bench.scratch_tradeoff(quick=True)
    rules = {(r["min_rel_improvement"], r["patience"]) for r in t["rows"]}
    assert rules == {(0.0, 10), (0.01, 5)} and all(r["test_mse"] > 0 for r in t["rows"])
    name, value, _ = report._tradeoff_row(t)
    assert "min_rel_improvement=0.01, patience=5" in name and "MSE" in value


def test_subnormal_benchmark_fits_both_ways_and_puts_the_fit_back():
    import rp_callback.trainer as trainer
    from benchmarks import core_bench

    zeroing = trainer._flush_subnormals
    t = core_bench.subnormal_flush(quick=True)
    assert trainer._flush_subnormals is zeroing
    (row,) = t["rows"]
    assert row["seconds_zeroed"] > 0 and row["seconds_kept"] > 0 and row["same_outputs"]
    assert row["epochs"][0] == row["epochs"][1]


def test_the_matmul_floor_times_the_matmuls_a_real_update_runs():
    from benchmarks import core_bench

    t = core_bench.fit_matmul_floor(quick=True)
    assert t["ms_per_update"] > 0 and t["matmuls_per_update"] == 20
    ops = t["ops_per_update"]
    assert ops["bmm"] + ops["baddbmm"] == 20 and ops["addcdiv_"] == 1  # the update, Adam's step included


def test_the_ppo_only_benchmark_never_overwrites_core_json(capsys, monkeypatch):
    from benchmarks import core_bench

    monkeypatch.setattr(core_bench, "ppo_overhead", lambda *a: pytest.fail("ran instead of refusing"))
    with pytest.raises(SystemExit):
        core_bench.main(["--ppo-only", "1"])
    assert "give --out" in capsys.readouterr().err


def test_benchmark_rounds_rotate_the_order_and_ratios_never_round_up_to_a_goal():
    from benchmarks import core_bench, report

    order = []
    runs = {name: (lambda i, name=name: order.append((i, name)) or 1.0) for name in ("a", "b", "c")}
    rates = core_bench.alternate(runs, 3)
    assert all(len(v) == 3 for v in rates.values())
    assert [name for i, name in order if i == 0][0] == "a" and [name for i, name in order if i == 1][0] == "b"
    assert [sorted(name for i, name in order if i == r) for r in range(3)] == [["a", "b", "c"]] * 3
    assert report._r(0.89997) == "0.899" and report._r(0.9) == "0.900"


def test_callback_profile_split_alternates_and_the_report_reads_it():
    """The split runs plain PPO and the frozen-RP variant in turn, each round starting with the other."""
    from benchmarks import callback_profile as cp
    from benchmarks import report

    order = []
    phases = [p for _, _, p in cp.SB3_PHASES] + [cp.HOOKS, cp.GC]

    def run(variant):
        order.append(variant)
        extra = 1.0 if variant == "frozen_gating" else 0.0
        return 10.0 + extra, {p: i + extra for i, p in enumerate(phases)}

    sp = cp.split(run, rounds=3)
    assert order == ["plain", "frozen_gating", "frozen_gating", "plain", "plain", "frozen_gating"]
    assert sp["median"]["plain"]["run"] == 10.0 and sp["seconds"]["frozen_gating"]["run"] == [11.0] * 3
    table = report.split_table({"steps": 61_440, "split": sp})
    assert "| whole run | 10.000 | 11.000 | +1.000 |" in table
    figures = report.split_figures(sp)
    assert figures["split_beyond"] == 0.0 and figures["split_train"] == 1.0


def test_the_cadence_benchmark_times_a_run_and_its_fits_and_ratios_each_round_to_plain(tmp_path, monkeypatch):
    """A child's run (here in this process) reports its seconds, phases and every fit; the parent puts each
    round's variant against that round's plain run."""
    from benchmarks import cadence

    out = tmp_path / "one.json"
    cadence.child("callback", 4096, 4, 0, out)
    one = json.loads(out.read_text())
    assert one["learn_s"] > 0 and one["labels"] == 4 and one["fits"]
    assert all(f["epochs"] >= 1 and f["seconds"] > 0 and f["join_wait_s"] >= 0 for f in one["fits"])
    assert one["fits"][-1]["labels"] == 4 and "per step: record the step" in one["phases"]

    seconds = {"plain": [10.0, 20.0], "callback": [20.0, 25.0]}
    calls = []

    def fake(variant, steps, budget, seed, tmp, i, threads=1):
        calls.append(variant)
        s = seconds[variant][i]
        fits = [{"labels": 4.0, "epochs": 11.0, "seconds": 0.1, "n_train": 4.0, "join_wait_s": 0.0}]
        return {"process_s": s, "learn_s": s / 2, "phases": {}, "fits": fits if variant != "plain" else []}

    monkeypatch.setattr(cadence, "run_one", fake)
    r = cadence.measure(["plain", "callback"], 2, 4096, 4, 0)
    assert calls == ["plain", "callback", "callback", "plain"]
    assert r["ratios"]["callback"]["process_s"]["rounds"] == [0.5, 0.8]
    assert "| retraining, the library's defaults | this one | 1 | 0.650 (0.50-0.80)" in cadence.format_report(
        r
    )


def test_the_image_benchmark_times_plain_frozen_and_retraining_cnn_runs_and_sizes_their_windows(
    tmp_path, monkeypatch
):
    """One tiny round on pixel four rooms (one env, short rollouts): every variant timed against plain, the
    retraining run's queued windows sized as stored and raw, and the table drawn from the figures."""
    from stable_baselines3.common.env_util import make_vec_env

    from benchmarks import image_bench
    from benchmarks.report import image_table, image_values

    def tiny(seed):
        return make_vec_env("FourRooms-v0", n_envs=1, seed=seed, env_kwargs={"obs": "pixels"})

    monkeypatch.setitem(
        image_bench.ENVS, "tiny", (tiny, (-10.0, 10.0), {"n_steps": 64, "batch_size": 64, "n_epochs": 1})
    )
    d = image_bench.overhead("tiny", 192, 1, tmp_path, ("plain", "frozen", "retraining", "overlap"), 1)
    assert set(d["rates"]) == {"plain", "frozen", "retraining", "overlap"} and d["ratio_frozen"] > 0
    assert d["label_budget"] == 10 and d["windows_measured"] > 0
    assert 0 < d["window_stored_bytes"] < d["window_raw_bytes"] == 2 * 10 * 3 * 60 * 60
    assert "| tiny | 192 | " in image_table([{"envs": [d]}]) and "`1`: " in image_table([{"envs": [d]}])
    assert image_values([{"envs": [d]}])["image_tiny_overlap_verdict"] in ("met", "missed")
