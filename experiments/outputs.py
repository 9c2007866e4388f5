"""What a study writes to disk: JSON, CSV tables, learning curves, and per-condition summaries of its runs.

A run is a dict with at least ``condition`` and, for curves, ``curve``: the rows of its evaluations, each a
dict of figures at one step (``transitions`` or ``step``).
"""

from __future__ import annotations

import csv
import json
import platform
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

Run = dict[str, Any]


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as indented JSON at ``path`` (its folder is made if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2))


def machine() -> dict[str, str]:
    """What a run's numbers depend on beyond its seed: the CPU, the library versions and the commit.

    A seed gives the same run on one machine; another CPU (its vector units pick other kernels) or torch build
    rounds a few sums differently, and after some thousand updates that is another sample of the seed's
    distribution, not the same run. A study's results say where they were made.
    """
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).resolve().parent,  # the checkout this module runs from, whatever the cwd
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {
        "cpu": cpu,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "commit": commit or "unknown",
    }


def write_csv(
    path: Path,
    rows: Sequence[dict[str, Any]],
    columns: Sequence[str] | None = None,
    fmt: Callable[[Any], str] = str,
    line_end: str = "\n",
) -> None:
    """One line per row under a header; nothing is written for no rows and no ``columns``.

    Args:
        columns: the columns, in order (default: the first row's keys); a row without one leaves it empty.
        fmt: how a value is written (``str``: Python's shortest round-trip form of a float).
        line_end: the line terminator.
    """
    if not rows and columns is None:
        return
    keys = list(rows[0]) if columns is None else list(columns)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator=line_end)
        w.writerow(keys)
        w.writerows([fmt(r[k]) if k in r else "" for k in keys] for r in rows)


def per_condition(
    runs: Sequence[Run], figures: Callable[[list[Run]], dict[str, float]]
) -> dict[str, dict[str, float]]:
    """``figures`` of each condition's runs, conditions in the order they first appear."""
    by: dict[str, list[Run]] = {}
    for r in runs:
        by.setdefault(r["condition"], []).append(r)
    return {name: figures(rs) for name, rs in by.items()}


def nanmean(xs: Sequence[float]) -> float:
    """The mean of the finite values, NaN when there are none (a figure some runs did not log)."""
    a = np.asarray(xs, dtype=float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else float("nan")


def plot_curves(
    path: Path,
    runs: Sequence[Run],
    title: str,
    y: str,
    x: str = "transitions",
    band: Literal["range", "std"] = "range",
    xlabel: str = "environment transitions",
    ylabel: str | None = None,
) -> None:
    """Each condition's mean curve of ``y`` vs ``x`` over its seeds, with a band: min-max or mean +- std.

    ``x`` is averaged over the seeds too (seeds differ in labels used). A condition whose curves all end
    without ``x`` (a baseline with no labels, on a plot vs labels) is left out. Curves are cut to the
    shortest seed's.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name in dict.fromkeys(r["condition"] for r in runs):
        curves = [r["curve"] for r in runs if r["condition"] == name and r["curve"]]
        if not any(c[-1].get(x) for c in curves):
            continue
        n = min(len(c) for c in curves)
        xs = np.array([[c[i].get(x, 0.0) for i in range(n)] for c in curves]).mean(0)
        ys = np.array([[c[i][y] for i in range(n)] for c in curves])
        mean = ys.mean(0)
        low, high = (ys.min(0), ys.max(0)) if band == "range" else (mean - ys.std(0), mean + ys.std(0))
        ax.plot(xs, mean, label=f"{name} ({len(curves)} seeds)")
        ax.fill_between(xs, low, high, alpha=0.15)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel or y)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
