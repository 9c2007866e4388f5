"""How well the online reward model tracked the truth in the Hopper runs, from their SB3 logs.

    python -m experiments.hopper_rp_accuracy runs/hopper runs/hopper_s1 ...   # folders holding <run>/progress.csv
    python -m experiments.hopper_rp_accuracy --out results/hopper/rp_accuracy.json runs/hopper*

Each sync after a fit logs ``feedback/rp_truth_corr``: the correlation between the freshly fitted model's
per-step reward and the per-step truth on the windows the agent had just produced (before any of them was
labelled). Per RP run this prints that correlation early, at the middle and at the end of the run, with the
labels used at those points and the held-out loss of the last fit.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import numpy as np

from experiments.outputs import per_condition, write_json


def read_run(progress: Path) -> dict[str, Any] | None:
    """The correlation series of one run's progress.csv, or None when the run logged none."""
    rows = list(csv.DictReader(progress.open()))
    points = [
        (
            float(r["time/total_timesteps"]),
            float(r["feedback/rp_truth_corr"]),
            float(r.get("feedback/labels_used") or "nan"),
            float(r.get("feedback/rp_val_loss") or "nan"),
        )
        for r in rows
        if r.get("feedback/rp_truth_corr") not in (None, "")
        and r.get("time/total_timesteps") not in (None, "")
    ]
    if not points:
        return None
    steps, corr, labels, val = (np.array(x) for x in zip(*points, strict=True))

    def at(frac: float) -> dict[str, float]:
        i = int(np.argmin(np.abs(steps - frac * steps.max())))
        return {"step": float(steps[i]), "corr": float(corr[i]), "labels": float(labels[i])}

    finite_val = val[np.isfinite(val)]
    return {
        "run": progress.parent.name,
        "condition": progress.parent.name.rsplit("-s", 1)[0],
        "points": len(points),
        "early": at(0.1),
        "middle": at(0.5),
        "end": at(1.0),
        "corr_mean_second_half": float(corr[steps >= steps.max() / 2].mean()),
        "last_val_loss": float(finite_val[-1]) if len(finite_val) else float("nan"),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dirs", nargs="+", help="folders whose sub-folders hold a run's progress.csv")
    p.add_argument("--out", default="", help="also write the result as JSON here")
    a = p.parse_args(argv)
    runs = []
    for d in a.dirs:
        for progress in sorted(Path(d).glob("*/progress.csv")):
            r = read_run(progress)
            if r is not None:
                runs.append(dict(r, folder=str(progress.parent)))
    if not runs:
        raise SystemExit(f"no run with feedback/rp_truth_corr under {', '.join(a.dirs)}")
    figures = per_condition(
        runs,
        lambda rs: {
            "runs": len(rs),
            "corr_early": float(np.mean([r["early"]["corr"] for r in rs])),
            "corr_end": float(np.mean([r["end"]["corr"] for r in rs])),
            "corr_mean_second_half": float(np.mean([r["corr_mean_second_half"] for r in rs])),
        },
    )
    summary = dict(sorted(figures.items()))
    print("| run | corr at 10% (labels) | at 50% | at 100% | mean over the second half |")
    print("|---|---|---|---|---|")
    for r in runs:
        e, m, z = r["early"], r["middle"], r["end"]
        print(
            f"| {r['run']} | {e['corr']:.2f} ({e['labels']:.0f}) | {m['corr']:.2f} ({m['labels']:.0f}) | "
            f"{z['corr']:.2f} ({z['labels']:.0f}) | {r['corr_mean_second_half']:.2f} |"
        )
    result = {"summary": summary, "runs": runs}
    if a.out:
        write_json(Path(a.out), result)
    return result


if __name__ == "__main__":
    main()
