"""A run's labels as a dataset file: scored windows out of a queue, into another, and a frozen reward model
fit on them, so labels gathered once can be shared and trained on elsewhere.

    python -m rp_callback.dataset export --db runs/rooms/feedback.sqlite --run rooms labels.npz
    python -m rp_callback.dataset import labels.npz --db postgresql+psycopg://user@host/db --run rooms-copy
    python -m rp_callback.dataset fit labels.npz rp.pt [--ensemble-size 5] [--seed 0]

and then, say, ``python -m experiments.four_rooms --reward sparse --reward-model rp.pt``.

The file's suffix picks its format: ``.npz`` (NumPy, read without pickle) or ``.parquet`` (Apache Parquet, with
the ``parquet`` extra: ``pip install "trajectory-feedback[parquet]"``). Either holds, per scored window (N of
them, padded to one length W with the mask), ``obs`` (N, W, *obs_shape), ``actions`` (N, W, *act_shape),
``next_obs``, ``mask`` (N, W) bool; per label ``score`` (N,) 1..10, ``labeller`` (N,) str, ``labelled_at`` (N,)
unix seconds, ``seconds`` (N,) time taken (NaN: unknown); where the window came from: ``window_id``,
``env_index``, ``start_step``, ``episode_step`` (-1: unknown), ``episode_end``; and ``meta``, a JSON string: the
format and its version, the run's name, env id, label budget and its stored config (window length,
observation and action spaces). A Parquet file has one row per window, the arrays as nested fixed-size lists
of their own dtype (obs: W lists of obs_dim float32), and ``meta`` in the schema's metadata under
``trajectory-feedback-labels``. Ground truth and render states are never exported.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from rp_callback.config import SCORE_HIGH, SCORE_LOW, RewardNetConfig
from rp_callback.queue import FeedbackQueue, validate_score
from rp_callback.window import Window

FORMAT, VERSION = "trajectory-feedback-labels", 1
SUFFIXES = (".npz", ".parquet")
# the arrays of one scored window each, (N, W, ...); every other array is one value per label, (N,)
WINDOW_ARRAYS = ("obs", "actions", "next_obs", "mask")


class DatasetError(ValueError):
    """A file that is not a labels dataset this version reads, or a run it cannot be made from."""


def _suffix(path: Path) -> str:
    """The dataset format ``path`` names by its suffix; raises DatasetError for any other."""
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        found = f"not {suffix!r}" if suffix else "and this name has none"
        raise DatasetError(
            f"{path}: a labels dataset is a .npz (NumPy) or .parquet (Apache Parquet) file, chosen by the "
            f"name's suffix, {found}: name it {path.stem}.npz or {path.stem}.parquet"
        )
    return suffix


def _pyarrow() -> tuple[Any, Any]:
    """pyarrow and pyarrow.parquet; raises DatasetError naming the extra that installs them."""
    try:
        import pyarrow
        import pyarrow.parquet
    except ImportError as e:
        raise DatasetError(
            "a .parquet dataset needs pyarrow, which is not installed: pip install "
            '"trajectory-feedback[parquet]" (or pyarrow itself), or use a .npz file instead'
        ) from e
    return pyarrow, pyarrow.parquet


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
        """Writes the dataset as ``.npz`` or ``.parquet`` (by the suffix) atomically (a temp file renamed), so
        a reader never sees half a dataset; raises DatasetError, writing nothing, for another suffix."""
        path = Path(path)
        arrays = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "meta"}
        table = _arrow_table(arrays, self.meta) if _suffix(path) == ".parquet" else None
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix + ".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                if table is None:
                    np.savez_compressed(f, meta=np.array(json.dumps(self.meta)), **arrays)
                else:
                    _pyarrow()[1].write_table(table, f)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | Path) -> LabelDataset:
        """Reads a dataset written by ``save``; raises DatasetError saying what is wrong with another file."""
        path = Path(path)
        data = _read_parquet(path) if _suffix(path) == ".parquet" else _read_npz(path)
        names = [f.name for f in fields(cls)]
        missing = [n for n in names if n not in data]
        if missing:
            raise DatasetError(
                f"{path} is not a labels dataset: it has no {', '.join(missing)} (a file written by "
                "`python -m rp_callback.dataset export` has every one; export the run again)"
            )
        try:
            meta = json.loads(str(data.pop("meta")))
        except ValueError as e:
            raise DatasetError(f"{path} is damaged: its meta is not JSON ({e}); export the run again") from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            found = meta.get("format") if isinstance(meta, dict) else None
            raise DatasetError(f"{path} is not a labels dataset (format {found!r})")
        if not isinstance(meta.get("version", 0), int):
            raise DatasetError(f"{path} is damaged: its dataset version is {meta['version']!r}, not a number")
        if meta.get("version", 0) > VERSION:
            raise DatasetError(
                f"{path} was written by a newer version of this package (dataset version {meta['version']}, "
                f"this one reads up to {VERSION}): upgrade the package"
            )
        arrays = {k: data[k] for k in names if k != "meta"}
        _check_shapes(path, arrays)
        return cls(meta=meta, **arrays)

    def to_queue(self, queue: FeedbackQueue, run: str) -> int:
        """Adds the dataset to ``queue`` as a new run ``run`` of labelled windows; returns the run's id.

        Each window keeps its score, labeller and seconds; the queue stamps the labels with the time of the
        import (the dataset keeps when they were given). Every score and labeller is checked before anything
        is stored: raises InvalidScoreError or DatasetError for a bad one, RunExistsError if the run exists.
        """
        checked = [validate_score(float(s)) for s in self.score]
        labellers = [str(who) or "unknown" for who in self.labeller]
        if long := [who for who in labellers if len(who) > 200]:
            raise DatasetError(f"labeller names are at most 200 characters, not {long[0][:40]!r}...")
        windows = self.windows()
        env_id = str(self.meta.get("env_id", ""))
        run_id = queue.create_run(run, env_id=env_id, config=dict(self.meta.get("config") or {}))
        ids = queue.enqueue(run_id, windows, [0.0] * len(self), env_id=env_id)
        for i, (window_id, score) in enumerate(zip(ids, checked, strict=True)):
            seconds = None if np.isnan(self.seconds[i]) else float(self.seconds[i])
            queue.label(window_id, score, labellers[i], seconds=seconds)
        return run_id


def _check_shapes(path: Path, data: dict[str, np.ndarray]) -> None:
    """Raises DatasetError unless every array of ``data`` (a dataset's, but ``meta``) has one row per label
    and the windows' arrays agree."""
    n = len(data["score"]) if data["score"].ndim else 0
    uneven = [k for k, v in data.items() if v.ndim == 0 or len(v) != n]
    if uneven:
        raise DatasetError(f"{path} is damaged: {', '.join(uneven)} do not have {n} rows like score")
    obs, mask = data["obs"], data["mask"]
    flat = [k for k, v in data.items() if (v.ndim < 2 if k in WINDOW_ARRAYS else v.ndim != 1)]
    if flat:
        raise DatasetError(f"{path} is damaged: {', '.join(flat)} do not have the shape a dataset's do")
    width = obs.shape[1]
    if mask.dtype != bool or mask.shape != (n, width) or data["next_obs"].shape != obs.shape:
        raise DatasetError(
            f"{path} is damaged: obs {obs.shape}, next_obs {data['next_obs'].shape} and mask {mask.shape} "
            f"({mask.dtype}) do not describe {n} windows of {width} steps with a bool mask"
        )
    if data["actions"].shape[1] != width:
        raise DatasetError(f"{path} is damaged: actions {data['actions'].shape} are not {width} per window")


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise DatasetError(
            f"{path} is not a labels dataset (.npz written by rp_callback.dataset), or it is cut short or "
            f"damaged ({e}): export the run again"
        ) from e


def _arrow_table(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> Any:
    """The dataset as an Arrow table: one row per window, each array of a window as nested fixed-size lists."""
    pa, _ = _pyarrow()
    columns = {}
    for name, x in arrays.items():
        if x.dtype.kind == "U":
            columns[name] = pa.array(x.tolist(), type=pa.string())
            continue
        if 0 in x.shape[1:]:
            raise DatasetError(
                f"{name} has a zero-length axis {x.shape}, which Parquet cannot hold: use .npz"
            )
        column = pa.array(x.reshape(-1))
        for size in reversed(x.shape[1:]):
            column = pa.FixedSizeListArray.from_arrays(column, size)
        columns[name] = column
    return pa.table(columns, metadata={FORMAT: json.dumps(meta)})


def _read_parquet(path: Path) -> dict[str, np.ndarray]:
    pa, pq = _pyarrow()
    try:
        table = pq.read_table(path)
        data = {name: _from_arrow(pa, table.column(name).combine_chunks()) for name in table.column_names}
        meta = (table.schema.metadata or {}).get(FORMAT.encode())
        if meta is not None:
            data["meta"] = np.array(meta.decode())
    except FileNotFoundError:
        raise
    except (OSError, ValueError, pa.ArrowException) as e:
        raise DatasetError(
            f"{path} is not a labels dataset (.parquet written by rp_callback.dataset), or it is cut short or "
            f"damaged ({e}): export the run again"
        ) from e
    return data


def _from_arrow(pa: Any, column: Any) -> np.ndarray:
    """A column written by ``_arrow_table`` back as the array it was: (rows, *the lists' sizes)."""
    shape = [len(column)]
    while pa.types.is_fixed_size_list(column.type):
        if column.null_count:
            raise ValueError("a list is missing")
        shape.append(column.type.list_size)
        column = column.flatten()
    if column.null_count:
        raise ValueError(f"{column.null_count} values are missing")
    if pa.types.is_string(column.type) or pa.types.is_large_string(column.type):
        return np.array(column.to_pylist(), dtype=str).reshape(shape)
    return np.asarray(column.to_numpy(zero_copy_only=False)).reshape(shape)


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
    out.add_argument("path", type=Path, help="the .npz or .parquet to write")
    into = commands.add_parser("import", help="add a dataset to a queue as a new run of labelled windows")
    into.add_argument("path", type=Path, help="a .npz or .parquet dataset")
    into.add_argument("--db", required=True, help="the queue: a SQLite file or a database URL")
    into.add_argument("--run", help="the new run's name (default: the dataset's)")
    train = commands.add_parser("fit", help="fit a frozen reward model (rp.pt) on a dataset")
    train.add_argument("path", type=Path, help="a .npz or .parquet dataset")
    train.add_argument("model", type=Path, help="where to write the reward model")
    train.add_argument("--ensemble-size", type=int, default=RewardNetConfig.ensemble_size)
    train.add_argument("--form", choices=("potential", "free", "sas"), default=RewardNetConfig.form)
    train.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    from rp_callback.db import QueueFileError
    from rp_callback.queue import InvalidScoreError, RunExistsError

    try:
        if a.command == "export":
            if _suffix(a.path) == ".parquet":  # before the queue is opened
                _pyarrow()
            data = LabelDataset.from_queue(FeedbackQueue(a.db, create=False), a.run)
            data.save(a.path)
            print(f"{len(data)} labels of run {a.run!r} -> {a.path}")
        elif a.command == "import":
            data = LabelDataset.load(a.path)
            name = a.run or str(data.meta.get("run") or "")
            if not name:
                raise DatasetError(f"{a.path} does not name its run: pass --run NAME")
            data.to_queue(FeedbackQueue(a.db), name)
            print(f"{len(data)} labels from {a.path} -> run {name!r}")
        else:
            data = LabelDataset.load(a.path)
            model = fit(data, RewardNetConfig(ensemble_size=a.ensemble_size, form=a.form), seed=a.seed)
            model.save(a.model)
            print(f"reward model fit on {len(data)} labels -> {a.model}")
    except (DatasetError, InvalidScoreError, QueueFileError, RunExistsError, FileNotFoundError) as e:
        print(f"python -m rp_callback.dataset {a.command}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
