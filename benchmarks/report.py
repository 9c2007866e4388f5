"""The README's cost tables, printed from the committed benchmark outputs (nothing is measured here).

    python -m benchmarks.report            # after core_bench and callback_profile have written benchmarks/results/
    python -m benchmarks.report --readme   # and write the README's cost section from docs/COST.template.md

Four tables: the core figures against their goals (``core.json``), before and after the profiled fixes
(``core_before.json`` against ``core_after.json``, two runs minutes apart), the callback's phases inside a PPO run
(``callback_profile.json``), and its own time in profiles of older code (``OLDER_PROFILES``) and of now. ``--readme`` fills the template's ``{name}`` fields (``cost_values``) and replaces
the README between its two cost markers.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path
from typing import Any

from rp_callback.config import RewardNetConfig

# The checkout: this module is not installed (the wheel is the library only); it runs from the repo root.
ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "benchmarks" / "results"
TEMPLATE = ROOT / "docs" / "COST.template.md"
README = ROOT / "README.md"
BEGIN = (
    "<!-- cost: written by `python -m benchmarks.report --readme` from docs/COST.template.md; edit that -->"
)
END = "<!-- cost: end -->"
# The profiled variants, as the tables name them.
TITLES = {
    "frozen_gating": "frozen RP + gate",
    "retraining": "retraining, inline",
    "retraining_background": "retraining, child process (default)",
}


# Profiles of older code (commit, file), oldest first, each run just before the next on the same machine.
OLDER_PROFILES = [
    ("3cedb3a", "callback_profile_before.json"),
    ("f522cc4", "callback_profile_f522cc4.json"),
    ("8e61393", "callback_profile_8e61393.json"),
    ("71426d3", "callback_profile_71426d3.json"),
]
# The last fixes to the callback's own steps: the profiles of the code before and after them.
STEP_FIXES = ("8e61393", "71426d3")
# The profile before the written-out gradient, which the retraining prose compares with.
FIT_BEFORE = "f522cc4"
# The PPO overhead alone over more rounds (`core_bench --ppo-only 15 --out ...`), beside core.json's 7.
LONG_PPO = "ppo_overhead_15.json"


def _r(x: float) -> str:
    """A steps/s ratio to 3 decimals, rounded down: 0.8997 reads 0.899, never the goal's 0.900."""
    return f"{math.floor(x * 1000 + 1e-9) / 1000:.3f}"  # the epsilon: 0.95 * 1000 may be 949.99...


def _ratio(d: dict[str, Any], name: str) -> str:
    lo, hi = d[f"ratio_{name}_range"]
    best = f"; best of {d['rounds']}: {_r(d[f'ratio_{name}_best'])}" if f"ratio_{name}_best" in d else ""
    return f"{_r(d[f'ratio_{name}'])} ({lo:.2f}-{hi:.2f}{best})"


