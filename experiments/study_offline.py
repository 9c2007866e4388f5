"""Offline training (the report's fig. 16): windows collected by an agent trained on the dense reward are
scored once, an RP is fit on them, and a fresh PPO agent trains on sparse reward + that frozen RP.

    python -m experiments.study_offline           # 50/100/200/300 windows x 3 seeds (~15 min)
    python -m experiments.study_offline --quick   # a smoke run
    python -m experiments.study_offline --traps   # afterwards: where each saved RP's potential has a local max
    python -m experiments.study_offline --db runs/offline/labels.sqlite   # also keep the scored windows

Per seed: PPO trains on dense `progress` shaping for ``collect_steps`` transitions while a collector keeps a
uniform sample (reservoir) of ``pool`` of the 10-step windows it produced, early exploration and later
competent behaviour alike, as the report's data-collection run did. The first n windows of one shuffled
order (so the sets are nested) are scored by the discrete simulated scorer, the potential-form RP is fit on
them, and PPO trains for ``steps`` transitions on sparse reward + the frozen RP (no labels asked).

``optimism`` is 0 by default: the ensemble's disagreement cannot shrink offline, so paying for it would keep
drawing the agent to states nobody will ever score; ``--optimism 0.5`` measures that choice.

Writes ``results/offline/``: ``results.json`` (the agent runs, ``collection``: each RP's correlation with the
true potential), ``results.csv``, ``curves.png``, ``table.md``; RPs and runs under ``runs/offline/``.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from experiments import four_rooms
from experiments.cli import parse_args
from experiments.core_study import StudyArgs, refuse_runs_the_queue_holds, run
from experiments.envs import FourRoomsEnv
from experiments.outputs import write_json
from experiments.reward_maps import potential_map
from labeller.scorer import SimulatedScorer
from rp_callback import RewardModel, RewardNetConfig, Window
from rp_callback.db import describe
from rp_callback.queue import FeedbackQueue
from rp_callback.reward_net import space_to_dict
from rp_callback.trainer import LabelSet, fit_reward_model
from rp_callback.window import WindowBuffer


@dataclass
class OfflineArgs:
    counts: str = "50,100,200,300"  # comma-separated numbers of scored windows
    seeds: int = 3
    steps: int = 300_000  # the sparse + frozen-RP agent's transitions
    collect_steps: int = 300_000  # the dense agent's training run that the windows come from
    pool: int = 5000  # windows kept from the dense run
    optimism: float = 0.0
    layout: int = 0  # the four-rooms map of every run and fit (0: the report's)
    workers: int = 2
    eval_every: int = 20_000
    out: str = "results/offline"
    runs: str = "runs/offline"
    quick: bool = False
    # a label queue (a file or a database URL): each seed's scored windows go into it as a finished run
    # dense-s<seed> of labelled windows (its first n are the n an RP was fit on), for the page and
    # ``python -m rp_callback.dataset export``; "": they are kept nowhere
    db: str = ""
    traps: bool = (
        False  # instead: list the local maxima of the saved RPs' potentials (results/offline/traps.json)
    )


class WindowCollector(BaseCallback):
    """Keeps a uniform sample of ``size`` of the training run's windows (reservoir sampling)."""

    def __init__(self, size: int, window_len: int, seed: int) -> None:
        super().__init__()
        self.size, self.window_len = size, window_len
        self.rng = np.random.default_rng(seed)
        self.windows: list[Window] = []
        self.seen = 0

    def _init_callback(self) -> None:
        self.buffer = WindowBuffer(self.training_env.num_envs, self.window_len, min_len=2)

    def _on_step(self) -> bool:
        loc = self.locals
        obs = self.model._last_obs  # the pre-step observation (SB3 replaces it after this hook)
        for w in self.buffer.add(
            obs, loc["actions"], loc["new_obs"], loc["dones"], loc["infos"], "dense_reward"
        ):
            self.seen += 1
            if len(self.windows) < self.size:
                self.windows.append(w)
            elif (j := int(self.rng.integers(self.seen))) < self.size:
                self.windows[j] = w
        return True


def collect_and_fit(
    a: OfflineArgs, seed: int, counts: list[int], common: dict[str, Any]
) -> list[dict[str, Any]]:
    """Trains the dense agent for one seed, fits one RP per count; returns each RP's figures."""
    collector = WindowCollector(a.pool, 10, seed)
    dense = four_rooms.Args(
        reward="dense",
        seed=seed,
        steps=a.collect_steps,
        name=f"dense-s{seed}",
        fresh=True,
        progress_bar=False,
        **{k: v for k, v in common.items() if k != "steps"},
    )
    summary = four_rooms.main(dense, extra_callbacks=[collector])
    order = np.random.default_rng(seed).permutation(len(collector.windows))
    scorer = SimulatedScorer("discrete", -10, 10)
    first = [collector.windows[i] for i in order[: max(counts)]]  # each count's windows are its first n
    scored: list[tuple[Window, float]] = [(w, scorer.score(w)) for w in first]  # type: ignore[misc]
    if a.db:
        record_labels(a.db, dense.name, scored, scorer.name, a.layout)
    env = FourRoomsEnv(layout=a.layout)
    free = ~env.walls
    rows = []
    for n in counts:
        labels = LabelSet()
        for window, score in scored[:n]:
            labels.add(window, score)
        torch.manual_seed(seed)
        model = RewardModel(env.observation_space, env.action_space, RewardNetConfig(), seed=seed)
        fit = fit_reward_model(model, *labels.batch(), np.random.default_rng(seed))
        path = Path(a.runs) / f"rp-n{n}-s{seed}.pt"
        model.save(path)
        phi = potential_map(model, env)
        rows.append(
            {
                "seed": seed,
                "windows": n,
                "dense_agent_success": summary["success"],
                "windows_seen": collector.seen,
                "val_loss": float(fit["val_loss"]),
                "potential_corr": float(np.corrcoef(phi[free], -env.dist[free].astype(float))[0, 1]),
            }
        )
    return rows


