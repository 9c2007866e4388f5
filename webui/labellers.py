"""Labeller QC for the page: each labeller's figures with plain-words flags, and the diagnostic plots' data.

The queue's labels give the counts, times and score histograms; the trainer's last fit
(``rp_callback.labellers``) gives how far each person's scores sit from the model. Nothing here reads a
window's truth. Names are served as they were typed: the page puts them in text only.
"""

from __future__ import annotations

import math

import numpy as np

from rp_callback.config import MIN_SLOPE
from rp_callback.labellers import FitRecord, finite, label_log, latest_fit_figures
from rp_callback.queue import FeedbackQueue
from rp_callback.repeats import Agreement, ScorePairs, repeat_count
from webui.schemas import AgreementOut, DiagnosticsOut, LabellerOut, LabellersOut, PotentialOut

MIN_JUDGED = 3  # labels a fit used before a labeller's distance from the model is judged
FAR_RMS = 2.5  # score points: a labeller scoring 1..10 at random sits about 2.9 from any model
FAR_FACTOR, FAR_MARGIN = (
    1.5,
    0.5,
)  # ... or this many times the others' typical distance, and this many points more
FAR_BIAS = 1.5  # score points, without calibration: a labeller this far above or below the model on average
MAX_POINTS = 2000  # scatter points served (the newest fitted windows)
FAR_RETEST = 2.0  # score points: shown a window again, a labeller this far from their own score on average
# (random 1..10 scores: 3.3; Gaussian noise of 1.5 points: about 1.7)


def _judged(fig: LabellerOut) -> float | None:
    """How far the labeller's scores scatter around the model's, what the flags judge: after their own map
    where the fit calibrates, else after their mean offset (which has a flag of its own)."""
    if fig.labels_used is None or fig.labels_used < MIN_JUDGED:
        return None
    if fig.rms_calibrated is not None:
        return fig.rms_calibrated
    if fig.rms is None:
        return None
    return math.sqrt(max(fig.rms**2 - (fig.bias or 0.0) ** 2, 0.0))


def flags(fig: LabellerOut, others: list[float], calibrated: bool) -> list[str]:
    """What the page warns about a labeller, in plain words.

    Args:
        fig: the labeller's figures.
        others: the scatter (``_judged``) of the run's other labellers.
        calibrated: the last fit calibrated each labeller's scale (then an offset is expected, not flagged).
    """
    out = []
    if fig.labels == 1:
        out.append("only one label so far: too few to judge")
    elif fig.labels >= MIN_JUDGED and fig.distinct_scores == 1 and fig.mean_score is not None:
        out.append(
            f"gives every window the same score ({fig.mean_score:g}): it says nothing about which is better"
        )
    dist = _judged(fig)
    typical = float(np.median(others)) if others else None
    far_from_others = (
        typical is not None and dist is not None and dist > max(FAR_FACTOR * typical, typical + FAR_MARGIN)
    )
    if dist is not None and (dist > FAR_RMS or far_from_others):
        than = f"; the others' typical scatter is {typical:.1f}" if typical is not None else ""
        out.append(
            f"the model cannot explain their scores: they scatter {dist:.1f} points around its score{than}"
        )
    if dist is not None and fig.scale is not None and fig.scale <= 2 * MIN_SLOPE and fig.distinct_scores > 1:
        out.append(f"their scores barely follow the model's: their estimated scale is x{fig.scale:.2f}")
    retest = fig.test_retest
    if retest.pairs >= MIN_JUDGED and retest.mean_abs_diff is not None and retest.mean_abs_diff >= FAR_RETEST:
        out.append(
            f"shown a window again, they scored it {retest.mean_abs_diff:.1f} points from their first score "
            f"on average ({retest.pairs} windows)"
        )
    if not calibrated and dist is not None and fig.bias is not None and abs(fig.bias) >= FAR_BIAS:
        side = "above" if fig.bias > 0 else "below"
        out.append(f"scores {abs(fig.bias):.1f} points {side} the model on average")
    return out


