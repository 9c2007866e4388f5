"""What the page shows about progress: counts, budget, labelling rate and the trainer's figures.

Only figures named in ``PAGE_METRICS`` leave the server: the trainer also records diagnostics derived from the
ground truth (``rp_truth_corr``), and a person scoring windows must never see those.
"""

from __future__ import annotations

import time

from rp_callback.queue import FeedbackQueue
from webui.schemas import Metric, StatsOut

PAGE_METRICS: dict[str, str] = {
    "rp_val_loss": "error on held-out labels",
    "rp_train_loss": "error on its training labels",
    "fits": "times refit",
    "windows_queued": "windows asked so far",
    "success": "agent success rate",
    "eval_success": "agent success rate",
    "ep_rew_mean": "agent return",
}
RATE_WINDOW_S = 300.0


def labels_per_minute(queue: FeedbackQueue, run_id: int | None, now: float | None = None) -> float:
    """Labels per minute over the last five minutes (or since the first of them, if later)."""
    now = time.time() if now is None else now
    n, first = queue.labels_given_since(now - RATE_WINDOW_S, run_id)
    if not n or first is None:
        return 0.0
    return 60.0 * n / max(60.0, now - first)


def page_stats(queue: FeedbackQueue, run_id: int | None, run_name: str | None) -> StatsOut:
    """Counts, budget, rate and the allowed trainer figures for the run (``run_id`` None: every run).

    Windows of a finished run that were never scored are not offered, so they count as neither waiting nor
    being scored.
    """
    counts = queue.counts(run_id)
    runs = [r for r in queue.runs() if run_id is None or r.id == run_id]
    for r in runs:
        if r.finished_at is not None and r.id is not None:
            ended = queue.counts(r.id)
            counts["pending"] -= ended["pending"]
            counts["leased"] -= ended["leased"]
    budgets = [r.label_budget for r in runs if r.label_budget is not None]
    latest = queue.latest_figures(run_id)
    last = queue.last_figure_at(run_id)
    finished = bool(runs) and all(r.finished_at is not None for r in runs)
    return StatsOut(
        run=run_name,
        run_id=runs[-1].id if runs else None,
        labelled=counts["labelled"],
        pending=counts["pending"],
        leased=counts["leased"],
        skipped=counts["skipped"],
        label_budget=sum(budgets) if budgets else None,
        labels_per_minute=round(labels_per_minute(queue, run_id), 2),
        labels_used=int(latest["labels_used"]) if "labels_used" in latest else None,
        finished=finished,
        waiting_for_labels=not finished and latest.get("waiting_for_labels", 0.0) > 0,
        trainer_seen_s=None if last is None else round(max(0.0, time.time() - last), 1),
        progress=latest.get("progress"),
        seconds_left=None if finished or "seconds_left" not in latest else round(latest["seconds_left"]),
        labels_still_useful=0
        if finished
        else None
        if not budgets
        else max(0, sum(budgets) - counts["labelled"]),
        metrics=[
            Metric(key=k, label=label, value=latest[k]) for k, label in PAGE_METRICS.items() if k in latest
        ],
    )