def core_table(c: dict[str, Any]) -> str:
    ppo, rp, q = c["ppo_overhead"], c["rp"], c["queue"]
    rows = [
        (
            "PPO four rooms (8 envs), + callback with a frozen RP and the gate on, steps/s ratio (range over rounds)",
            _ratio(ppo, "frozen_gating"),
            ">= 0.95",
        ),
        (
            f"PPO four rooms, + callback retraining at the default cadence ({ppo['label_budget']} labels over 61K "
            "transitions, the rate of 200 over 300K), fitting in the child process (the default with 2+ cores)",
            _ratio(ppo, "retraining_background"),
            ">= 0.90",
        ),
        ("the same, fitting inline (`background_fit=False`)", _ratio(ppo, "retraining"), ""),
    ]
    if "sac_hopper_overhead" in c:
        rows.append(
            (
                "SAC sparse Hopper (64x64 nets), + callback with a frozen RP",
                _ratio(c["sac_hopper_overhead"], "frozen"),
                ">= 0.97",
            )
        )
    rows += [
        (
            "RP refit after 10% new labels (what the callback does: it warm-starts), 500 / 2000 windows",
            f"{rp['warm_retrain_500_windows_s']:.2f} s / {rp['warm_retrain_2000_windows_s']:.2f} s",
            "2000: <= 1 s",
        ),
        (
            "RP fit from scratch (a first fit, or `reinit=True`) on 500 / 2000 windows",
            f"{rp['retrain_500_windows_s']:.2f} s / {rp['retrain_2000_windows_s']:.2f} s",
            "2000: <= 1 s",
        ),
    ]
    if "scratch_tradeoff" in c:
        rows.append(_tradeoff_row(c["scratch_tradeoff"]))
    if "fit_matmul_floor" in c:
        floor = c["fit_matmul_floor"]
        rows.append(
            (
                f"one update of a fit: its {floor['matmuls_per_update']} matmuls alone, on its shapes",
                f"{floor['ms_per_update']:.2f} ms",
                "",
            )
        )
    rows += [
        ("gate scoring of 5000 windows", f"{rp['gate_5000_windows_ms']:.1f} ms", "<= 50 ms"),
    ]
    if "relabel_100k_hopper_sas_ms" in rp:
        rows.append(
            (
                "relabelling a full 100K-transition replay buffer, Hopper states (`sas` / potential form), "
                "one torch thread",
                f"{rp['relabel_100k_hopper_sas_ms']:.0f} / {rp['relabel_100k_hopper_potential_ms']:.0f} ms",
                "<= 150 ms",
            )
        )
        threaded = [k for k in rp if k.startswith("relabel_100k_hopper_sas_ms_")]
        for k in threaded:
            n = k.removeprefix("relabel_100k_hopper_sas_ms_").removesuffix("_threads")
            pot = rp.get(f"relabel_100k_hopper_potential_ms_{n}_threads")
            rows.append(
                (
                    f"the same at torch's default of {n} threads here (SB3 leaves it alone)",
                    f"{rp[k]:.0f} / {pot:.0f} ms" if pot is not None else f"{rp[k]:.0f} ms (`sas`)",
                    "<= 150 ms",
                )
            )
    rows += [
        (
            "the same, four rooms (733 distinct states: Phi once per state)",
            f"{rp['relabel_100k_four_rooms_ms']:.0f} ms",
            "",
        ),
        (
            "per-step inference, 1 / 8 sub-envs",
            f"{rp['step_inference_us_per_subenv_n1']:.0f} / {rp['step_inference_us_per_subenv_n8']:.0f} us per sub-env",
            "",
        ),
        (
            "queue: batched enqueue; label write (durable) p50 / p99",
            f"{q['enqueue_windows_per_s']:,.0f} windows/s; {q['label_write_ms_p50']:.2f} / "
            f"{q['label_write_ms_p99']:.2f} ms",
            "",
        ),
        ("fit worker start, once per process (`background_fit`)", f"{ppo['fit_worker_start_s']:.1f} s", ""),
    ]
    return "\n".join(
        ["| figure | measured | goal |", "|---|---|---|"] + [f"| {a} | {b} | {g} |" for a, b, g in rows]
    )


def _tradeoff_row(t: dict[str, Any]) -> tuple[str, str, str]:
    """The from-scratch fit with the default early stop against a coarser one: median time, mean test MSE."""
    groups: dict[tuple[float, int], list[dict[str, Any]]] = {}
    for r in t["rows"]:
        groups.setdefault((r["min_rel_improvement"], r["patience"]), []).append(r)
    (default, d_rows), (coarse, c_rows) = sorted(groups.items())

    def med(rows: list[dict[str, Any]], key: str) -> float:
        return statistics.median(r[key] for r in rows)

    def mean(rows: list[dict[str, Any]]) -> float:
        return statistics.fmean(r["test_mse"] for r in rows)

    return (
        f"the same from scratch, {t['windows']} windows, stopping on a coarser rule "
        f"(`min_rel_improvement={coarse[0]}, patience={coarse[1]}`): median time, and held-out MSE against the "
        f"default rule's",
        f"{med(c_rows, 'seconds'):.2f} s ({med(c_rows, 'epochs'):.0f} epochs against "
        f"{med(d_rows, 'epochs'):.0f}); MSE {mean(c_rows):.4f} against {mean(d_rows):.4f}",
        "",
    )


