"""A run's labels as a dataset: export -> file -> import into another queue (the other database) -> the same
dataset, exactly; and a frozen reward model fit on a dataset drives an agent."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import random_four_rooms_windows

from experiments.envs import FourRoomsEnv
from rp_callback.dataset import DatasetError, LabelDataset, fit, main
from rp_callback.queue import FeedbackQueue, InvalidScoreError, RunExistsError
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


@pytest.mark.parametrize("suffix", [".npz", ".parquet"])
def test_export_import_export_is_exact_across_databases(tmp_path, postgres, suffix):
    queue, ids, windows = _labelled_run(tmp_path / "a.sqlite")
    exported = LabelDataset.from_queue(queue, "rooms")
    assert (
        len(exported) == 10 and list(exported.window_id) == ids[:-2]
    )  # the skipped and pending are not labels
    assert set(exported.labeller) == {"ada", "bob"} and np.isnan(exported.seconds[0])
    assert np.array_equal(exported.obs[3], windows[3].obs) and exported.obs.dtype == windows[3].obs.dtype
    assert exported.meta["config"]["observation_space"] == SPACES["observation_space"]
    path = exported.save(tmp_path / f"labels{suffix}")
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


def test_a_parquet_file_is_a_table_of_windows_and_imports_to_the_labels_an_npz_gives(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    queue, _, _ = _labelled_run(tmp_path / "a.sqlite")
    exported = LabelDataset.from_queue(queue, "rooms")
    table = pq.read_table(exported.save(tmp_path / "labels.parquet"))
    assert table.num_rows == 10 and table.column_names == [*LabelDataset.__dataclass_fields__][:-1]
    obs_dim = exported.obs.shape[2]
    assert table.schema.field("obs").type == pa.list_(pa.list_(pa.float32(), obs_dim), 10)
    assert table.column("labeller").to_pylist() == list(exported.labeller)
    assert table.schema.metadata[b"trajectory-feedback-labels"].decode().startswith('{"format"')
    exported.save(tmp_path / "labels.npz")
    imported = []
    for name in ("labels.npz", "labels.parquet"):
        into = tmp_path / f"{name}.sqlite"
        assert main(["import", str(tmp_path / name), "--db", str(into), "--run", "copy"]) == 0
        imported.append(FeedbackQueue(into))
    (a, _), (b, _) = (q.labelled(q.run("copy").id)[0] for q in imported)
    assert (a.score, a.labeller, a.seconds) == (b.score, b.labeller, b.seconds)
    _same(*(LabelDataset.from_queue(q, "copy") for q in imported), but=("labelled_at",))


def test_parquet_keeps_every_dtype_and_shape_of_image_and_box_windows(tmp_path):
    rng = np.random.default_rng(0)
    n, w = 3, 4
    data = LabelDataset(
        obs=rng.integers(0, 255, (n, w, 2, 3, 3), dtype=np.uint8),  # stacked image frames
        actions=rng.normal(size=(n, w, 2)).astype(np.float32),
        next_obs=rng.integers(0, 255, (n, w, 2, 3, 3), dtype=np.uint8),
        mask=np.arange(w)[None].repeat(n, 0) < np.array([[4], [2], [1]]),
        score=np.array([1.0, 5.5, 10.0]),
        labeller=np.array(["ada", "", "bartholomew"], dtype=str),
        labelled_at=np.array([1.7e9, 1.7e9 + 0.125, 1.7e9 + 1]),
        seconds=np.array([np.nan, 0.25, 3.0]),
        window_id=np.array([7, 8, 2**40], dtype=np.int64),
        env_index=np.zeros(n, dtype=np.int64),
        start_step=np.array([0, 10, 20], dtype=np.int64),
        episode_step=np.array([-1, 0, 5], dtype=np.int64),
        episode_end=np.array([False, True, False]),
        meta={"format": "trajectory-feedback-labels", "version": 1, "run": "pix", "config": {}},
    )
    back = LabelDataset.load(data.save(tmp_path / "pix.parquet"))
    _same(data, back, but=())
    assert back.meta == data.meta and back.labeller.dtype == np.dtype("<U11")


def test_without_pyarrow_a_parquet_dataset_names_the_extra_and_nothing_is_written(tmp_path, monkeypatch):
    queue, _, _ = _labelled_run(tmp_path / "a.sqlite")
    exported = LabelDataset.from_queue(queue, "rooms")
    exported.save(tmp_path / "made.parquet")
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if it were not installed
    with pytest.raises(DatasetError, match=r'pip install "trajectory-feedback\[parquet\]"'):
        exported.save(tmp_path / "labels.parquet")
    with pytest.raises(DatasetError, match="needs pyarrow"):
        LabelDataset.load(tmp_path / "made.parquet")
    assert (
        main(["export", "--db", str(tmp_path / "a.sqlite"), "--run", "rooms", str(tmp_path / "x.parquet")])
        == 2
    )
    assert not list(tmp_path.glob("labels*")) and not list(tmp_path.glob("x*"))


def _refused_and_nothing_stored(tmp_path, path, match):
    """``path`` is refused with ``match`` when loaded, and an import of it stores nothing in a queue."""
    with pytest.raises(DatasetError, match=match):
        LabelDataset.load(path)
    into = tmp_path / "into.sqlite"
    assert main(["import", str(path), "--db", str(into), "--run", "x"]) == 2
    assert not into.exists() or FeedbackQueue(into).runs() == []


def test_bad_dataset_files_say_what_to_fix_and_store_nothing(tmp_path, capsys):
    import pyarrow as pa
    import pyarrow.parquet as pq

    queue, _, _ = _labelled_run(tmp_path / "a.sqlite")
    exported = LabelDataset.from_queue(queue, "rooms")
    with pytest.raises(DatasetError, match="name it labels.npz or labels.parquet"):
        exported.save(tmp_path / "labels.csv")
    assert main(["export", "--db", str(tmp_path / "a.sqlite"), "--run", "rooms", str(tmp_path / "l.h5")]) == 2
    assert "is a .npz (NumPy) or .parquet" in capsys.readouterr().err
    good = {s: exported.save(tmp_path / f"good{s}").read_bytes() for s in (".npz", ".parquet")}
    renamed = tmp_path / "labels.dat"
    renamed.write_bytes(good[".npz"])
    _refused_and_nothing_stored(tmp_path, renamed, r"not '\.dat': name it labels\.npz")
    for suffix, data in good.items():
        for cut in (len(data) // 2, len(data) - 10):  # cut short in the middle, or just its end
            short = tmp_path / f"short{suffix}"
            short.write_bytes(data[:cut])
            _refused_and_nothing_stored(tmp_path, short, "cut short or damaged.*export the run again")
    table = pq.read_table(tmp_path / "good.parquet")
    pq.write_table(table.drop_columns(["obs", "mask"]), tmp_path / "partial.parquet")
    _refused_and_nothing_stored(tmp_path, tmp_path / "partial.parquet", "it has no obs, mask")
    pq.write_table(table.replace_schema_metadata({}), tmp_path / "bare.parquet")
    _refused_and_nothing_stored(tmp_path, tmp_path / "bare.parquet", "it has no meta")
    arrays = {k: getattr(exported, k) for k in LabelDataset.__dataclass_fields__ if k != "meta"}
    meta = np.array('{"format": "trajectory-feedback-labels", "version": 1}')
    np.savez(tmp_path / "mask.npz", meta=meta, **{**arrays, "mask": exported.mask.astype(np.int8)})
    _refused_and_nothing_stored(tmp_path, tmp_path / "mask.npz", "damaged: .* with a bool mask")
    np.savez(tmp_path / "meta.npz", meta=np.array("{not json"), **arrays)
    _refused_and_nothing_stored(tmp_path, tmp_path / "meta.npz", "its meta is not JSON")
    bad = pa.table({**{n: table.column(n) for n in table.column_names if n != "score"},
                    "score": pa.array([11.0] * 10)}, metadata=table.schema.metadata)  # fmt: skip
    pq.write_table(bad, tmp_path / "score.parquet")
    into = FeedbackQueue(tmp_path / "scores.sqlite")
    with pytest.raises(InvalidScoreError):
        LabelDataset.load(tmp_path / "score.parquet").to_queue(into, "x")
    assert into.runs() == []  # every score is checked before the run is made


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
