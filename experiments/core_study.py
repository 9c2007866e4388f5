"""The core-loop study: sparse and dense baselines vs sparse + learned reward, several seeds.

    python -m experiments.core_study                       # 3 seeds x 6 conditions, 300K transitions each
    python -m experiments.core_study --quick               # a smoke run (seconds), for the tests
    python -m experiments.core_study --layouts 0,100,101   # each condition on each four-rooms layout
    python -m experiments.core_study --db "$FEEDBACK_DB"   # every run's labels in one queue (file or URL)

A condition runs on every layout of ``--layouts`` (0, the report's map, by default), unless it sets ``layout``
itself; its runs on layout n > 0 are reported as ``<condition>/layout-<n>``, and a condition run on several
generated layouts also gets ``<condition>/layouts-<a>,<b>,..``: all their runs together, the mean over layouts.

With ``--db`` (every study built on this one has it) each run's queue is that one database, the run under its
run directory's name (``<condition>-s<seed>``); a study refuses to start while the queue already holds a run
it would start fresh. Without it, each run keeps its own ``<run dir>/feedback.sqlite``.

Writes ``<out>/results.json`` (every run and the per-condition aggregate), ``<out>/results.csv`` and
``<out>/curves.png`` (success vs transitions, mean and range over seeds).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from experiments.cli import parse_args
from experiments.envs import ObsKind
from experiments.four_rooms import Args, main
from experiments.outputs import machine, nanmean, per_condition, plot_curves, write_csv, write_json
from rp_callback.db import describe, is_url

# condition name -> overrides of four_rooms.Args. Feedback conditions pin optimism to the value they were
# measured with (the sweeps behind the default ran before the default became 0.5).
FEEDBACK: dict[str, Any] = {"reward": "feedback", "scorer": "discrete", "budget": 100, "optimism": 0.0}
# The product's defaults (optimism 0.5) with the discrete scorer: the base of the later studies.
FEEDBACK_NOW: dict[str, Any] = {"reward": "feedback", "scorer": "discrete", "budget": 200}
CONDITIONS: dict[str, dict[str, Any]] = {
    "sparse": {"reward": "sparse"},
    "dense-progress": {"reward": "dense", "truth": "progress"},
    "dense-dijkstra": {"reward": "dense", "truth": "dijkstra"},
    "feedback-potential-b100": FEEDBACK,
    "feedback-potential-b50": {**FEEDBACK, "budget": 50},
    "feedback-potential-b200": {**FEEDBACK, "budget": 200},
    "feedback-free-b100": {**FEEDBACK, "form": "free"},
    "feedback-potential-b100-random": {**FEEDBACK, "uniform_fraction": 1.0},
    "feedback-potential-b100-opt05": {**FEEDBACK, "optimism": 0.5},
    "feedback-potential-b200-opt05": {**FEEDBACK, "budget": 200, "optimism": 0.5},
    # The same with a coarser early stop for every fit: what cheaper fits cost in learning (docs/performance.md).
    "feedback-potential-b200-opt05-coarsefit": {
        **FEEDBACK,
        "budget": 200,
        "optimism": 0.5,
        "patience": 5,
        "min_rel_improvement": 0.01,
    },
    "feedback-potential-b200-opt1": {**FEEDBACK, "budget": 200, "optimism": 1.0},
    "feedback-potential-b200-opt05-discount": {
        **FEEDBACK,
        "budget": 200,
        "optimism": 0.5,
        "potential_discount": True,
    },
    # a quarter of each gate's picks (at least one) for windows that reach the goal (terminal_fraction)
    "feedback-potential-b200-opt05-terminal": {
        **FEEDBACK,
        "budget": 200,
        "optimism": 0.5,
        "terminal_fraction": 0.25,
    },
    "feedback-potential-b100-opt05-terminal": {**FEEDBACK, "optimism": 0.5, "terminal_fraction": 0.25},
    # the first three windows that reach the goal asked whatever their variance (terminal_first)
    "feedback-potential-b200-opt05-first3": {**FEEDBACK, "budget": 200, "optimism": 0.5, "terminal_first": 3},
    "feedback-potential-b100-opt05-first3": {**FEEDBACK, "optimism": 0.5, "terminal_first": 3},
    # the reward model reads the map's graph-Laplacian eigenvectors beside the position (obs="graph"; the agent
    # reads the position only): an oracle of a representation in which a wall separates the cells beside it
    "feedback-potential-b200-opt05-graph": {**FEEDBACK, "budget": 200, "optimism": 0.5, "obs": "graph"},
    "feedback-potential-b100-opt05-graph": {**FEEDBACK, "optimism": 0.5, "obs": "graph"},
    # reaching the goal paid as if the goal's Phi were the highest on the labelled states (success_top)
    "feedback-potential-b200-opt05-top": {**FEEDBACK, "budget": 200, "optimism": 0.5, "success_top": True},
    "feedback-potential-b100-opt05-top": {**FEEDBACK, "optimism": 0.5, "success_top": True},
    "feedback-potential-b100-opt1": {**FEEDBACK, "optimism": 1.0},
    "feedback-potential-b100-opt3": {**FEEDBACK, "optimism": 3.0},
    "feedback-potential-b100-noprior": {**FEEDBACK, "prior_scale": 0.0},
    "feedback-potential-b100-smoothprior": {**FEEDBACK, "prior_gain": 1.0},
    "feedback-continuous-b100": {**FEEDBACK, "scorer": "continuous"},
    "feedback-potential-b100-range6": {**FEEDBACK, "score_range": 6.0},
    "feedback-potential-b100-ent03": {**FEEDBACK, "ent_coef": 0.03},
    "feedback-potential-b100-w20": {**FEEDBACK, "window_len": 20},
    "feedback-potential-b100-scale003": {**FEEDBACK, "reward_scale": 0.03},
    "feedback-potential-b100-g999": {**FEEDBACK, "gamma": 0.999},
}


# What ``python -m experiments.core_study`` runs; the other conditions are the sweeps behind the defaults.
DEFAULT = [
    "sparse",
    "dense-progress",
    "dense-dijkstra",
    "feedback-potential-b100",
    "feedback-potential-b200",
    "feedback-potential-b100-random",
    "feedback-free-b100",
]


# results.csv: one line per run.
CSV_COLUMNS = (
    "condition", "layout", "seed", "success", "deterministic_success", "labels_used", "windows_queued",
    "final_distance", "transitions", "seconds", "rp_val_loss", "rp_truth_corr", "rp_map_corr",
    "rp_peak_distance", "rp_local_maxima", "goal_labels",
)  # fmt: skip


@dataclass
class StudyArgs:
    conditions: str = ",".join(DEFAULT)  # comma-separated names from CONDITIONS
    seeds: int = 3
    first_seed: int = 0  # seeds first_seed .. first_seed + seeds - 1
    steps: int = 300_000
    workers: int = 2  # runs in parallel (one core each)
    eval_every: int = 20_000
    out: str = "results/core"  # committed figures and numbers
    runs: str = "runs/core"  # per-run directories (not committed)
    quick: bool = False  # a tiny smoke run
    layouts: str = "0"  # comma-separated four-rooms layouts (0: the report's; 0-9 tune, 100-104 are held out)
    reuse: bool = (
        False  # take a run whose runs/<name>/summary.json has the same settings instead of rerunning it
    )
    # the label queue of every run: a file or a database URL (postgresql+psycopg://...), each run under its
    # run directory's name; "": each run's own <run dir>/feedback.sqlite
    db: str = ""


Job = tuple[str, int, dict[str, Any], bool]  # condition, seed, overrides of four_rooms.Args, reuse


def _job_args(job: Job) -> Args:
    """The run's arguments: its condition's overrides, its seed, and its run directory (its name in the queue)."""
    name, seed, overrides, _ = job
    layout = int(overrides.get("layout", 0))
    # A string setting may name its seed's file, e.g. an offline study's "runs/rp-s{seed}.pt".
    overrides = {k: v.format(seed=seed) if isinstance(v, str) else v for k, v in overrides.items()}
    run_dir = f"{name}-layout{layout}-s{seed}" if layout else f"{name}-s{seed}"
    return Args(**overrides, seed=seed, progress_bar=False, fresh=True, name=run_dir)


def _finished(args: Args) -> dict[str, Any] | None:
    """The summary of the same run finished earlier (a study resumed with ``--reuse``), or None."""
    done = Path(args.runs) / args.name / "summary.json"
    if not done.is_file():
        return None
    summary: dict[str, Any] = json.loads(done.read_text())
    # A setting added since the run was made is at its default there (a new option starts off, so its default
    # is what older runs did): a run from before layouts existed was on layout 0.
    defaults = {f.name: f.default for f in dataclasses.fields(Args) if f.default is not dataclasses.MISSING}
    mine = {**dataclasses.asdict(args), "db": describe(args.db)}  # as four_rooms writes it
    # A setting taken out since is ignored where the run had it off (what the code does now without it); a run
    # made with it on did something the code no longer does, and is made again.
    recorded = {k: v for k, v in summary["args"].items() if k in mine or v not in (None, False, 0, 0.0, "")}
    same = json.loads(json.dumps({**defaults, **recorded})) == json.loads(json.dumps(mine))
    return summary if same else None


def refuse_runs_the_queue_holds(db: str, names: list[str]) -> None:
    """Stops a study before it trains when the shared queue ``db`` already holds a run it would start fresh.

    A fresh run never continues another run's labels and budget, so the callback would refuse it anyway; this
    says so for all of them at once, before hours of training, instead of at each run's first step.
    """
    from rp_callback.queue import FeedbackQueue

    queue = FeedbackQueue(db)
    held = sorted({r.name for r in queue.runs()} & set(names))
    if held:
        raise SystemExit(
            f"{queue.where} already holds run(s) {held}, which this study would start fresh (a fresh run never "
            "continues another's labels and budget; another study's run of a condition of the same name has the "
            "same name): pass another --db"
        )


def _one(job: Job) -> dict[str, Any]:
    name, seed, _, reuse = job
    args = _job_args(job)
    earlier = _finished(args) if reuse else None
    summary = earlier if earlier is not None else main(args)
    rp = Path(args.runs) / args.name / "rp.pt"
    if "rp_peak_distance" not in summary and args.form == "potential" and rp.is_file():
        summary = {**summary, **_map_figures(rp, args.layout, args.obs)}
    if args.reward == "feedback" and "goal_labels" not in summary:
        summary = {**summary, "goal_labels": goal_labels(args)}
    return {
        "condition": f"{name}/layout-{args.layout}" if args.layout else name,
        "layout": args.layout,
        "seed": seed,
        **{k: v for k, v in summary.items() if k != "args"},
    }


def _map_figures(rp: Path, layout: int, obs: ObsKind = "vector") -> dict[str, float]:
    """The final potential over the whole map: its correlation with the true one (``reward_maps.map_corr``)
    and how far from the goal it peaks (``reward_maps.peak_distance``)."""
    from experiments.envs import FourRoomsEnv
    from experiments.reward_maps import local_maxima, map_corr, peak_distance
    from rp_callback import RewardModel

    model, env = RewardModel.load(rp), FourRoomsEnv(layout=layout, obs=obs)
    return {
        "rp_map_corr": map_corr(model, env),
        "rp_peak_distance": float(peak_distance(model, env)),
        "rp_local_maxima": float(len(local_maxima(model, env))),
    }


def goal_labels(args: Args) -> float:
    """How many of the run's labelled windows end at the goal (where the episode terminates): the labels that
    fix the goal's own Phi. NaN where the run's queue is gone or its observations are pixels."""
    from rp_callback.queue import FeedbackQueue

    db = args.db or str(Path(args.runs) / args.name / "feedback.sqlite")
    if args.obs == "pixels" or (not is_url(db) and not Path(db).is_file()):
        return float("nan")
    queue = FeedbackQueue(db, create=False)
    run = queue.run(args.name)
    if run is None:
        return float("nan")
    # a vector observation is (row, col, goal row, goal col) / size: at the goal its halves are equal
    ends = [w.next_obs[w.mask][-1] for _, w in queue.labelled(run.id)]
    return float(sum(bool(np.allclose(x[:2], x[2:4])) for x in ends))


def run(
    a: StudyArgs,
    conditions: dict[str, dict[str, Any]] | None = None,
    title: str = "Four rooms, PPO: success vs transitions",
) -> dict[str, Any]:
    """Runs every condition x seed and writes the outputs; returns the results dict.

    ``conditions`` (name -> overrides of ``four_rooms.Args``) defaults to this module's ``CONDITIONS``; the
    other studies pass their own.
    """
    table = CONDITIONS if conditions is None else conditions
    if a.quick:
        a = dataclasses.replace(a, seeds=1, steps=2048, eval_every=1024, workers=1)
    names = [c.strip() for c in a.conditions.split(",") if c.strip()]
    unknown = [n for n in names if n not in table]
    if unknown:
        raise SystemExit(f"unknown condition(s) {unknown}; choose from {list(table)}")
    common: dict[str, Any] = {"steps": a.steps, "eval_every": a.eval_every, "runs": a.runs}
    if a.db:
        common["db"] = a.db
    if a.quick:
        common.update(n_steps=128, n_epochs=1, eval_episodes=4)
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    layouts = [int(n) for n in a.layouts.split(",") if n.strip()]
    jobs = [
        (n, s, {**common, "layout": lay, **table[n]}, a.reuse)
        for n in names
        for lay in ([table[n]["layout"]] if "layout" in table[n] else layouts)
        for s in seeds
    ]
    if a.db:
        fresh = [_job_args(j) for j in jobs]
        refuse_runs_the_queue_holds(a.db, [r.name for r in fresh if not (a.reuse and _finished(r))])
    if a.workers > 1:
        with mp.get_context("spawn").Pool(a.workers) as pool:
            rows = pool.map(_one, jobs, chunksize=1)
    else:
        rows = [_one(j) for j in jobs]
    results: dict[str, Any] = {
        "settings": {**dataclasses.asdict(a), "db": describe(a.db)},  # a URL's password is never written
        "machine": machine(),  # a seed's run is the same run on this CPU and these versions only
        "ppo": _ppo_settings(common),
        "runs": rows,
        "aggregate": aggregate(rows + _pooled_over_layouts(rows)),
    }
    out = Path(a.out)
    write_json(out / "results.json", results)
    write_csv(out / "results.csv", rows, CSV_COLUMNS)
    plot_curves(out / "curves.png", rows, title, y="success")
    if any(r["labels_used"] for r in rows):
        plot_curves(
            out / "curves_vs_labels.png",
            rows,
            "Success vs labels used",
            y="success",
            x="labels",
            xlabel="labels used (mean over seeds)",
        )
    (out / "table.md").write_text(format_table(results["aggregate"]) + "\n")
    print(format_table(results["aggregate"]))
    return results


def study_main(
    conditions: dict[str, dict[str, Any]],
    out: str,
    title: str,
    doc: str,
    argv: list[str] | None = None,
) -> dict[str, Any]:
    """The command line of a study over its own condition table: all of them, results under ``out``."""
    name = Path(out).name
    defaults = {"conditions": ",".join(conditions), "out": out, "runs": f"runs/{name}"}
    return run(parse_args(StudyArgs, argv, defaults=defaults, doc=doc), conditions, title)


def _pooled_over_layouts(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each condition's runs on its generated layouts, as one condition, where there are two or more layouts."""
    out = []

    def base(r: dict[str, Any]) -> str:
        return str(r["condition"]).removesuffix(f"/layout-{r['layout']}")

    for name in dict.fromkeys(base(r) for r in rows):
        runs = [r for r in rows if r["layout"] and base(r) == name]
        layouts = sorted({r["layout"] for r in runs})
        if len(layouts) > 1:
            out += [{**r, "condition": f"{name}/layouts-{','.join(map(str, layouts))}"} for r in runs]
    return out