def before_after_table(b: dict[str, Any], c: dict[str, Any], label: str) -> str:
    bp, brp, ppo, rp = b["ppo_overhead"], b["rp"], c["ppo_overhead"], c["rp"]
    rows = [
        ("PPO, frozen RP + gate", _r(bp["ratio_frozen_gating"]), _r(ppo["ratio_frozen_gating"])),
        ("PPO, retraining inline", _r(bp["ratio_retraining"]), _r(ppo["ratio_retraining"])),
        (
            "PPO, retraining with `background_fit=True` (a thread before, a process after)",
            _r(bp["ratio_retraining_background"]),
            _r(ppo["ratio_retraining_background"]),
        ),
        (
            "RP fit from scratch, 2000 windows",
            f"{brp['retrain_2000_windows_s']:.2f} s",
            f"{rp['retrain_2000_windows_s']:.2f} s",
        ),
        (
            "RP refit, 2000 windows",
            f"{brp['warm_retrain_2000_windows_s']:.2f} s",
            f"{rp['warm_retrain_2000_windows_s']:.2f} s",
        ),
        (
            "gate, 5000 windows",
            f"{brp['gate_5000_windows_ms']:.1f} ms",
            f"{rp['gate_5000_windows_ms']:.1f} ms",
        ),
        (
            "relabel 100K, four rooms",
            f"{brp['relabel_100k_transitions_ms']:.0f} ms",
            f"{rp['relabel_100k_four_rooms_ms']:.0f} ms",
        ),
    ]
    head = [f"| figure | before ({label}) | after |", "|---|---|---|"]
    return "\n".join(head + [f"| {a} | {x} | {y} |" for a, x, y in rows])


def phases_table(p: dict[str, Any]) -> str:
    from benchmarks.callback_profile import PHASES, own_time

    runs = p["runs"]
    names = [v for v in runs if v != "plain"]
    lines = [
        f"| phase (seconds per {p['steps']:,} transitions; plain PPO {runs['plain']['seconds']:.2f} s) | "
        + " | ".join(TITLES.get(n, n) for n in names)
        + " |",
        "|---|" + "---|" * len(names),
    ]
    for phase in [name for _, _, name in PHASES if any(name in runs[v]["phases"] for v in names)]:
        lines.append(
            f"| {_nested(phase)} | "
            + " | ".join(f"{runs[v]['phases'].get(phase, 0.0):.3f}" for v in names)
            + " |"
        )
    plain = runs["plain"]["seconds"]
    own = [own_time(runs[v]) for v in names]
    lines.append(
        "| **the callback's own time** (its hooks, summed) | " + " | ".join(f"{x:.3f}" for x in own) + " |"
    )
    lines.append(
        "| plain PPO's time over plain + the callback's own time | "
        + " | ".join(f"{plain / (plain + x):.3f}" for x in own)
        + " |"
    )
    lines.append(
        "| run time beside plain PPO | "
        + " | ".join(f"{runs[v]['seconds'] - runs['plain']['seconds']:+.2f} s" for v in names)
        + " |"
    )
    return "\n".join(lines)


