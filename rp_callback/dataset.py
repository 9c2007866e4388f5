"""A run's labels as a dataset file: scored windows out of a queue, into another, and a frozen reward model
fit on them, so labels gathered once can be shared and trained on elsewhere.

    python -m rp_callback.dataset export --db runs/rooms/feedback.sqlite --run rooms labels.npz
    python -m rp_callback.dataset import labels.npz --db postgresql+psycopg://user@host/db --run rooms-copy
    python -m rp_callback.dataset fit labels.npz rp.pt [--ensemble-size 5] [--seed 0]

and then, say, ``python -m experiments.four_rooms --reward sparse --reward-model rp.pt``.

The file is a NumPy ``.npz`` read without pickle: per scored window (N of them, padded to one length W with the
mask) ``obs`` (N, W, *obs_shape), ``actions`` (N, W, *act_shape), ``next_obs``, ``mask`` (N, W) bool; per label
``score`` (N,) 1..10, ``labeller`` (N,) str, ``labelled_at`` (N,) unix seconds, ``seconds`` (N,) time taken
(NaN: unknown); where the window came from: ``window_id``, ``env_index``, ``start_step``, ``episode_step`` (-1:
unknown), ``episode_end``; and ``meta``, a JSON string: the format and its version, the run's name, env id,
label budget and its stored config (window length, observation and action spaces). Ground truth and render
states are never exported.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from rp_callback.config import SCORE_HIGH, SCORE_LOW, RewardNetConfig
from rp_callback.queue import FeedbackQueue, validate_score
from rp_callback.window import Window

FORMAT, VERSION = "trajectory-feedback-labels", 1


class DatasetError(ValueError):
    """A file that is not a labels dataset this version reads, or a run it cannot be made from."""


@dataclass(frozen=True)
class LabelDataset:
    """N scored windows and who scored them (shapes in the module docstring); ``meta`` as stored."""

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    mask: np.ndarray
    score: np.ndarray
    labeller: np.ndarray
    labelled_at: np.ndarray
    seconds: np.ndarray
    window_id: np.ndarray
    env_index: np.ndarray
    start_step: np.ndarray
    episode_step: np.ndarray
    episode_end: np.ndarray
    meta: dict[str, Any]

    def __len__(self) -> int:
        return len(self.score)

    @classmethod
    def from_queue(cls, queue: FeedbackQueue, run: str) -> LabelDataset:
        """Every label of run ``run`` in ``queue``, oldest first; raises DatasetError for an unknown run."""
        row = queue.run(run)
        if row is None or row.id is None:
            known = ", ".join(repr(r.name) for r in queue.runs()) or "none"
            raise DatasetError(f"{queue.where} holds no run named {run!r} (runs: {known})")
        rows = queue.labelled(row.id)
        windows = [w for _, w in rows]
        arrays = _stack(windows, int(json.loads(row.config_json or "{}").get("window_len", 0) or 0))
        return cls(
            **arrays,
            score=np.array([lab.score for lab, _ in rows], dtype=np.float64),
            labeller=np.array([lab.labeller for lab, _ in rows], dtype=str),
            labelled_at=np.array([lab.created_at for lab, _ in rows], dtype=np.float64),
            seconds=np.array(
                [np.nan if lab.seconds is None else lab.seconds for lab, _ in rows], dtype=np.float64
            ),
            window_id=np.array([lab.window_id for lab, _ in rows], dtype=np.int64),
            env_index=np.array([w.env_index for w in windows], dtype=np.int64),
            start_step=np.array([w.start_step for w in windows], dtype=np.int64),
            episode_step=np.array(
                [-1 if w.episode_step is None else w.episode_step for w in windows], dtype=np.int64
            ),
            episode_end=np.array([w.episode_end for w in windows], dtype=bool),
            meta={
                "format": FORMAT,
                "version": VERSION,
                "run": row.name,
                "env_id": row.env_id,
                "label_budget": row.label_budget,
                "config": json.loads(row.config_json or "{}"),
                "score_range": [SCORE_LOW, SCORE_HIGH],
            },
        )

    def windows(self) -> list[Window]:
        """The scored windows, as the queue gave them (no truth, no render states)."""
        return [
            Window(
                obs=self.obs[i],
                actions=self.actions[i],
                next_obs=self.next_obs[i],
                mask=self.mask[i],
                env_index=int(self.env_index[i]),
                start_step=int(self.start_step[i]),
                episode_end=bool(self.episode_end[i]),
                episode_step=None if self.episode_step[i] < 0 else int(self.episode_step[i]),
            )
            for i in range(len(self))
        ]

    def save(self, path: str | Path) -> Path:
        """Writes the ``.npz`` atomically (a temp file renamed), so a reader never sees half a dataset."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, meta=np.array(json.dumps(self.meta)), **arrays)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> LabelDataset:
        """Reads a dataset written by ``save``; raises DatasetError saying what is wrong with another file."""
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise
        except (OSError, ValueError) as e:
            raise DatasetError(
                f"{path} is not a labels dataset (.npz written by rp_callback.dataset): {e}"
            ) from e
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in data]
        if missing:
            raise DatasetError(f"{path} is not a labels dataset: it has no {', '.join(missing)}")
        meta = json.loads(str(data.pop("meta")))
        if meta.get("format") != FORMAT:
            raise DatasetError(f"{path} is not a labels dataset (format {meta.get('format')!r})")
        if int(meta.get("version", 0)) > VERSION:
            raise DatasetError(
                f"{path} was written by a newer version of this package (dataset version {meta['version']}, "
                f"this one reads up to {VERSION}): upgrade the package"
            )
        n = len(data["score"])
        uneven = [k for k in names if k != "meta" and len(data[k]) != n]
        if uneven:
            raise DatasetError(f"{path} is damaged: {', '.join(uneven)} do not have {n} rows like score")
        return cls(meta=meta, **{k: data[k] for k in names if k != "meta"})

    def to_queue(self, queue: FeedbackQueue, run: str) -> int:
        """Adds the dataset to ``queue`` as a new run ``run`` of labelled windows; returns the run's id.

        Each window keeps its score, labeller and seconds; the queue stamps the labels with the time of the
        import (the dataset keeps when they were given). Raises RunExistsError if the run exists.
        """
        checked = [validate_score(float(s)) for s in self.score]  # every score, before anything is stored
        run_id = queue.create_run(
            run, env_id=str(self.meta.get("env_id", "")), config=dict(self.meta.get("config") or {})
        )
        ids = queue.enqueue(
            run_id, self.windows(), [0.0] * len(self), env_id=str(self.meta.get("env_id", ""))
        )
        for i, (window_id, score) in enumerate(zip(ids, checked, strict=True)):
            seconds = None if np.isnan(self.seconds[i]) else float(self.seconds[i])
            queue.label(window_id, score, str(self.labeller[i]) or "unknown", seconds=seconds)
        return run_id


