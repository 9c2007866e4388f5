"""Fitting the reward ensemble on scored windows: bootstrapped members, held-out split, early stop."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from rp_callback.config import score_to_target
from rp_callback.faults import crash_point
from rp_callback.objective import Objective, calibrated_targets, fit_calibration, fit_noise, labeller_groups
from rp_callback.reward_net import RewardModel, _to_tensors, still_steps, window_endpoints
from rp_callback.window import Window, stack_windows

SMALLEST_NORMAL = torch.finfo(torch.float32).tiny  # below it (and above 0), a float32 is subnormal


def fit_reward_model(
    model: RewardModel,
    batch: dict[str, np.ndarray],
    targets: np.ndarray,
    rng: np.random.Generator,
    held_out: np.ndarray | None = None,
    labellers: Sequence[str] | None = None,
) -> dict[str, float]:
    """Fits every member on its own bootstrap of the training split; returns its figures.

    Args:
        model: the ensemble, updated in place (warm start unless ``config.reinit``).
        batch: stacked windows, obs (N, W, obs_dim), actions (N, W, ...), next_obs, mask (N, W).
        targets: (N,) window-return targets in label units (``score_to_target``).
        rng: source of the bootstraps and the minibatch order (and of the split, without ``held_out``).
        held_out: (N,) bool, the validation windows. A warm-started model refit as labels arrive must keep
            each window on one side for the whole run (``LabelSet.held_out``), or a window validating this
            fit trained the last one. None: a fresh random split of ``val_fraction`` (none below 10
            windows), for a single fit.
        labellers: (N,) who scored each window, for the ranking loss (pairs within one labeller) and the
            per-labeller calibration (``rp_callback.objective``); None: one labeller. With
            ``calibration="affine"`` the fit starts from ``model.calibration`` and stores the maps it
            re-estimates there after fitting.

    Returns:
        ``train_loss`` and ``val_loss`` (MSE in label units^2; val is NaN without a held-out split), ``epochs``,
        ``n_train``, ``n_val``, ``seconds``.

    The fit runs on ``config.fit_threads`` torch threads (0: the caller's), set for the fit and restored
    after it, so a fit gives the same bits in the fit worker and inline, whatever threads the agent uses.
    """
    threads, before = model.config.fit_threads or torch.get_num_threads(), torch.get_num_threads()
    if threads != before:
        torch.set_num_threads(threads)
    try:
        return _fit(model, batch, targets, rng, held_out, labellers)
    finally:
        if threads != before:
            torch.set_num_threads(before)


def _fit(
    model: RewardModel,
    batch: dict[str, np.ndarray],
    targets: np.ndarray,
    rng: np.random.Generator,
    held_out: np.ndarray | None,
    labellers: Sequence[str] | None,
) -> dict[str, float]:
    """``fit_reward_model`` on the thread count it set."""
    t0 = time.perf_counter()
    cfg = model.config
    n = len(targets)
    if n == 0:
        raise ValueError("fit_reward_model needs at least one scored window")
    if cfg.reinit:
        fresh = RewardModel(
            model.observation_space, model.action_space, cfg, seed=int(rng.integers(2**31)), trunk=model.trunk
        )
        fresh.prior_scale.copy_(model.prior_scale)
        model.load_state_dict(fresh.state_dict())
    if held_out is None:
        order = rng.permutation(n)
        n_val = int(round(n * cfg.val_fraction)) if n >= 10 else 0
        val_idx, train_idx = order[:n_val], order[n_val:]
    else:
        held = np.asarray(held_out, dtype=bool)
        if held.shape != (n,):
            raise ValueError(f"held_out must be ({n},) bool, one per window, got shape {held.shape}")
        if held.all():  # nothing to train on: the few first windows are all trained on, none validates
            held = np.zeros(n, dtype=bool)
        val_idx, train_idx = np.flatnonzero(held), np.flatnonzero(~held)
        n_val = len(val_idx)
    mask_np = batch["mask"].astype(bool)
    model.restandardize(batch["obs"][train_idx][mask_np[train_idx]], carry=not cfg.reinit)

    t = _to_tensors(batch)
    if cfg.form == "potential":  # a window's return needs only its two end states: gather those once
        t["start"], t["end"] = window_endpoints(t["obs"], t["next_obs"], t["mask"])
        if model.still_raw is not None:  # ... and how many of its steps change nothing
            t["still"] = (still_steps(t["obs"], t["next_obs"]) & t["mask"].bool()).sum(-1).float()
    groups, names = labeller_groups(labellers, n)
    objective, y = _objective(model, targets, groups, names)
    k = cfg.ensemble_size
    n_tr = len(train_idx)
    members = np.stack(
        [
            rng.choice(train_idx, n_tr, replace=True)
            if cfg.bootstrap and k > 1
            else rng.permutation(train_idx)
            for _ in range(k)
        ]
    )
    best_loss, best, bad, epochs, train_loss = float("inf"), None, 0, 0, float("nan")
    bs = min(cfg.batch_size, n_tr)
    # An epoch is at least ``min_updates_per_epoch`` minibatches, so a fit on a few dozen windows still takes
    # enough gradient steps before early stopping can end it.
    n_batches = max(-(-n_tr // bs), cfg.min_updates_per_epoch)
    with _FlatParameters(model) as flat:
        opt = _Adam(flat.param, lr=cfg.lr, weight_decay=cfg.weight_decay)
        inputs = _net_inputs(model, t)
        for epoch in range(cfg.max_epochs):
            epochs = epoch + 1
            losses = []
            for _ in range(n_batches):
                idx = torch.as_tensor(
                    np.take_along_axis(members, rng.integers(n_tr, size=(k, bs)), axis=1)
                )  # (K, bs)
                loss = _loss_and_gradients(model, inputs, y, idx, flat, objective)
                opt.step()
                losses.append(loss.item() / k)
            crash_point("fit")
            _flush_subnormals(flat.param.data, opt.exp_avg, opt.exp_avg_sq)
            train_loss = float(np.mean(losses))
            monitor = _monitor(model, t, y, val_idx, objective) if n_val else train_loss
            if monitor < best_loss * (1.0 - cfg.min_rel_improvement):
                best_loss, best, bad = monitor, flat.param.detach().clone(), 0
            else:
                bad += 1
                if bad >= cfg.patience:
                    break
        if best is not None:
            flat.param.data.copy_(best)
    _update_statistics(model, t, mask_np, n)
    if cfg.calibration == "affine" or cfg.weigh_labellers:
        with torch.no_grad():
            returns = _returns(model, t, torch.arange(n)).mean(0).numpy()
        r, y_tr, g = returns[train_idx], targets[train_idx], groups[train_idx]
        if cfg.calibration == "affine":
            model.calibration.update(fit_calibration(r, y_tr, g, names, cfg.calibration_prior))
        if cfg.weigh_labellers:  # each labeller's scores about the model as it now maps onto their scale
            calibration = model.calibration if cfg.calibration == "affine" else {}
            model.labeller_noise.update(fit_noise(r, y_tr, g, names, calibration, cfg.calibration_prior))
    return {
        "train_loss": _mse(model, t, y, train_idx),
        "val_loss": _mse(model, t, y, val_idx) if n_val else float("nan"),
        "epochs": float(epochs),
        "n_train": float(n_tr),
        "n_val": float(n_val),
        "seconds": time.perf_counter() - t0,
    }


def _flush_subnormals(*tensors: torch.Tensor) -> None:
    """Sets the subnormal entries (0 < |x| < 1.2e-38) of each tensor to zero, in place.

    A member's dead unit gets no gradient, so Adam's running mean of it decays by ``beta1`` a step, and after
    some hundred steps it and the weight it moves are subnormal. The CPU computes with subnormals through a
    slow microcode path: a long fit (thousands of steps) can take several times as long, and so does
    every forward afterwards. Zero instead costs nothing and, with activations of ordinary size, is what
    these entries add to any output: they are far below a float's rounding of the sums they join.
    """
    for x in tensors:
        x.masked_fill_(x.abs() < SMALLEST_NORMAL, 0.0)


def subnormal_count(*tensors: torch.Tensor) -> int:
    """How many entries of the tensors are subnormal (what ``_flush_subnormals`` sets to zero)."""
    return sum(int(((x.abs() > 0) & (x.abs() < SMALLEST_NORMAL)).sum()) for x in tensors)


class _Adam:
    """``torch.optim.Adam`` (L2 weight decay, no amsgrad) for one flat parameter, op for op its single-tensor
    update, so the same values bit for bit (``tests/test_trainer.py`` checks), in fewer ops.

    At these sizes torch's step costs more in bookkeeping than in arithmetic: in a fit on 2,000 windows this
    one takes about 0.1 ms off each 1.4 ms update. And making a process's first torch optimiser imports
    ``torch._dynamo`` (a second or so), which a fit no longer waits for.
    """

    def __init__(
        self,
        param: torch.Tensor,
        lr: float,
        weight_decay: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ) -> None:
        self.param, self.lr, self.weight_decay, self.betas, self.eps = param, lr, weight_decay, betas, eps
        self.exp_avg, self.exp_avg_sq = torch.zeros_like(param), torch.zeros_like(param)
        self._grad, self._denom = torch.empty_like(param), torch.empty_like(param)  # reused every step
        self.steps = 0

    @torch.no_grad()
    def step(self) -> None:
        """One update from ``param.grad``."""
        beta1, beta2 = self.betas
        self.steps += 1
        p, grad = self.param.data, self.param.grad
        if grad is None:
            raise RuntimeError("_Adam.step needs the parameter's gradient; it has none")
        if self.weight_decay != 0:
            grad = torch.add(grad, p, alpha=self.weight_decay, out=self._grad)
        self.exp_avg.lerp_(grad, 1 - beta1)
        self.exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
        bias_correction1 = 1 - beta1**self.steps
        bias_correction2 = 1 - beta2**self.steps
        denom = torch.sqrt(self.exp_avg_sq, out=self._denom).div_(bias_correction2**0.5).add_(self.eps)
        p.addcdiv_(self.exp_avg, denom, value=-(self.lr / bias_correction1))


class _FlatParameters:
    """For one fit: the model's trainable tensors become views into one flat vector, with a flat gradient.

    Adam then updates one tensor per step instead of one per weight and bias, the same arithmetic element
    by element (at these sizes the per-tensor overhead is most of an update's cost). The parameters get
    their own storage back, with the fitted values, when the block ends.
    """

    def __init__(self, model: RewardModel) -> None:
        net = model.net
        self.params = [*net.weights, *net.biases, model.offset]
        if model.still_raw is not None:
            self.params.append(model.still_raw)
        trainable = [p for p in model.parameters() if p.requires_grad]
        if {id(p) for p in trainable} != {id(p) for p in self.params}:
            raise TypeError(
                "fit_reward_model trains the ensemble's weights, biases and offsets (and still costs): all of "
                "them and nothing "
                "else; this model has a trainable parameter added or one of those frozen: fit it with a loop "
                "of your own, or leave requires_grad as RewardModel sets it"
            )
        self.param = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in self.params]))
        self.param.grad = torch.zeros_like(self.param)
        sizes = [p.numel() for p in self.params]
        values = torch.split(self.param.data, sizes)
        grads = torch.split(self.param.grad, sizes)
        self.views = [v.view_as(p) for v, p in zip(values, self.params, strict=True)]
        g = [v.view_as(p) for v, p in zip(grads, self.params, strict=True)]
        n = len(net.weights)
        self.w_grads, self.b_grads, self.offset_grad = g[:n], g[n : 2 * n], g[2 * n]
        self.still_grad = g[2 * n + 1] if model.still_raw is not None else None
        self._own = [p.data for p in self.params]

    def __enter__(self) -> _FlatParameters:
        for p, v in zip(self.params, self.views, strict=True):
            p.data = v
        return self

    def __exit__(self, *exc: object) -> None:
        for p, own in zip(self.params, self._own, strict=True):
            p.data = own.copy_(p.data)


def _net_inputs(model: RewardModel, t: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The net's inputs for every labelled window, computed once per fit (elementwise, so a minibatch gathered
    from them holds the values computing them per minibatch would give)."""
    if model.config.form == "potential":
        inputs = {"end": model.feat.obs(t["end"]), "start": model.feat.obs(t["start"])}
        if "still" in t:
            inputs["still"] = t["still"]
        return inputs
    return {
        "steps": model.step_inputs(t["obs"], t["actions"], t["next_obs"]),
        "mask": t["mask"].float(),
    }


def _objective(
    model: RewardModel, targets: np.ndarray, groups: np.ndarray, names: list[str]
) -> tuple[Objective | None, torch.Tensor]:
    """The fit's objective (None: plain MSE, the fast path) and the targets it regresses onto."""
    cfg = model.config
    if cfg.loss == "mse" and cfg.rank_weight == 0 and cfg.calibration == "none" and not cfg.weigh_labellers:
        return None, torch.as_tensor(targets, dtype=torch.float32)
    weights = None
    y = targets.astype(np.float32)
    if cfg.calibration == "affine" or cfg.weigh_labellers:
        calibration = model.calibration if cfg.calibration == "affine" else {}
        noise = model.labeller_noise if cfg.weigh_labellers else None
        y, w = calibrated_targets(targets, groups, names, calibration, noise)
        weights = torch.as_tensor(w)
    scores = torch.as_tensor(targets, dtype=torch.float32)
    objective = Objective(cfg, torch.as_tensor(groups), scores, weights)
    return objective, torch.as_tensor(y, dtype=torch.float32)


@torch.no_grad()
def _loss_and_gradients(
    model: RewardModel,
    inputs: dict[str, torch.Tensor],
    y: torch.Tensor,
    idx: torch.Tensor,
    flat: _FlatParameters,
    objective: Objective | None = None,
) -> torch.Tensor:
    """The minibatch loss ``sum_k mean_b (return - target)^2``, its gradient written into ``flat``'s.

    Written out rather than left to autograd, which costs more than the arithmetic for nets this small. Each
    op is the one autograd's backward runs, in its order, so the gradient is autograd's, bit for bit
    (``tests/test_trainer.py`` checks this against ``loss.backward()`` for every form).
    """
    net, offset = model.net, model.offset.detach()
    k, b = idx.shape
    if "start" in inputs:
        kept_end: list[torch.Tensor] = []
        kept_start: list[torch.Tensor] = []
        pred = model._f(inputs["end"][idx], kept_end) - model._f(inputs["start"][idx], kept_start)
    else:
        x = inputs["steps"][idx]  # (K, B, W, in)
        w = x.shape[2]
        kept: list[torch.Tensor] = []
        r = model._f(x.reshape(k, b * w, -1), kept).reshape(k, b, w)
        mask = inputs["mask"][idx]
        pred = (r * mask).sum(-1)
    ret = pred + offset[:, None]
    if flat.still_grad is not None:  # less softplus(raw) per step that changes nothing
        assert model.still_raw is not None
        still, raw = inputs["still"][idx], model.still_raw.detach()
        ret = ret - nn.functional.softplus(raw)[:, None] * still
    if objective is None:
        err = ret - y[idx]
        loss = (err**2).mean(1).sum()
        grad = torch.ones_like(err) / b * (2 * err)  # of the mean over the batch, then of the square
    else:
        loss, grad = objective(ret, y[idx], idx)
    torch.sum(grad, 1, out=flat.offset_grad)
    if flat.still_grad is not None:  # softplus' backward: d/d raw = g * z / (z + 1), z = exp(raw)
        z = torch.exp(raw)
        flat.still_grad.copy_(torch.sum(-grad * still, 1) * z / (z + 1))
    if "start" in inputs:
        net.backward(grad, kept_end, flat.w_grads, flat.b_grads)
        net.backward(-grad, kept_start, flat.w_grads, flat.b_grads, accumulate=True)
    else:
        steps = grad.unsqueeze(-1).expand(k, b, w) * mask
        net.backward(steps.reshape(k, b * w), kept, flat.w_grads, flat.b_grads)
    return loss


def _returns(model: RewardModel, t: dict[str, torch.Tensor], idx: torch.Tensor) -> torch.Tensor:
    """Per-member predicted returns of the windows at ``idx`` ((b,) or (K, b)): (K, b)."""
    if "start" in t:
        return model.endpoint_returns(
            t["start"][idx], t["end"][idx], t["still"][idx] if "still" in t else None
        )
    return model.window_returns(t["obs"][idx], t["actions"][idx], t["next_obs"][idx], t["mask"][idx])


@torch.no_grad()
def _monitor(
    model: RewardModel,
    t: dict[str, torch.Tensor],
    y: torch.Tensor,
    idx: np.ndarray,
    objective: Objective | None,
) -> float:
    """The early-stopping figure on ``idx``: the fit's objective of the ensemble mean (the agent is paid the
    mean), so a fit whose objective is plain MSE (one labeller, calibrated) stops where the plain fit does."""
    if objective is None:
        return _mse(model, t, y, idx)
    i = torch.as_tensor(idx)
    return float(objective(_returns(model, t, i).mean(0, keepdim=True), y[i][None], i[None])[0])


@torch.no_grad()
def _mse(model: RewardModel, t: dict[str, torch.Tensor], y: torch.Tensor, idx: np.ndarray) -> float:
    """MSE of the ensemble-mean window return on ``idx``."""
    if len(idx) == 0:
        return float("nan")
    i = torch.as_tensor(idx)
    pred = _returns(model, t, i).mean(0)
    return float(((pred - y[i]) ** 2).mean())


@torch.no_grad()
def _update_statistics(model: RewardModel, t: dict[str, torch.Tensor], mask: np.ndarray, n: int) -> None:
    """Per-step reward mean/std and per-member Phi centre on the labelled steps, for the agent's reward."""
    m = torch.as_tensor(mask)
    obs, act, nxt = t["obs"][m], t["actions"][m], t["next_obs"][m]
    r = model.step_rewards(obs, act, nxt).mean(0)
    model.r_mean.copy_(r.mean())
    model.r_std.copy_(r.std(unbiased=False).clamp_min(1e-4) if len(r) > 1 else torch.ones(()))
    if model.config.form == "potential":
        f = model.f_of(obs)
        model.phi_center.copy_(f.mean(1))
        if model.config.optimism_floor and len(obs):
            spread = (f - model.phi_center[:, None]).std(0, unbiased=False)
            model.phi_std_floor.copy_(torch.quantile(spread, model.config.optimism_floor))
    model.n_labels.fill_(n)


class LabelSet:
    """The scored windows the ensemble is fit on, with targets in label units.

    Each window is put on the validation side with probability ``val_fraction`` when it is added, and stays
    there for the run (``held_out``), so refits of a warm-started model never validate on what an earlier
    fit trained on; a window scored again (``FeedbackConfig.repeat_fraction``) goes where it went first, so
    no fit validates on a window it trained on.

    Args:
        val_fraction: the share of windows held out for validation.
        seed: seeds the side each window is put on.
    """

    def __init__(self, val_fraction: float = 0.2, seed: int = 0) -> None:
        self.windows: list[Window] = []
        self.targets: list[float] = []
        self.val_fraction = val_fraction
        self._side = np.random.default_rng([seed, 0x5EED])  # its own stream: the fit's generator is untouched
        self._held_out: list[bool] = []
        self._side_of: dict[str, bool] = {}  # a window scored again (a repeat) stays on its first side
        self._labellers: list[str] = []
        self.dropped = 0  # windows refused for NaN/inf

    def __len__(self) -> int:
        return len(self.windows)

    def add(self, window: Window, score: float, labeller: str = "", train: bool = False) -> bool:
        """Adds a scored window; refuses (and counts) one holding NaN/inf. Returns whether it was added.
        ``train``: a window not added before goes on the training side without a draw (an example the run
        was given, not a sample of what the agent does), so the other windows' sides are what they would be
        without it; one added before keeps its side, as a repeat does."""
        if not window.is_finite() or not np.isfinite(score):
            self.dropped += 1
            return False
        self.windows.append(window)
        self.targets.append(score_to_target(score))
        digest = window.digest()
        if train:
            self._side_of.setdefault(digest, False)
        elif digest not in self._side_of:
            self._side_of[digest] = bool(self._side.random() < self.val_fraction)
        self._held_out.append(self._side_of[digest])
        self._labellers.append(labeller)
        return True

    def batch(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Stacked windows and (N,) targets."""
        return stack_windows(self.windows), np.asarray(self.targets, dtype=np.float32)

    def labellers(self) -> list[str]:
        """(N,) who scored each window ("" where unknown)."""
        return list(self._labellers)

    def held_out(self) -> np.ndarray:
        """(N,) bool: the windows that validate fits and are never trained on."""
        return np.asarray(self._held_out, dtype=bool)