def _ppo_settings(common: dict[str, Any]) -> dict[str, Any]:
    base = Args(**{k: v for k, v in common.items() if k in Args.__dataclass_fields__})
    keys = ("n_envs", "n_steps", "batch_size", "n_epochs", "ent_coef", "learning_rate", "gamma", "steps")
    return {k: getattr(base, k) for k in keys}


def aggregate(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per condition: mean/min/max success, solved seeds (success >= 0.9), mean labels and final distance."""

    def figures(rs: list[dict[str, Any]]) -> dict[str, float]:
        succ = np.array([r["success"] for r in rs])
        return {
            "seeds": len(rs),
            "success_mean": float(succ.mean()),
            "success_min": float(succ.min()),
            "success_max": float(succ.max()),
            "solved_seeds": int((succ >= 0.9).sum()),
            "labels_mean": float(np.mean([r["labels_used"] for r in rs])),
            "final_distance_mean": float(np.mean([r["final_distance"] for r in rs])),
            "transitions": float(np.mean([r["transitions"] for r in rs])),
            "rp_val_loss_mean": nanmean([r.get("rp_val_loss", np.nan) for r in rs]),
            "rp_truth_corr_mean": nanmean([r.get("rp_truth_corr", np.nan) for r in rs]),
            "rp_map_corr_mean": nanmean([r.get("rp_map_corr", np.nan) for r in rs]),
            "rp_peak_distance_mean": nanmean([r.get("rp_peak_distance", np.nan) for r in rs]),
            "rp_local_maxima_mean": nanmean([r.get("rp_local_maxima", np.nan) for r in rs]),
            "goal_labels_mean": nanmean([r.get("goal_labels", np.nan) for r in rs]),
        }

    return per_condition(rows, figures)


def format_table(agg: dict[str, dict[str, float]]) -> str:
    """A markdown table of the aggregate; the whole-map columns where a potential-form run measured them (the
    correlation with the true potential, how far from the goal Phi peaks, and at how many cells other than
    the goal it is a local maximum, ``reward_maps.local_maxima``: the true potential has none)."""
    mapped = any(np.isfinite(g.get("rp_map_corr_mean", np.nan)) for g in agg.values())
    goal = any(np.isfinite(g.get("goal_labels_mean", np.nan)) for g in agg.values())
    maxima = any(np.isfinite(g.get("rp_local_maxima_mean", np.nan)) for g in agg.values())
    lines = [
        "| condition | seeds | success mean (min-max) | solved seeds | labels | final distance | RP val loss "
        "| RP-truth corr |"
        + (" RP-map corr | Phi peak's distance |" if mapped else "")
        + (" Phi's local maxima |" if maxima else "")
        + (" labels at the goal |" if goal else ""),
        "|---|---|---|---|---|---|---|---|"
        + ("---|---|" if mapped else "")
        + ("---|" if maxima else "")
        + ("---|" if goal else ""),
    ]
    for name, g in agg.items():
        lines.append(
            f"| {name} | {g['seeds']:.0f} | {g['success_mean']:.2f} ({g['success_min']:.2f}-{g['success_max']:.2f}) | "
            f"{g['solved_seeds']:.0f}/{g['seeds']:.0f} | {g['labels_mean']:.0f} | {g['final_distance_mean']:.1f} | "
            f"{_fmt(g.get('rp_val_loss_mean'), '.4f')} | {_fmt(g.get('rp_truth_corr_mean'), '.2f')} |"
            + (
                f" {_fmt(g.get('rp_map_corr_mean'), '.2f')} | {_fmt(g.get('rp_peak_distance_mean'), '.1f')} |"
                if mapped
                else ""
            )
            + (f" {_fmt(g.get('rp_local_maxima_mean'), '.1f')} |" if maxima else "")
            + (f" {_fmt(g.get('goal_labels_mean'), '.1f')} |" if goal else "")
        )
    return "\n".join(lines)


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


if __name__ == "__main__":
    run(parse_args(StudyArgs, doc=__doc__))
