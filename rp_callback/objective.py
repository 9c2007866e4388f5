"""What a fit minimises when labellers are people: robust regression, a scale-free ranking term, and each
labeller's own use of the 1..10 scale.

People differ from a perfect scorer in three ways this module answers (``RewardNetConfig``):

- each uses the scale their own way (a harsh one gives 1-5, a generous one 5-10): ``calibration="affine"``
  fits, with the model, a map ``target = a_p * return + b_p`` per labeller p, pulled toward the pooled map
  (a = 1, b = 0) by ``calibration_prior`` pseudo-labels so a labeller with few labels stays near it;
- they are inconsistent and sometimes press a random key: ``loss="student_t"`` is a heavy-tailed loss whose
  pull on the model stops growing with the error, so a few random scores cannot drag it;
- only the order of one person's scores may be trustworthy: ``rank_weight`` mixes in a pairwise logistic loss
  over each labeller's own windows, which is unchanged by any increasing relabelling of their scores.

The fit reaches these through ``Objective``: given the members' predicted window returns it gives the loss and
its gradient with respect to those returns, which the fit then carries back through the net.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from rp_callback.config import MIN_SLOPE, RewardNetConfig

# weigh_labellers: a labeller's variance, as a share of the pooled one, stays in this range
NOISE_RATIO = (0.1, 10.0)


def labeller_groups(labellers: Sequence[str] | None, n: int) -> tuple[np.ndarray, list[str]]:
    """(N,) int labeller index per window and the names in index order; one anonymous group without names."""
    if labellers is None:
        return np.zeros(n, dtype=np.int64), [""]
    if len(labellers) != n:
        raise ValueError(f"{len(labellers)} labellers for {n} windows: pass one name per window")
    names = sorted(set(labellers))
    index = {name: i for i, name in enumerate(names)}
    return np.array([index[name] for name in labellers], dtype=np.int64), names


@dataclass(frozen=True)
class Objective:
    """The per-window loss of a fit beyond plain MSE (see the module docstring).

    Attributes:
        config: the loss settings.
        groups: (N,) labeller index of each window (ranking pairs and calibration are within a labeller).
        scores: (N,) the targets as given (before calibration): the ranking term uses only their order.
        weights: (N,) per-window weights (calibration: a_p^2, normalised to mean 1), or None.
    """

    config: RewardNetConfig
    groups: Tensor
    scores: Tensor
    weights: Tensor | None = None

    def __call__(self, returns: Tensor, targets: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        """Loss summed over members (mean over each member's windows) and its gradient w.r.t. ``returns``.

        Args:
            returns: (K, B) the members' predicted window returns.
            targets: (K, B) the (calibrated) targets of those windows.
            idx: (K, B) the windows' indices into the labelled set.
        """
        cfg, b = self.config, returns.shape[1]
        err = returns - targets
        if cfg.loss == "student_t":
            nu, s2 = cfg.student_t_nu, cfg.student_t_scale**2
            per = (nu + 1) / 2 * torch.log1p(err**2 / (nu * s2))
            d_err = (nu + 1) * err / (nu * s2 + err**2)
        else:
            per, d_err = err**2, 2 * err
        if self.weights is not None:
            w = self.weights[idx]
            per, d_err = per * w, d_err * w
        loss, grad = per.mean(1).sum(), torch.ones_like(err) / b * d_err  # the plain fit's rounding
        beta = cfg.rank_weight
        if beta == 0:
            return loss, grad
        rank_loss, rank_grad = self._ranking(returns, idx)
        return (1 - beta) * loss + beta * rank_loss, (1 - beta) * grad + beta * rank_grad

    def _ranking(self, returns: Tensor, idx: Tensor) -> tuple[Tensor, Tensor]:
        """Pairwise logistic loss over the pairs of one labeller's windows with different scores."""
        g, y = self.groups[idx], self.scores[idx]
        pairs = ((g[:, :, None] == g[:, None, :]) & (y[:, :, None] > y[:, None, :])).to(returns.dtype)
        n_pairs = pairs.sum((1, 2)).clamp_min(1.0)
        tau = self.config.rank_temperature
        margin = (returns[:, :, None] - returns[:, None, :]) / tau  # i ranked above j: should be > 0
        loss = (torch.nn.functional.softplus(-margin) * pairs).sum((1, 2)) / n_pairs
        d_margin = -torch.sigmoid(-margin) * pairs / n_pairs[:, None, None] / tau
        return loss.sum(), d_margin.sum(2) - d_margin.sum(1)


def calibrated_targets(
    targets: np.ndarray,
    groups: np.ndarray,
    names: list[str],
    calibration: dict[str, tuple[float, float]],
    noise: dict[str, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Each window's target on the pooled scale, ``(y - b_p) / a_p``, and its weight ``a_p^2 / v_p`` (mean 1).

    The weight makes fitting the pooled target the same as fitting ``a_p * return + b_p`` to the score:
    ``(a r + b - y)^2 = a^2 (r - (y - b) / a)^2``, so a labeller who squeezes the scale counts for less; and
    with ``noise`` (``weigh_labellers``: v_p, each labeller's variance about the model as a share of the pooled
    one, ``fit_noise``) so does one whose scores the model explains less well.
    """
    a = np.array([calibration.get(name, (1.0, 0.0))[0] for name in names])[groups]
    b = np.array([calibration.get(name, (1.0, 0.0))[1] for name in names])[groups]
    w = a**2
    if noise:
        w = w / np.array([noise.get(name, 1.0) for name in names])[groups]
    return ((targets - b) / a).astype(np.float32), (w / w.mean()).astype(np.float32)


def fit_calibration(
    returns: np.ndarray, targets: np.ndarray, groups: np.ndarray, names: list[str], prior: float
) -> dict[str, tuple[float, float]]:
    """Per labeller, the ridge fit of ``target = a * return + b``, pulled toward (1, 0) by ``prior``.

    Minimises ``sum (a r + b - y)^2 + prior * (m2 (a - 1)^2 + b^2)`` over the labeller's windows, with m2 the
    mean squared return of all windows: the pull of ``prior`` windows that sit on the pooled map. Closed form,
    finite for any data (a labeller with one label, or with one score for everything, stays near the pooled
    map), and ``a`` is kept at least ``MIN_SLOPE``. The maps come back on the pooled scale (``_pooled``).
    """
    m2 = float(np.mean(returns.astype(np.float64) ** 2)) if len(returns) else 1.0
    out: dict[str, tuple[float, float]] = {}
    for i, name in enumerate(names):
        r, y = returns[groups == i].astype(np.float64), targets[groups == i].astype(np.float64)
        lhs = np.array([[r @ r + prior * m2, r.sum()], [r.sum(), len(r) + prior]])
        rhs = np.array([r @ y + prior * m2, y.sum()])
        if abs(np.linalg.det(lhs)) < 1e-12:  # no prior and nothing to fit a slope on
            a, b = 1.0, 0.0
        else:
            a, b = np.linalg.solve(lhs, rhs)
        out[name] = (max(float(a), MIN_SLOPE), float(b))
    return _pooled(out, {name: int((groups == i).sum()) for i, name in enumerate(names)})


def fit_noise(
    returns: np.ndarray,
    targets: np.ndarray,
    groups: np.ndarray,
    names: list[str],
    calibration: dict[str, tuple[float, float]],
    prior: float,
) -> dict[str, float]:
    """Per labeller, the variance of their targets about the model's returns mapped onto their scale
    (``calibration``; the identity where it has none), pulled toward the pooled variance by ``prior``
    pseudo-labels, as a share of it (1: an average labeller) kept within ``NOISE_RATIO``, so that one
    labeller can neither vanish nor dominate."""
    a = np.array([calibration.get(name, (1.0, 0.0))[0] for name in names])[groups]
    b = np.array([calibration.get(name, (1.0, 0.0))[1] for name in names])[groups]
    e2 = (a * returns.astype(np.float64) + b - targets) ** 2
    pooled = float(e2.mean()) if len(e2) else 0.0
    if not pooled > 0:
        return {name: 1.0 for name in names}
    out = {}
    for i, name in enumerate(names):
        mine = e2[groups == i]
        ratio = (mine.sum() + prior * pooled) / (len(mine) + prior) / pooled
        out[name] = float(np.clip(ratio, *NOISE_RATIO))
    return out


def _pooled(maps: dict[str, tuple[float, float]], counts: dict[str, int]) -> dict[str, tuple[float, float]]:
    """The maps put on the pooled scale: the label-weighted mean slope 1 and mean offset 0.

    The model's own scale is free (a map and the model can trade a factor), so without this the two drift
    together from fit to fit; with it the pooled scale is the average labeller's, and a run with one
    labeller is fit exactly as without calibration.
    """
    if len(maps) == 1:  # exactly the identity (a weighted mean of one slope may round off it)
        return {k: (1.0, 0.0) for k in maps}
    n = sum(counts.values())
    a_mean = sum(counts[k] * a for k, (a, _) in maps.items()) / n
    b_mean = sum(counts[k] * b for k, (_, b) in maps.items()) / n
    return {k: (max(a / a_mean, MIN_SLOPE), b - b_mean) for k, (a, b) in maps.items()}