def run_labellers(queue: FeedbackQueue, run_id: int, run: str) -> LabellersOut:
    """Every labeller of the run, most labels first, with the last fit's figures, their agreement on windows
    scored more than once, and flags."""
    log = label_log(queue, run_id)
    pairs = ScorePairs.of(log.digest.tolist(), log.labeller.tolist(), log.score.tolist())
    fit = latest_fit_figures(queue, run_id)
    model: dict[str, dict] = fit.figures.get("labellers", {}) if fit is not None else {}
    calibrated = bool(fit is not None and fit.figures.get("calibrated"))
    names = sorted(
        set(log.labeller.tolist()) | set(model), key=lambda n: (-int((log.labeller == n).sum()), n)
    )
    figs = []
    for name in names:
        mine = log.labeller == name
        scores, seconds = log.score[mine], log.seconds[mine]
        seconds = seconds[np.isfinite(seconds)]
        m = model.get(name, {})
        figs.append(
            LabellerOut(
                name=name,
                labels=int(mine.sum()),
                labels_used=None if fit is None else int(m.get("used", 0)),
                median_seconds=finite(np.median(seconds)) if len(seconds) else None,
                distinct_scores=len(np.unique(scores)),
                mean_score=finite(scores.mean()) if len(scores) else None,
                rms=m.get("rms"),
                bias=m.get("bias"),
                rms_calibrated=m.get("rms_calibrated"),
                scale=m.get("scale"),
                offset=m.get("offset"),
                test_retest=_agreement(pairs.test_retest(name)),
                with_others=_agreement(pairs.with_others(name)),
                flags=[],
            )
        )
    judged = [_judged(f) if f.distinct_scores > 1 else None for f in figs]  # one score follows no model
    for i, f in enumerate(figs):
        others = [d for j, d in enumerate(judged) if j != i and d is not None]
        f.flags = flags(f, others, calibrated)
    return LabellersOut(
        run_id=run_id,
        run=run,
        fit_step=None if fit is None else fit.step,
        calibrated=calibrated,
        labels=len(log.score),
        repeats=repeat_count(log.digest.tolist()),
        test_retest=_agreement(pairs.test_retest()),
        inter_labeller=_agreement(pairs.inter_labeller()),
        labellers=figs,
    )


def _agreement(a: Agreement) -> AgreementOut:
    return AgreementOut(pairs=a.pairs, mean_abs_diff=a.mean_abs_diff, correlation=a.correlation)


def run_diagnostics(queue: FeedbackQueue, run_id: int) -> DiagnosticsOut:
    """Labels over time and score histograms per labeller, the last fit's predicted against given score and,
    for a grid env, its potential over the map."""
    log = label_log(queue, run_id)
    fit = latest_fit_figures(queue, run_id)
    names = sorted(set(log.labeller.tolist()) | set(fit.figures.get("names", []) if fit else ()))
    start = float(log.created_at.min()) if len(log.created_at) else 0.0
    times, hists = [], []
    bins = np.clip(np.rint(log.score), 1, 10).astype(int) if len(log.score) else np.zeros(0, int)
    for name in names:
        mine = log.labeller == name
        times.append([round(float(t - start), 1) for t in log.created_at[mine]])
        hists.append(np.bincount(bins[mine] - 1, minlength=10)[:10].tolist())
    given, predicted, who = _points(fit, {n: i for i, n in enumerate(names)})
    return DiagnosticsOut(
        run_id=run_id,
        labellers=names,
        label_times=times,
        histograms=hists,
        fit_step=None if fit is None else fit.step,
        given=given,
        predicted=predicted,
        labeller=who,
        potential=PotentialOut(**fit.figures["potential"]) if fit and fit.figures.get("potential") else None,
    )


def _points(fit: FitRecord | None, index: dict[str, int]) -> tuple[list[float], list[float], list[int]]:
    """The last fit's (given, predicted, labeller index) of its newest ``MAX_POINTS`` windows with a finite
    prediction."""
    if fit is None:
        return [], [], []
    names, w = fit.figures.get("names", []), fit.figures.get("windows", {})
    rows = [
        (g, p, index[names[k]])
        for g, p, k in zip(w.get("given", []), w.get("predicted", []), w.get("labeller", []), strict=True)
        if p is not None
    ][-MAX_POINTS:]
    return [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows]
