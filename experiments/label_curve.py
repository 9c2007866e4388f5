"""Success against the number of labels, one line per configuration, from studies already run.

    python -m experiments.label_curve --out results/label_curve_plot --series \\
        "default=results/label_curve:discrete-early-b25,results/label_curve:discrete-early-b50,..." \\
        "examples=results/label_curve:discrete-early-b25-examples-sides,..."

Each series is ``NAME=DIR:CONDITION,DIR:CONDITION,...``: the rows of ``CONDITION`` in ``DIR/results.json`` (a
study's output), one point per condition at its label budget (the runs' ``labels_used``), plotted as the
seeds' mean success with their range. Writes ``curve.json``, ``curve.csv``, ``table.md`` and ``curve.png``
under ``--out``; runs nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from experiments.cli import parse_args
from experiments.outputs import write_csv, write_json


@dataclass
class CurveArgs:
    series: tuple[str, ...] = ()  # NAME=DIR:CONDITION,DIR:CONDITION,... one per line of the figure
    out: str = "results/label_curve_plot"


def points(spec: str) -> tuple[str, list[dict[str, Any]]]:
    """The series ``spec`` names: its name and one point per condition (labels, success mean/min/max, seeds)."""
    name, sep, sources = spec.partition("=")
    if not sep or not sources:
        raise ValueError(f"a series is NAME=DIR:CONDITION,...; got {spec!r}")
    found = []
    for source in sources.split(","):
        folder, sep, condition = source.rpartition(":")
        path = Path(folder) / "results.json"
        if not sep or not path.is_file():
            raise ValueError(f"{source!r}: expected DIR:CONDITION with DIR/results.json a study's output")
        runs = [r for r in json.loads(path.read_text())["runs"] if r["condition"] == condition]
        if not runs:
            raise ValueError(f"{path} has no runs of condition {condition!r}")
        success = np.array([r["success"] for r in runs], dtype=float)
        found.append(
            {
                "series": name,
                "labels": int(round(float(np.mean([r["labels_used"] for r in runs])))),
                "success_mean": round(float(success.mean()), 3),
                "success_min": float(success.min()),
                "success_max": float(success.max()),
                "solved_seeds": int((success >= 0.9).sum()),
                "seeds": len(runs),
                "source": source,
            }
        )
    return name, sorted(found, key=lambda p: p["labels"])


def table(rows: list[dict[str, Any]]) -> str:
    """The points as a markdown table: a row per series, a column per label count."""
    counts = sorted({p["labels"] for p in rows})
    series = list(dict.fromkeys(p["series"] for p in rows))
    lines = [
        "| series | " + " | ".join(f"{n} labels" for n in counts) + " |",
        "|---|" + "---|" * len(counts),
    ]
    for s in series:
        by = {p["labels"]: p for p in rows if p["series"] == s}
        cells = [
            f"{by[n]['success_mean']:.2f} ({by[n]['solved_seeds']}/{by[n]['seeds']})" if n in by else "-"
            for n in counts
        ]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    series = list(dict.fromkeys(p["series"] for p in rows))
    for i, s in enumerate(series):
        pts = [p for p in rows if p["series"] == s]
        shift = 1 + 0.03 * (i - (len(series) - 1) / 2)  # side by side, so the ranges do not hide each other
        x = [p["labels"] * shift for p in pts]
        y = np.array([p["success_mean"] for p in pts])
        lo, hi = np.array([p["success_min"] for p in pts]), np.array([p["success_max"] for p in pts])
        ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", capsize=3, label=s)
    ax.set_xscale("log", base=2)
    ax.set_xticks(sorted({p["labels"] for p in rows}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.axhline(0.9, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("labels")
    ax.set_ylabel("success (seeds' mean, bars: range)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(a: CurveArgs) -> list[dict[str, Any]]:
    if not a.series:
        raise ValueError("give at least one --series NAME=DIR:CONDITION,...")
    rows = [p for spec in a.series for p in points(spec)[1]]
    out = Path(a.out)
    write_json(out / "curve.json", {"series": list(a.series), "points": rows})
    write_csv(out / "curve.csv", rows)
    text = table(rows)
    (out / "table.md").write_text(text)
    plot(rows, out / "curve.png")
    print(text)
    return rows


if __name__ == "__main__":
    main(parse_args(CurveArgs, doc=__doc__))