def record_labels(db: str, name: str, scored: list[tuple[Window, float]], labeller: str, layout: int) -> int:
    """Puts scored windows into the queue ``db`` as a new finished run ``name`` of labelled windows, recorded
    like a callback's run (window length, the env's spaces and spec), so it exports as a dataset that ``fit``
    reads; returns the run's id. Raises RunExistsError if the queue holds ``name``."""
    env = FourRoomsEnv(layout=layout)
    config = {
        "window_len": 10,
        "observation_space": space_to_dict(env.observation_space),
        "action_space": space_to_dict(env.action_space),
        "env_spec": {"id": "FourRooms-v0", "kwargs": {"truth": "progress", "layout": layout}},
    }
    queue = FeedbackQueue(db)
    run_id = queue.create_run(name, env_id="FourRooms-v0", label_budget=len(scored), config=config)
    ids = queue.enqueue(run_id, [w for w, _ in scored], [0.0] * len(scored), env_id="FourRooms-v0")
    queue.label_many([(i, score) for i, (_, score) in zip(ids, scored, strict=True)], labeller)
    queue.finish_run(run_id)  # nothing of it is left to score
    return run_id


def local_maxima(model: RewardModel, optimism: float = 0.0, layout: int = 0) -> list[dict[str, int]]:
    """Free cells whose paid potential (mean + optimism * std over members) beats all their neighbours'.

    Apart from the goal, each is a trap: an agent paid this potential gains by going there and staying.
    """
    env = FourRoomsEnv(layout=layout)
    free, obs = env.free_cells()
    with torch.no_grad():
        values = model._phi(model.feat.obs(torch.as_tensor(obs)), optimism).numpy()
    phi = np.full(env.walls.shape, -np.inf)
    phi[tuple(free.T)] = values
    out = []
    for r, c in free:
        around = [phi[r + dr, c + dc] for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
        if all(v < phi[r, c] for v in around):  # walls are -inf
            out.append({"row": int(r), "col": int(c), "distance": int(env.dist[r, c])})
    return out


def traps(a: OfflineArgs, optimisms: tuple[float, ...] = (0.0, -0.5, -1.0, -2.0)) -> dict[str, Any]:
    """The local maxima of every saved RP, as paid with several optimism values (negative: pessimism)."""
    rows = []
    for path in sorted(Path(a.runs).glob("rp-n*-s*.pt")):
        model = RewardModel.load(path)
        for o in optimisms:
            rows.append({"rp": path.name, "optimism": o, "maxima": local_maxima(model, o, a.layout)})
    return {"runs": rows}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    a = parse_args(OfflineArgs, argv, doc=__doc__)
    if a.traps:
        result = traps(a)
        write_json(Path(a.out) / "traps.json", result)
        for r in result["runs"]:
            print(r["rp"], r["optimism"], [(m["row"], m["col"], m["distance"]) for m in r["maxima"]])
        return result
    if a.quick:
        a = dataclasses.replace(
            a, counts="20", seeds=1, steps=2048, collect_steps=2048, pool=100, eval_every=1024
        )
    counts = [int(c) for c in a.counts.split(",")]
    common: dict[str, Any] = {
        "runs": a.runs,
        "eval_every": a.eval_every,
        "steps": a.steps,
        "layout": a.layout,
    }
    if a.quick:
        common.update(n_steps=128, n_epochs=1, eval_episodes=4)
    Path(a.runs).mkdir(parents=True, exist_ok=True)
    if a.db:
        refuse_runs_the_queue_holds(a.db, [f"dense-s{s}" for s in range(a.seeds)])
    torch.set_num_threads(1)
    collection = [row for s in range(a.seeds) for row in collect_and_fit(a, s, counts, common)]
    conditions = {
        f"offline-n{n}": {**common, "reward_model": f"{a.runs}/rp-n{n}-s{{seed}}.pt", "optimism": a.optimism}
        for n in counts
    }
    study = StudyArgs(
        conditions=",".join(conditions),
        seeds=a.seeds,
        steps=a.steps,
        workers=a.workers,
        eval_every=a.eval_every,
        out=a.out,
        runs=a.runs,
        quick=False,
    )
    results = run(study, conditions, "Offline: sparse + frozen RP from n scored windows of a dense agent")
    results["collection"] = collection
    # a URL's password is never written
    results["offline_settings"] = {**dataclasses.asdict(a), "db": describe(a.db)}
    write_json(Path(a.out) / "results.json", results)
    for n in counts:
        rs = [r for r in collection if r["windows"] == n]
        print(f"{n} windows: RP potential corr {np.mean([r['potential_corr'] for r in rs]):.2f}")
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
