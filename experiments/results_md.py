"""Renders ``RESULTS.md`` from ``docs/RESULTS.template.md`` and the studies' output files.

    python -m experiments.results_md            # after the studies have written results/

The template's prose is written by people; every number in a table comes from an output file through one
of these markers, so a rerun of a study and of this script updates the page:

- ``<!-- table: results/<study>/table.md -->``: a study's table, as the study wrote it;
- ``<!-- accuracy: results/window_len/accuracy.md -->``: likewise, any markdown file under results/;
- ``<!-- offline: results/offline/results.json -->``: the offline RPs' fit figures per window count;
- ``<!-- hopper: results/hopper/results.json -->``: the Hopper summary table;
- ``<!-- rp_accuracy: results/hopper/rp_accuracy.json -->``: the online RPs' correlation with the truth;
- ``<!-- rp_policies: results/hopper_1m/rp_policies.json -->``: what each final RP pays each final policy;
- ``<!-- maps: results/reward_maps/summary.json -->``: the reward maps' correlations;
- ``<!-- headline: results/core_optimism/results.json -->``: the studies' two targets, met or not.

A marker whose file is missing renders as a visible "not run yet" line.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

# The checkout: this module is not installed (the wheel is the library only); it runs from the repo root.
ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "docs" / "RESULTS.template.md"
OUT = ROOT / "RESULTS.md"
MARKER = re.compile(r"<!-- (\w+): (\S+) -->")


def _offline(path: Path) -> str:
    rows = json.loads(path.read_text())["collection"]
    lines = [
        "| scored windows | RP potential corr with -BFS distance (mean, min-max) | RP held-out loss | "
        "dense agent's success (collector) |",
        "|---|---|---|---|",
    ]
    for n in sorted({r["windows"] for r in rows}):
        rs = [r for r in rows if r["windows"] == n]
        c = np.array([r["potential_corr"] for r in rs])
        lines.append(
            f"| {n} | {c.mean():.2f} ({c.min():.2f}-{c.max():.2f}) | "
            f"{np.mean([r['val_loss'] for r in rs]):.4f} | "
            f"{np.mean([r['dense_agent_success'] for r in rs]):.2f} |"
        )
    return "\n".join(lines)


def _hopper(path: Path) -> str:
    summary = json.loads(path.read_text())["summary"]
    lines = [
        "| condition | seeds | labels | final true return (mean ± std) | fraction of dense SAC's | distance (m) |",
        "|---|---|---|---|---|---|",
    ]
    for cond, g in summary.items():
        frac = g["fraction_of_dense"]
        lines.append(
            f"| {cond} | {g['seeds']} | {g['labels_mean']:.0f} | {g['final_dense_return_mean']:.0f} ± "
            f"{g['final_dense_return_std']:.0f} | {'-' if frac != frac else f'{frac:.2f}'} | "
            f"{g['final_distance_mean']:.2f} |"
        )
    return "\n".join(lines)


def _rp_accuracy(path: Path) -> str:
    runs = json.loads(path.read_text())["runs"]
    lines = [
        "| run | corr. at 10% of the run (labels) | at 50% | at the end | mean over the second half |",
        "|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (r["condition"], r["run"])):
        e, m, z = r["early"], r["middle"], r["end"]
        lines.append(
            f"| {r['run']} | {e['corr']:.2f} ({e['labels']:.0f}) | {m['corr']:.2f} ({m['labels']:.0f}) | "
            f"{z['corr']:.2f} ({z['labels']:.0f}) | {r['corr_mean_second_half']:.2f} |"
        )
    return "\n".join(lines)


def _rp_policies(path: Path) -> str:
    models = json.loads(path.read_text())["models"]
    lines = [
        "| reward model of | pays its own agent (true return) | pays dense SAC, mean of 3 | pays sparse-only, "
        "mean of 3 | rank corr. over all policies | per-step corr. |",
        "|---|---|---|---|---|---|",
    ]
    for name, m in models.items():
        pol = m["policies"]
        own = pol[name]
        dense = [v["rp_return"] for k, v in pol.items() if "/dense-" in k]
        sparse = [v["rp_return"] for k, v in pol.items() if "/sparse-" in k]
        lines.append(
            f"| {Path(name).name} | {own['rp_return']:.0f} ({own['true_return']:.0f}) | {np.mean(dense):.0f} | "
            f"{np.mean(sparse):.0f} | {m['rank_corr_policies']:.2f} | {m['corr_pooled']:.2f} |"
        )
    return "\n".join(lines)


def _maps(path: Path) -> str:
    runs = json.loads(path.read_text())["runs"]
    lines = ["| scored windows | Phi corr with -BFS distance (mean, min-max) | seeds |", "|---|---|---|"]
    for n in sorted({r["windows"] for r in runs}):
        c = np.array([r["corr_with_true_potential"] for r in runs if r["windows"] == n])
        lines.append(f"| {n} | {c.mean():.2f} ({c.min():.2f}-{c.max():.2f}) | {len(c)} |")
    return "\n".join(lines)


def _headline(root: Path) -> str:
    """The two targets of the studies, checked against the output files."""
    online = json.loads((root / "results/core_optimism/results.json").read_text())["aggregate"]
    lines = ["| target | result | met? |", "|---|---|---|"]
    for name, budget in (("feedback-potential-b100-opt05", 100), ("feedback-potential-b200-opt05", 200)):
        g = online[name]
        lines.append(
            f"| online, discrete scorer, >= 0.9 success within 300K transitions, {budget} labels "
            f"(`results/core_optimism`) | mean success {g['success_mean']:.2f} over {g['seeds']:.0f} seeds "
            f"({g['solved_seeds']:.0f} solved) | {'yes' if g['success_mean'] >= 0.9 else 'no'}"
            f"{'' if budget <= 100 else ' (but the target asks for <= 100 labels)'} |"
        )
    offline_path = root / "results/offline/results.json"
    if offline_path.is_file():
        g = json.loads(offline_path.read_text())["aggregate"].get("offline-n200")
        if g:
            lines.append(
                f"| offline, 200 simulated-discrete windows, >= 0.8 success (`results/offline`) | mean success "
                f"{g['success_mean']:.2f} over {g['seeds']:.0f} seeds | {'yes' if g['success_mean'] >= 0.8 else 'no'} |"
            )
    return "\n".join(lines)


def render(template: str, root: Path = ROOT) -> str:
    """The template with every marker replaced by its file's table."""

    def one(m: re.Match[str]) -> str:
        kind, rel = m.group(1), m.group(2)
        path = root / rel
        if not path.is_file():
            return f"*(`{rel}` is missing: this study has not been run yet.)*"
        if kind in ("table", "accuracy", "md"):
            return path.read_text().strip()
        if kind == "offline":
            return _offline(path)
        if kind == "hopper":
            return _hopper(path)
        if kind == "headline":
            return _headline(root)
        if kind == "maps":
            return _maps(path)
        if kind == "rp_accuracy":
            return _rp_accuracy(path)
        if kind == "rp_policies":
            return _rp_policies(path)
        raise ValueError(f"unknown marker kind {kind!r} in {m.group(0)}")

    return MARKER.sub(one, template)


def main() -> None:
    header = "<!-- Generated by `python -m experiments.results_md` from docs/RESULTS.template.md: edit those. -->\n"
    OUT.write_text(header + render(TEMPLATE.read_text()))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
