"""A run's labels as a dataset: export -> file -> import into another queue (the other database) -> the same
dataset, exactly; and a frozen reward model fit on a dataset drives an agent."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import random_four_rooms_windows

from experiments.envs import FourRoomsEnv
from rp_callback.dataset import DatasetError, LabelDataset, fit, main
from rp_callback.queue import FeedbackQueue, RunExistsError
from rp_callback.reward_net import space_to_dict

SPACES = {
    "window_len": 10,
    "observation_space": space_to_dict(FourRoomsEnv().observation_space),
    "action_space": space_to_dict(FourRoomsEnv().action_space),
}


def _labelled_run(db, n=12, run="rooms"):
    """A run with n windows: most scored by two labellers, one skipped, one still pending."""
    queue = FeedbackQueue(db)
    run_id = queue.create_run(run, env_id="FourRooms-v0", label_budget=50, config=SPACES)
    windows = random_four_rooms_windows(n)
    ids = queue.enqueue(run_id, windows, [float(i) for i in range(n)], env_id="FourRooms-v0")
    for k, wid in enumerate(ids[:-2]):
        queue.label(wid, 1 + (k * 3) % 10, "ada" if k % 2 else "bob", seconds=None if k == 0 else 0.5 * k)
    queue.skip(ids[-2], "ada")
    return queue, ids, windows


def _same(a: LabelDataset, b: LabelDataset, but=("window_id", "labelled_at")) -> None:
    for name in ("obs", "actions", "next_obs", "mask", "score", "labeller", "seconds", "labelled_at", "window_id",
                 "env_index", "start_step", "episode_step", "episode_end"):  # fmt: skip
        if name in but:
            continue
        x, y = getattr(a, name), getattr(b, name)
        assert (
            x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
        ), name


def test_export_import_export_is_exact_across_databases(tmp_path, postgres):
    queue, ids, windows = _labelled_run(tmp_path / "a.sqlite")
    exported = LabelDataset.from_queue(queue, "rooms")
    assert (
        len(exported) == 10 and list(exported.window_id) == ids[:-2]
    )  # the skipped and pending are not labels
    assert set(exported.labeller) == {"ada", "bob"} and np.isnan(exported.seconds[0])
    assert np.array_equal(exported.obs[3], windows[3].obs) and exported.obs.dtype == windows[3].obs.dtype
    assert exported.meta["config"]["observation_space"] == SPACES["observation_space"]
    path = exported.save(tmp_path / "labels.npz")
    loaded = LabelDataset.load(path)
    _same(exported, loaded, but=())
    assert loaded.meta == exported.meta

    server = FeedbackQueue(postgres.database())
    loaded.to_queue(server, "rooms-copy")
    again = LabelDataset.from_queue(server, "rooms-copy")
    _same(exported, again)
    assert again.meta["config"] == exported.meta["config"] and again.meta["env_id"] == "FourRooms-v0"
    with pytest.raises(RunExistsError):
        loaded.to_queue(server, "rooms-copy")


def test_bad_files_and_runs_are_refused_with_what_is_wrong(tmp_path):
    queue, _, _ = _labelled_run(tmp_path / "a.sqlite")
    with pytest.raises(DatasetError, match="no run named 'nope'.*'rooms'"):
        LabelDataset.from_queue(queue, "nope")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="not a labels dataset"):
        LabelDataset.load(junk)
    other = tmp_path / "other.npz"
    np.savez(other, score=np.zeros(3))
    with pytest.raises(DatasetError, match="it has no obs"):
        LabelDataset.load(other)
    assert main(["export", "--db", str(tmp_path / "a.sqlite"), "--run", "nope", str(tmp_path / "x.npz")]) == 2
    assert not (tmp_path / "x.npz").exists()
    bare = FeedbackQueue(tmp_path / "b.sqlite")
    bare_run = bare.create_run("bare")
    (wid,) = bare.enqueue(bare_run, random_four_rooms_windows(1), [0.0])
    bare.label(wid, 5, "ada")
    with pytest.raises(DatasetError, match="does not record the env's observation and action spaces"):
        fit(LabelDataset.from_queue(bare, "bare"))


def test_commands_export_fit_and_the_frozen_model_drives_an_agent(tmp_path):
    from stable_baselines3 import PPO

    from labeller.scorer import SimulatedScorer
    from rp_callback import RewardModel, TrajectoryFeedbackCallback

    queue = FeedbackQueue(tmp_path / "q.sqlite")
    run = queue.create_run("rooms", env_id="FourRooms-v0", config=SPACES)
    windows = random_four_rooms_windows(60)
    ids = queue.enqueue(run, windows, [0.0] * 60)
    scorer = SimulatedScorer("discrete", -10, 10)
    for wid, w in zip(ids, windows, strict=True):
        queue.label(wid, scorer.score(w), "sim")
    data, model_path = tmp_path / "labels.npz", tmp_path / "rp.pt"
    assert main(["export", "--db", str(tmp_path / "q.sqlite"), "--run", "rooms", str(data)]) == 0
    assert main(["fit", str(data), str(model_path), "--ensemble-size", "2", "--seed", "1"]) == 0
    model = RewardModel.load(model_path)
    assert model.trained and model.config.ensemble_size == 2
    # the same dataset and seed give the same model
    again = fit(LabelDataset.load(data), model.config, seed=1)
    batch = {
        k: v[:5]
        for k, v in LabelDataset.load(data).__dict__.items()
        if k in ("obs", "actions", "next_obs", "mask")
    }
    assert np.allclose(model.predict_windows(batch)[0], again.predict_windows(batch)[0])
    agent = PPO("MlpPolicy", FourRoomsEnv(), n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    agent.learn(128, callback=TrajectoryFeedbackCallback(db=None, reward_model=str(model_path)))
    assert agent.num_timesteps >= 128
