"""``--db``: a study's runs share one label queue, each under its own run name, and a study refuses to start
fresh runs the queue already holds."""

import dataclasses
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: it fixes its GL backend then

import pytest

from experiments import core_study, hopper, study_offline
from experiments.cli import parse_args
from rp_callback.dataset import LabelDataset
from rp_callback.queue import FeedbackQueue


def test_every_study_command_line_takes_a_db():
    url = "postgresql+psycopg://lab:secret@dbhost/feedback"
    assert parse_args(core_study.StudyArgs, ["--db", url]).db == url
    assert parse_args(hopper.Args, ["--db", url]).db == url
    assert parse_args(study_offline.OfflineArgs, ["--db", url]).db == url


def test_a_quick_study_puts_every_run_in_the_one_queue_and_refuses_to_redo_them(tmp_path, db_url):
    db = db_url  # a SQLite file, then a database on the PostgreSQL server
    args = core_study.StudyArgs(
        conditions="sparse,feedback-potential-b50,feedback-potential-b100",
        quick=True,
        out=str(tmp_path / "out"),
        runs=str(tmp_path / "runs"),
        db=db,
    )
    results = core_study.run(args)
    queue = FeedbackQueue(db, create=False)
    runs = {r.name: r for r in queue.runs()}
    assert set(runs) == {"feedback-potential-b50-s0", "feedback-potential-b100-s0"}  # sparse asks nothing
    assert [runs[n].label_budget for n in sorted(runs)] == [100, 50]
    for row in results["runs"]:
        if row["condition"] != "sparse":
            assert queue.counts(runs[f"{row['condition']}-s0"].id)["labels"] == row["labels_used"] > 0
    assert not list((tmp_path / "runs").rglob("feedback.sqlite"))  # no run kept a queue of its own
    assert (tmp_path / "runs" / "feedback-potential-b50-s0" / "rp.pt").is_file()  # its model beside its run
    with pytest.raises(SystemExit, match=r"already holds run\(s\) \['feedback-potential-b100-s0'"):
        core_study.run(args)
    assert len(queue.runs()) == 2  # the refused study trained and wrote nothing
    again = core_study.run(dataclasses.replace(args, reuse=True))  # finished runs are taken as they are
    assert [r["seconds"] for r in again["runs"]] == [r["seconds"] for r in results["runs"]]


def test_a_study_writes_a_database_url_without_its_password(tmp_path, monkeypatch):
    import json

    monkeypatch.setattr(core_study, "refuse_runs_the_queue_holds", lambda db, names: None)
    url = "postgresql+psycopg://lab:secret@dbhost/feedback"
    args = core_study.StudyArgs(
        conditions="sparse", quick=True, out=str(tmp_path / "out"), runs=str(tmp_path / "runs"), db=url
    )
    core_study.run(args)
    text = (tmp_path / "out" / "results.json").read_text()
    assert (
        "secret" not in text
        and json.loads(text)["settings"]["db"] == "postgresql+psycopg://lab:***@dbhost/feedback"
    )


def test_hopper_runs_share_the_queue(tmp_path):
    db = tmp_path / "q.sqlite"
    argv = [
        "--steps", "300", "--seeds", "1", "--budgets", "8", "--conditions", "rp-8", "--net-arch", "8",
        "--learning-starts", "100", "--eval-every", "10000", "--eval-episodes", "1", "--max-episode-steps", "50",
        "--runs-dir", str(tmp_path / "runs"), "--out-dir", str(tmp_path / "out"), "--db", str(db),
    ]  # fmt: skip
    hopper.main(argv)
    queue = FeedbackQueue(db, create=False)
    (run,) = queue.runs()
    assert (run.name, run.label_budget, run.env_id) == ("rp-8-s0", 8, "SparseHopper-v0")
    assert not (tmp_path / "runs" / "rp-8-s0" / "feedback.sqlite").exists()
    with pytest.raises(SystemExit, match="already holds"):
        hopper.main(argv)


def test_the_offline_study_keeps_its_scored_windows_as_a_dataset(tmp_path):
    db = tmp_path / "q.sqlite"
    argv = ["--quick", "--out", str(tmp_path / "out"), "--runs", str(tmp_path / "runs"), "--db", str(db)]
    study_offline.main(argv)
    queue = FeedbackQueue(db, create=False)
    (run,) = queue.runs()
    assert run.name == "dense-s0" and run.finished_at is not None
    data = LabelDataset.from_queue(queue, "dense-s0")
    assert len(data) == 20 and set(data.labeller) == {"sim:discrete"}  # the 20 windows the RP was fit on
    assert "observation_space" in data.meta["config"]  # so `python -m rp_callback.dataset fit` can use it
    with pytest.raises(SystemExit, match=r"already holds run\(s\) \['dense-s0'\]"):
        study_offline.main(argv)


def test_reuse_takes_a_run_from_before_a_setting_existed_and_not_one_with_another_value(tmp_path):
    import json

    args = core_study._job_args(("c", 0, {"steps": 2048, "runs": str(tmp_path)}, True))
    run = tmp_path / args.name
    run.mkdir()
    older = {k: v for k, v in dataclasses.asdict(args).items() if k not in ("return_fraction", "layout")}
    (run / "summary.json").write_text(json.dumps({"args": older, "success": 1.0}))
    assert core_study._finished(args) == {"args": older, "success": 1.0}  # the new settings at their defaults
    other = {**older, "return_fraction": 0.25}
    (run / "summary.json").write_text(json.dumps({"args": other, "success": 1.0}))
    assert core_study._finished(args) is None  # made with another value: run again


def test_reuse_ignores_a_setting_taken_out_since_where_the_run_had_it_off(tmp_path):
    import json

    args = core_study._job_args(("c", 0, {"steps": 2048, "runs": str(tmp_path)}, True))
    run = tmp_path / args.name
    run.mkdir()
    mine = dataclasses.asdict(args)
    (run / "summary.json").write_text(json.dumps({"args": {**mine, "gone": False}, "success": 1.0}))
    assert core_study._finished(args) is not None  # off: what the code does without it
    (run / "summary.json").write_text(json.dumps({"args": {**mine, "gone": 0.5}, "success": 1.0}))
    assert core_study._finished(args) is None  # on: the run did something the code no longer does