def own_time_table(profiles: list[tuple[str, dict[str, Any]]]) -> str:
    """The callback's own time per variant in each profile, labelled, oldest code first; the last is now's.

    Each older profile was run just before the one after it, on the same machine.
    """
    from benchmarks.callback_profile import own_time

    steps = profiles[-1][1]["steps"]
    heads = [f"before ({label})" for label, _ in profiles[:-1]] + ["now"]
    lines = [f"| the callback's own time per {steps:,} transitions | " + " | ".join(heads) + " |"]
    lines.append("|---" * (len(profiles) + 1) + "|")
    for v in TITLES:
        cells = []
        for _, prof in profiles:
            own, plain = own_time(prof["runs"][v]), prof["runs"]["plain"]["seconds"]
            cells.append(f"{own:.3f} s ({plain / (plain + own):.3f})")
        lines.append(f"| {TITLES[v]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _nested(phase: str) -> str:
    """A phase's name with its indent (two spaces a level) as one "- " a level, for a markdown table."""
    return "- " * ((len(phase) - len(phase.lstrip())) // 2) + phase.strip()


def split_table(p: dict[str, Any]) -> str:
    """The plain and frozen-RP runs of ``callback_profile``'s split, phase by phase (medians over rounds)."""
    from benchmarks.callback_profile import split_rows

    sp = p["split"]
    lines = [
        f"| phase (seconds per {p['steps']:,} transitions, median of {sp['rounds']} rounds) "
        f"| plain PPO | {TITLES['frozen_gating']} | difference |",
        "|---|---|---|---|",
    ]
    for phase, a, b in split_rows(sp):
        label = "whole run" if phase == "run" else _nested(phase)
        lines.append(f"| {label} | {a:.3f} | {b:.3f} | {b - a:+.3f} |")
    return "\n".join(lines)


def split_figures(sp: dict[str, Any]) -> dict[str, Any]:
    """The split's differences (frozen RP minus plain, medians) that the prose quotes."""
    from benchmarks.callback_profile import GC, HOOKS, SB3_PHASES

    diff = {k: sp["median"]["frozen_gating"][k] - sp["median"]["plain"][k] for k in sp["median"]["plain"]}
    collect, policy, envs, train = (p for _, _, p in SB3_PHASES)
    return {
        "split_rounds": sp["rounds"],
        "split_run": diff["run"],
        "split_collect": diff[collect],
        "split_hooks": diff[HOOKS],
        "split_beyond": diff[collect] - diff[HOOKS],
        "split_policy": diff[policy],
        "split_envs": diff[envs],
        "split_train": diff[train],
        "split_gc": diff[GC],
        "split_policy_share": diff[policy] / sp["median"]["plain"][policy],
    }


def _floor_figures(
    c: dict[str, Any], scratch: list[dict[str, Any]], updates_per_epoch: int
) -> dict[str, Any]:
    """The fit from scratch against its matmuls alone: what the rest of an update would need for 1 s."""
    floor_ms = c["fit_matmul_floor"]["ms_per_update"]
    mid = sorted(scratch, key=lambda r: r["seconds"])[len(scratch) // 2]  # the median seed's fit
    updates = mid["epochs"] * updates_per_epoch
    floor_s = floor_ms * updates / 1000
    ops = c["fit_matmul_floor"]["ops_per_update"]
    views, matmuls = ops.get("(views)", 0), c["fit_matmul_floor"]["matmuls_per_update"]
    rest = sum(ops.values()) - matmuls  # the update's other ops, views included
    return {
        "floor_matmuls": matmuls,
        "floor_other_ops": rest - views,
        "floor_views": views,
        "floor_ms": floor_ms,
        "floor_updates": f"{updates:,.0f}",
        "floor_s": floor_s,
        "floor_fit_s": mid["seconds"],
        "floor_rest_now_us": 1e6 * (mid["seconds"] - floor_s) / updates,
        "floor_rest_budget_us": 1e6 * (1.0 - floor_s) / updates,
        "floor_budget_per_op": 1e6 * (1.0 - floor_s) / updates / rest,
    }


def _verdict(value: float, goal: float, higher_is_better: bool = True) -> str:
    met = value >= goal if higher_is_better else value <= goal
    return "met" if met else "missed"


def cost_values(c: dict[str, Any], prof: dict[str, Any], tables: dict[str, str]) -> dict[str, Any]:
    """Every ``{name}`` the cost template uses, from ``core.json`` and ``callback_profile.json``."""
    from benchmarks.callback_profile import own_time

    ppo, rp, sac = c["ppo_overhead"], c["rp"], c["sac_hopper_overhead"]
    runs = prof["runs"]
    plain = runs["plain"]["seconds"]
    frozen_own = own_time(runs["frozen_gating"])
    n_rollouts = prof["steps"] / 2048
    per_step = runs["frozen_gating"]["phases"]["per step: record the step"]
    thr = next(k for k in rp if k.startswith("relabel_100k_hopper_sas_ms_")).split("_")[-2]
    bg = runs["retraining_background"]["phases"]
    _, tradeoff, _ = _tradeoff_row(c["scratch_tradeoff"])

    def band(name: str) -> str:
        lo, hi = ppo[f"ratio_{name}_range"]
        return f"{lo:.2f}-{hi:.2f}"

    def verdict(name: str, goal: float) -> str:
        median, best = ppo[f"ratio_{name}"], ppo[f"ratio_{name}_best"]
        if median >= goal and best >= goal:
            return "met"
        if median >= goal or best >= goal:
            return "met by one of the two and missed by the other"
        return "missed"

    split = split_figures(prof["split"])
    older = {label: json.loads((RESULTS / name).read_text())["runs"] for label, name in OLDER_PROFILES}
    fit_before = older[FIT_BEFORE]  # the fits before the written-out gradient
    step_before, step_after = (own_time(older[label]["frozen_gating"]) for label in STEP_FIXES)
    newest = OLDER_PROFILES[-1][0]  # run just before now's profile
    scratch = [r for r in c["scratch_tradeoff"]["rows"] if r["min_rel_improvement"] == 0.0]
    net = RewardNetConfig()  # the scratch fits run on its defaults
    n_train = c["scratch_tradeoff"]["windows"] - round(net.val_fraction * c["scratch_tradeoff"]["windows"])
    updates_per_epoch = max(-(-n_train // net.batch_size), net.min_updates_per_epoch)
    long = json.loads((RESULTS / LONG_PPO).read_text())["ppo_overhead"]
    # The fit's zeroing of subnormals, against keeping them: the seed where they cost the most.
    sub = max(c["subnormal_flush"]["rows"], key=lambda r: r["seconds_kept"] - r["seconds_zeroed"])
    # The learning cost of cheaper fits: the four-rooms study's 200-label condition, default and coarse fits.
    default = json.loads((ROOT / "results/core_optimism/results.json").read_text())["aggregate"]
    coarse = json.loads((ROOT / "results/core_coarsefit/results.json").read_text())["aggregate"]
    return {
        **tables,
        **split,
        "success_default_fit": default["feedback-potential-b200-opt05"]["success_mean"],
        "success_coarse_fit": coarse["feedback-potential-b200-opt05-coarsefit"]["success_mean"],
        "ppo_rounds": ppo["rounds"],
        "long_rounds": long["rounds"],
        "long_frozen": _ratio(long, "frozen_gating"),
        "long_bg": _ratio(long, "retraining_background"),
        "long_inline": _ratio(long, "retraining"),
        "long_plain_rates": f"{min(long['rates']['plain']):,.0f}-{max(long['rates']['plain']):,.0f}",
        "plain_rates": f"{min(ppo['rates']['plain']):,.0f}-{max(ppo['rates']['plain']):,.0f}",
        "sac_rounds": sac["rounds"],
        "frozen_median": _r(ppo["ratio_frozen_gating"]),
        "frozen_range": band("frozen_gating"),
        "frozen_best": _r(ppo["ratio_frozen_gating_best"]),
        "frozen_verdict": verdict("frozen_gating", 0.95),
        "frozen_own": frozen_own,
        "step_fixes_before": STEP_FIXES[0],
        "step_fixes_after": STEP_FIXES[1],
        "frozen_own_step_before": step_before,
        "frozen_own_step_after": step_after,
        "frozen_own_cut": 1 - step_after / step_before,
        "newest_before": newest,
        "fit_inline_newest_before": older[newest]["retraining"]["phases"]["  sync: fit inline"],
        "plain_s": plain,
        "frozen_own_ratio": plain / (plain + frozen_own),
        "per_sync_ms": 1000 * frozen_own / n_rollouts,
        "per_step_us": 1e6 * per_step / prof["steps"] * 8,
        "bg_median": _r(ppo["ratio_retraining_background"]),
        "bg_range": band("retraining_background"),
        "bg_best": _r(ppo["ratio_retraining_background_best"]),
        "bg_verdict": verdict("retraining_background", 0.90),
        "inline_median": _r(ppo["ratio_retraining"]),
        "fit_inline": runs["retraining"]["phases"]["  sync: fit inline"],
        "join_wait": bg["    of which waiting for the worker's reply"],
        "join_wait_before": fit_before["retraining_background"]["phases"][
            "    of which waiting for the worker's reply"
        ],
        "fit_inline_before": fit_before["retraining"]["phases"]["  sync: fit inline"],
        "bg_own": own_time(runs["retraining_background"]),
        "bg_own_before": own_time(fit_before["retraining_background"]),
        "scratch_epochs": f"{min(r['epochs'] for r in scratch):.0f}-{max(r['epochs'] for r in scratch):.0f}",
        "scratch_ms_per_update": statistics.median(
            1000 * r["seconds"] / (r["epochs"] * updates_per_epoch) for r in scratch
        ),
        **_floor_figures(c, scratch, updates_per_epoch),
        "warm_2000": rp["warm_retrain_2000_windows_s"],
        "warm_verdict": _verdict(rp["warm_retrain_2000_windows_s"], 1.0, higher_is_better=False),
        "scratch_2000": rp["retrain_2000_windows_s"],
        "scratch_2000_seeds": " / ".join(f"{x:.1f}" for x in rp["retrain_2000_windows_s_by_seed"]),
        "sub_windows": c["subnormal_flush"]["windows"],
        "sub_seed": sub["seed"],
        "sub_count": f"{sub['subnormal_parameters_kept']:,}",
        "sub_kept": sub["seconds_kept"],
        "sub_zeroed": sub["seconds_zeroed"],
        "sub_same": (
            "the same outputs, bit for bit, on every seed"
            if all(r["same_outputs"] for r in c["subnormal_flush"]["rows"])
            else "outputs differ on some seed"
        ),
        "tradeoff": tradeoff,
        "relabel_1": rp["relabel_100k_hopper_sas_ms"],
        "relabel_1_verdict": _verdict(rp["relabel_100k_hopper_sas_ms"], 150, higher_is_better=False),
        "relabel_rooms": rp["relabel_100k_four_rooms_ms"],
        "relabel_pot": rp["relabel_100k_hopper_potential_ms"],
        "relabel_pot_default": rp.get(f"relabel_100k_hopper_potential_ms_{thr}_threads", float("nan")),
        "threads": thr,
        "relabel_default": rp[f"relabel_100k_hopper_sas_ms_{thr}_threads"],
        "relabel_default_verdict": _verdict(
            rp[f"relabel_100k_hopper_sas_ms_{thr}_threads"], 150, higher_is_better=False
        ),
    }


def tables() -> dict[str, str]:
    c = json.loads((RESULTS / "core.json").read_text())
    out = {"table_core": core_table(c)}
    # The before/after pair was measured minutes apart; core.json itself may come from a later run.
    before, after = RESULTS / "core_before.json", RESULTS / "core_after.json"
    if before.is_file():
        paired = json.loads(after.read_text()) if after.is_file() else c
        out["table_before"] = before_after_table(json.loads(before.read_text()), paired, "ba9aa47")
    profile = RESULTS / "callback_profile.json"
    if profile.is_file():
        out["table_phases"] = phases_table(json.loads(profile.read_text()))
        out["table_split"] = split_table(json.loads(profile.read_text()))
        older = [(label, RESULTS / name) for label, name in OLDER_PROFILES if (RESULTS / name).is_file()]
        if older:
            out["table_own_before_after"] = own_time_table(
                [(label, json.loads(f.read_text())) for label, f in older]
                + [("now", json.loads(profile.read_text()))]
            )
    return out


def write_readme(readme: Path = README) -> str:
    """Replaces the README's cost section (between ``BEGIN`` and ``END``) with the rendered template."""
    c = json.loads((RESULTS / "core.json").read_text())
    prof = json.loads((RESULTS / "callback_profile.json").read_text())
    section = TEMPLATE.read_text().format_map(cost_values(c, prof, tables())).rstrip("\n")
    text = readme.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{readme} lacks the cost markers; put {BEGIN!r} and {END!r} where the section goes")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(f"{head}{BEGIN}\n{section}\n{END}{tail}")
    return section


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--readme", action="store_true", help="write the README's cost section")
    a = p.parse_args(argv)
    if a.readme:
        write_readme()
        print(f"wrote the cost section of {README}")
        return
    print("\n\n".join(tables().values()))


if __name__ == "__main__":
    main()