def _stack(windows: Sequence[Window], window_len: int) -> dict[str, np.ndarray]:
    """obs, actions, next_obs and mask of windows padded to one length (the run's, or the longest)."""
    width = max([window_len, *(len(w.mask) for w in windows)])

    def pad(a: np.ndarray) -> np.ndarray:
        out = np.zeros((width, *a.shape[1:]), dtype=a.dtype)
        out[: len(a)] = a
        return out

    if not windows:
        empty = np.zeros((0, width), dtype=np.float32)
        return {"obs": empty, "actions": empty, "next_obs": empty, "mask": np.zeros((0, width), dtype=bool)}
    return {
        k: np.stack([pad(getattr(w, k)) for w in windows]) for k in ("obs", "actions", "next_obs", "mask")
    }


def fit(dataset: LabelDataset, config: RewardNetConfig | None = None, seed: int = 0) -> Any:
    """A reward model fit on the dataset's labels (each labeller's own, for calibration and ranking); returns
    the ``RewardModel``, to save and use frozen (``reward_model=`` of the callback)."""
    from rp_callback.reward_net import RewardModel, _space_from_dict
    from rp_callback.trainer import LabelSet, fit_reward_model

    stored = dataset.meta.get("config") or {}
    if "observation_space" not in stored or "action_space" not in stored:
        raise DatasetError(
            f"the dataset of run {dataset.meta.get('run')!r} does not record the env's observation and action "
            "spaces (its run was not made by TrajectoryFeedbackCallback), so no reward model can be built for it"
        )
    if len(dataset) == 0:
        raise DatasetError(f"the dataset of run {dataset.meta.get('run')!r} holds no labels to fit on")
    config = config or RewardNetConfig()
    labels = LabelSet(config.val_fraction, seed)
    for window, score, who in zip(dataset.windows(), dataset.score, dataset.labeller, strict=True):
        labels.add(window, float(score), str(who))
    model = RewardModel(
        _space_from_dict(stored["observation_space"]),
        _space_from_dict(stored["action_space"]),
        config,
        seed=seed,
        window_len=int(dataset.mask.shape[1]),
    )
    batch, targets = labels.batch()
    rng = np.random.default_rng(seed)
    fit_reward_model(model, batch, targets, rng, held_out=labels.held_out(), labellers=labels.labellers())
    return model


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring); 2 with a message for bad input."""
    p = argparse.ArgumentParser(prog="python -m rp_callback.dataset", description=__doc__.split("\n\n")[0])
    commands = p.add_subparsers(dest="command", required=True)
    out = commands.add_parser("export", help="write a run's labels to a dataset file")
    out.add_argument("--db", required=True, help="the queue: a SQLite file or a database URL")
    out.add_argument("--run", required=True, help="the run's name")
    out.add_argument("path", type=Path, help="the .npz to write")
    into = commands.add_parser("import", help="add a dataset to a queue as a new run of labelled windows")
    into.add_argument("path", type=Path)
    into.add_argument("--db", required=True, help="the queue: a SQLite file or a database URL")
    into.add_argument("--run", help="the new run's name (default: the dataset's)")
    train = commands.add_parser("fit", help="fit a frozen reward model (rp.pt) on a dataset")
    train.add_argument("path", type=Path)
    train.add_argument("model", type=Path, help="where to write the reward model")
    train.add_argument("--ensemble-size", type=int, default=RewardNetConfig.ensemble_size)
    train.add_argument("--form", choices=("potential", "free", "sas"), default=RewardNetConfig.form)
    train.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    from rp_callback.db import QueueFileError
    from rp_callback.queue import RunExistsError

    try:
        if a.command == "export":
            data = LabelDataset.from_queue(FeedbackQueue(a.db, create=False), a.run)
            data.save(a.path)
            print(f"{len(data)} labels of run {a.run!r} -> {a.path}")
        elif a.command == "import":
            data = LabelDataset.load(a.path)
            name = a.run or str(data.meta["run"])
            data.to_queue(FeedbackQueue(a.db), name)
            print(f"{len(data)} labels from {a.path} -> run {name!r}")
        else:
            data = LabelDataset.load(a.path)
            model = fit(data, RewardNetConfig(ensemble_size=a.ensemble_size, form=a.form), seed=a.seed)
            model.save(a.model)
            print(f"reward model fit on {len(data)} labels -> {a.model}")
    except (DatasetError, QueueFileError, RunExistsError, FileNotFoundError) as e:
        print(f"python -m rp_callback.dataset {a.command}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
