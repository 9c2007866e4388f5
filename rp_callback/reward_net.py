"""The reward predictor: an ensemble of per-step nets whose sum over a window is regressed onto its score.

All members run in one batched forward (weights of shape (K, in, out)), so the ensemble costs about one net.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from torch import nn

from rp_callback.config import RewardNetConfig
from rp_callback.faults import crash_point

Tensor = torch.Tensor

# Most rows per forward and torch thread when no gradient is needed. A member's activations for 256 rows
# (64 KB) stay in cache and come from memory the allocator reuses; a 100K-row forward needs fresh pages every
# call, and their faults cost more than the arithmetic. With more threads a chunk grows with them, so each
# thread's share stays this size and an op's start-up across threads is paid once per share (a 100K-row
# Hopper replay re-shaping at 2 threads: 105 ms against 127 ms with 256-row chunks). Chunks are balanced, never under
# half this size: below about 8 rows the matmul takes another kernel whose rounding differs, and a row's
# value should not depend on its batch.
EVAL_CHUNK = 256
# Distinct rows needed before Phi is evaluated once per distinct state instead of once per row (see _distinct).
MIN_DISTINCT = 32
# still_cost starts near nothing (softplus(-5) = 0.0067 label units a step: 10 still steps, 0.3 score points),
# so a labeller who never scores standing still as bad leaves the potential as it would be without it.
STILL_RAW_INIT = -5.0


def check_spaces(observation_space: spaces.Space[Any], action_space: spaces.Space[Any]) -> None:
    """Raises a ValueError that says what to change when the MLP reward model cannot take these spaces."""
    if isinstance(observation_space, spaces.Dict) and {"achieved_goal", "desired_goal"} <= set(
        observation_space.spaces
    ):
        raise ValueError(
            "goal-conditioned Dict observations (achieved_goal/desired_goal, as HER uses) are not supported: "
            "the reward model takes one flat Box observation, and flattening the env would break HER's goal "
            "relabelling; train without HerReplayBuffer on a flat observation, or use the env's own reward"
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"the reward model needs a Box observation space, got {type(observation_space).__name__}; "
            "flatten Dict/Tuple observations (gymnasium.wrappers.FlattenObservation) first, for an agent "
            "that does not need the Dict itself"
        )
    if len(observation_space.shape) != 1:
        raise ValueError(
            f"the reward model is an MLP over flat observations, got shape {observation_space.shape} "
            "(image observations?); wrap the env so it returns a 1-D feature vector "
            "(e.g. gymnasium.wrappers.FlattenObservation, or your own features)"
        )
    if not isinstance(action_space, (spaces.Discrete, spaces.Box)):
        raise ValueError(f"the reward model takes Discrete or Box actions, got {type(action_space).__name__}")
    if isinstance(action_space, spaces.Box) and not np.all(
        np.isfinite(action_space.low) & np.isfinite(action_space.high)
    ):
        raise ValueError("Box actions need finite bounds so the reward model can scale them to [-1, 1]")


class Featurizer(nn.Module):
    """Maps raw observations and actions to the net's inputs.

    Observations with finite Box bounds are scaled to [-1, 1]; others are standardised with statistics fitted
    on the labelled data (``fit``). Discrete actions become one-hot; Box actions are scaled to [-1, 1].
    """

    bounded: Tensor
    obs_center: Tensor
    obs_half: Tensor
    act_center: Tensor
    act_half: Tensor

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Discrete | spaces.Box) -> None:
        super().__init__()
        check_spaces(observation_space, action_space)
        low = observation_space.low.astype(np.float64)
        high = observation_space.high.astype(np.float64)
        bounded = bool(np.all(np.isfinite(low) & np.isfinite(high) & (high - low < 1e6)))
        self.obs_dim = int(observation_space.shape[0])
        self.register_buffer("bounded", torch.tensor(bounded))
        center = (high + low) / 2 if bounded else np.zeros_like(low)
        half = np.maximum((high - low) / 2, 1e-6) if bounded else np.ones_like(low)
        self.register_buffer("obs_center", torch.as_tensor(center, dtype=torch.float32))
        self.register_buffer("obs_half", torch.as_tensor(half, dtype=torch.float32))
        if isinstance(action_space, spaces.Discrete):
            self.n_actions = int(action_space.n)
            self.act_dim = self.n_actions
            self.register_buffer("act_center", torch.zeros(0))
            self.register_buffer("act_half", torch.ones(0))
        else:
            self.n_actions = 0
            self.act_dim = int(np.prod(action_space.shape))
            a_low, a_high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
            self.register_buffer(
                "act_center", torch.as_tensor((a_high + a_low) / 2, dtype=torch.float32).flatten()
            )
            self.register_buffer(
                "act_half",
                torch.as_tensor(np.maximum((a_high - a_low) / 2, 1e-6), dtype=torch.float32).flatten(),
            )

    def fit(self, obs: np.ndarray) -> None:
        """Fits standardisation statistics on (N, obs_dim) observations; no-op for bounded spaces."""
        if bool(self.bounded) or len(obs) < 2:
            return
        self.obs_center.copy_(torch.as_tensor(obs.mean(axis=0), dtype=torch.float32))
        self.obs_half.copy_(torch.as_tensor(np.maximum(obs.std(axis=0), 1e-3), dtype=torch.float32))

    def obs(self, obs: Tensor) -> Tensor:
        """(..., obs_dim) raw -> (..., obs_dim) scaled."""
        return (obs - self.obs_center) / self.obs_half

    def act(self, actions: Tensor, lead: tuple[int, ...]) -> Tensor:
        """Actions for a batch of leading shape ``lead`` (ints, or floats of act_dim) -> (*lead, act_dim)."""
        if self.n_actions:
            a = actions.long().reshape(lead).clamp(0, self.n_actions - 1)
            return nn.functional.one_hot(a, self.n_actions).float()
        return (actions.float().reshape(*lead, self.act_dim) - self.act_center) / self.act_half


class EnsembleMLP(nn.Module):
    """K independent MLPs with scalar output, evaluated in one batched matmul per layer.

    ``forward`` takes (K, N, in) or (N, in) (shared by all members) and returns (K, N).
    """

    def __init__(self, k: int, in_dim: int, hidden: tuple[int, ...], generator: torch.Generator) -> None:
        super().__init__()
        dims = [in_dim, *hidden, 1]
        self.k = k
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            bound = 1.0 / math.sqrt(a)
            self.weights.append(nn.Parameter((torch.rand(k, a, b, generator=generator) * 2 - 1) * bound))
            self.biases.append(nn.Parameter((torch.rand(k, 1, b, generator=generator) * 2 - 1) * bound))

    def forward(
        self, x: Tensor, inputs: list[Tensor] | None = None, side_by_side: Tensor | None = None
    ) -> Tensor:
        """The members' outputs; ``inputs``, if given, receives each layer's input (for ``backward``).

        ``side_by_side``: ``first_weights()``, computed once by a caller that evaluates many batches.
        """
        # Without autograd the adds and ReLUs run in place: the same values, bit for bit, and no fresh
        # activation tensor per op (above glibc's mmap threshold a fresh allocation faults in new pages).
        inplace = not torch.is_grad_enabled()
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if inputs is not None:
                inputs.append(x)
            if x.dim() == 2:  # input shared by all members: one matmul against their weights side by side
                k, _, d_out = w.shape
                wide = side_by_side if side_by_side is not None else self.first_weights()
                x = (x @ wide).reshape(-1, k, d_out).transpose(0, 1)
                x = x.add_(b) if inplace else x + b
            else:
                x = torch.baddbmm(b, x, w)
            if i < last:
                x = x.relu_() if inplace else torch.relu(x)
        return x.squeeze(-1)

    def first_weights(self) -> Tensor:
        """The first layer's weights of every member side by side, (in, K * hidden), for an input they share."""
        w = self.weights[0]
        k, d_in, d_out = w.shape
        return w.permute(1, 0, 2).reshape(d_in, k * d_out)

    def backward(
        self,
        grad: Tensor,
        inputs: list[Tensor],
        w_grads: list[Tensor],
        b_grads: list[Tensor],
        accumulate: bool = False,
    ) -> None:
        """Gradients of ``(grad * forward(x)).sum()`` for the weights and biases, without autograd.

        Takes ``grad`` (K, N) and the layer inputs a 3-D ``forward`` kept, and writes (or, with
        ``accumulate``, adds) into ``w_grads`` / ``b_grads``. These are the ops autograd runs for ``baddbmm``
        and ReLU, in its order, so the gradients are autograd's, bit for bit (no input gradient is computed).
        """
        g = grad.unsqueeze(-1)
        last = len(self.weights) - 1
        for i in range(last, -1, -1):
            if i < last:  # ReLU's backward, on its saved output (the next layer's input)
                g = torch.ops.aten.threshold_backward(g, inputs[i + 1], 0)
            gw = torch.bmm(inputs[i].transpose(1, 2), g)
            gb = g.sum(1, keepdim=True)  # the bias was broadcast over the rows
            if accumulate:
                w_grads[i].add_(gw)
                b_grads[i].add_(gb)
            else:
                w_grads[i].copy_(gw)
                b_grads[i].copy_(gb)
            if i > 0:
                g = torch.bmm(g, self.weights[i].detach().transpose(1, 2))


class RandomFourierPrior(nn.Module):
    """K fixed random smooth functions ``sqrt(2/F) * cos(x W_k + b_k) a_k``, unit variance, length scale ~1/gain.

    Much cheaper than a second MLP (one (in x F) matmul per member) and never trained.
    """

    w: Tensor
    b: Tensor
    a: Tensor

    def __init__(self, k: int, in_dim: int, n_features: int, gain: float, generator: torch.Generator) -> None:
        super().__init__()
        self.register_buffer("w", torch.randn(k, in_dim, n_features, generator=generator) * gain)
        self.register_buffer("b", torch.rand(k, 1, n_features, generator=generator) * 2 * math.pi)
        self.register_buffer(
            "a", torch.randn(k, n_features, 1, generator=generator) * math.sqrt(2.0 / n_features)
        )

    def side_by_side(self) -> Tensor:
        """Every member's feature weights side by side, (in, K * F), for an input they share."""
        k, d_in, f = self.w.shape
        return self.w.permute(1, 0, 2).reshape(d_in, k * f)

    def forward(self, x: Tensor, side_by_side: Tensor | None = None) -> Tensor:
        """The members' prior values, (K, N); ``side_by_side`` as ``EnsembleMLP.forward``'s."""
        if x.dim() == 2:  # shared input: one matmul against every member's features side by side
            k, _, f = self.w.shape
            wide = side_by_side if side_by_side is not None else self.side_by_side()
            z = (x @ wide).reshape(-1, k, f).transpose(0, 1)
            z = z + self.b if z.requires_grad else z.add_(self.b)
        else:
            z = torch.baddbmm(self.b, x, self.w)
        # z is this call's own tensor: add and cos in place unless autograd needs it (as EnsembleMLP.forward)
        return torch.bmm(z.cos() if z.requires_grad else z.cos_(), self.a).squeeze(-1)


class RewardModel(nn.Module):
    """Ensemble reward predictor in one of three per-step forms (see ``RewardNetConfig.form``).

    A window's predicted return, per member k, is ``sum_t m_t r_k(s_t, a_t, s'_t) + b_k``, with mask m and a
    learned per-member offset b_k that absorbs the label scale's constant and is never paid to the agent. In
    the potential form ``r_k = Phi_k(s') - Phi_k(s)``, so a window's sum telescopes and a step that changes
    nothing (a bump into a wall, standing still) earns exactly 0.
    """

    prior_scale: Tensor
    r_mean: Tensor
    r_std: Tensor
    phi_center: Tensor
    phi_std_floor: Tensor
    n_labels: Tensor

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Discrete | spaces.Box,
        config: RewardNetConfig | None = None,
        seed: int = 0,
        window_len: int = 10,
    ) -> None:
        super().__init__()
        self.config = config or RewardNetConfig()
        # The prior's per-step scale, so that a window return's prior std is about 0.2 label units whatever
        # the form: f(end) - f(start) for the potential form, a sum of W terms for the others.
        scale = self.config.prior_scale
        if scale is None:
            scale = 0.2 if self.config.form == "potential" else 0.2 / window_len
        self.register_buffer("prior_scale", torch.tensor(float(scale)))
        self.observation_space = observation_space
        self.action_space = action_space
        self.feat = Featurizer(observation_space, action_space)
        do, da = self.feat.obs_dim, self.feat.act_dim
        in_dim = {"potential": do, "free": do + da, "sas": 2 * do + da}[self.config.form]
        gen = torch.Generator().manual_seed(seed)
        self.net = EnsembleMLP(self.config.ensemble_size, in_dim, self.config.hidden, gen)
        # Randomised prior functions: a fixed, untrained random function per member keeps the members apart
        # where no label has pinned them down, so ensemble variance stays high on unlabelled states.
        self.prior = RandomFourierPrior(
            self.config.ensemble_size, in_dim, self.config.prior_features, self.config.prior_gain, gen
        )
        self.offset = nn.Parameter(torch.zeros(self.config.ensemble_size))
        # still_cost: per member, softplus(still_raw) is what a step that changes nothing costs (label units)
        self.still_raw = (
            nn.Parameter(torch.full((self.config.ensemble_size,), STILL_RAW_INIT))
            if self.config.still_cost
            else None
        )
        # Statistics of the ensemble-mean per-step reward on labelled steps, for the agent's normalised reward.
        self.register_buffer("r_mean", torch.zeros(()))
        self.register_buffer("r_std", torch.ones(()))
        # Per-member centre of Phi on labelled states (potential form), so ensemble spread of Phi is meaningful.
        self.register_buffer("phi_center", torch.zeros(self.config.ensemble_size))
        # The spread of Phi across members on labelled states below which optimism pays nothing (optimism_floor)
        self.register_buffer("phi_std_floor", torch.zeros(()))
        self.register_buffer("n_labels", torch.zeros((), dtype=torch.long))
        # calibration="affine": each labeller's map from the pooled window-return scale to their targets
        self.calibration: dict[str, tuple[float, float]] = {}
        # weigh_labellers: each labeller's variance about the model, as a share of the pooled one
        self.labeller_noise: dict[str, float] = {}

    def f(self, x: Tensor) -> Tensor:
        """The members' scalar function (Phi, or r): trained net plus scaled fixed prior; (K?, N, in) -> (K, N).

        Without autograd, large batches run in chunks of ``EVAL_CHUNK`` rows per torch thread (same values,
        see there): a thread's share of each op stays cache-sized, and each op's start-up across threads is
        paid once per thread-sized share.
        """
        n = x.shape[-2]
        chunk = EVAL_CHUNK * torch.get_num_threads()
        if n > chunk and not torch.is_grad_enabled():
            parts = torch.tensor_split(x, -(-n // chunk), dim=-2)  # balanced: no chunk below half
            # A shared input's side-by-side weights are laid out once, not once per chunk (the same values).
            wide = (self.net.first_weights(), self.prior.side_by_side()) if x.dim() == 2 else (None, None)
            return torch.cat([self._f(part, wide=wide) for part in parts], dim=-1)
        return self._f(x)

    def _f(
        self,
        x: Tensor,
        inputs: list[Tensor] | None = None,
        wide: tuple[Tensor | None, Tensor | None] = (None, None),
    ) -> Tensor:
        out = self.net(x, inputs, wide[0])
        if self.config.prior_scale != 0:
            if torch.is_grad_enabled():
                out = out + self.prior_scale * self.prior(x, wide[1])
            else:  # the same two roundings, without two temporaries
                out = out.add_(self.prior(x, wide[1]).mul_(self.prior_scale))
        return out

    @torch.no_grad()
    def restandardize(self, obs: np.ndarray, carry: bool = True) -> None:
        """Refits the observation standardisation on (N, obs_dim) labelled observations (unbounded spaces).

        With ``carry`` the first layer of every member and of its prior absorb the change, so each member
        computes the same function of the raw observation as before: a warm-started model keeps what it
        learned, and the fixed prior stays fixed, however the statistics move as labels arrive.
        """
        feat = self.feat
        old_center, old_half = feat.obs_center.clone(), feat.obs_half.clone()
        feat.fit(obs)
        if not carry or torch.equal(old_center, feat.obs_center) and torch.equal(old_half, feat.obs_half):
            return
        # z_old = (x - c_old) / h_old = z_new * ratio + shift
        ratio = feat.obs_half / old_half
        shift = (feat.obs_center - old_center) / old_half
        do, da = feat.obs_dim, feat.act_dim
        blocks = [slice(0, do)] if self.config.form != "sas" else [slice(0, do), slice(do + da, 2 * do + da)]
        for w, b in ((self.net.weights[0], self.net.biases[0]), (self.prior.w, self.prior.b)):
            for block in blocks:
                rows = w[:, block, :]  # (K, obs_dim, out)
                b += torch.einsum("d,kdo->ko", shift, rows)[:, None, :]
                w[:, block, :] = rows * ratio[None, :, None]

    @property
    def trained(self) -> bool:
        """True once the model has been fit on at least one label."""
        return int(self.n_labels) > 0

    # --- per-step and per-window forwards on raw tensors -------------------------------------------------
    def still_cost(self) -> Tensor | None:
        """Per member, the cost of a step that changes nothing, (K,) in label units; None without ``still_cost``."""
        return None if self.still_raw is None else nn.functional.softplus(self.still_raw)

    def step_rewards(self, obs: Tensor, actions: Tensor, next_obs: Tensor) -> Tensor:
        """Per-member per-step reward: obs (K?, N, obs_dim) raw -> (K, N)."""
        if self.config.form == "potential":
            r = self.f_of(next_obs) - self.f_of(obs)
            cost = self.still_cost()
            return r if cost is None else r - cost[:, None] * still_steps(obs, next_obs).to(r.dtype)
        return self.f(self.step_inputs(obs, actions, next_obs))

    def step_inputs(self, obs: Tensor, actions: Tensor, next_obs: Tensor) -> Tensor:
        """Free forms: the net's input for each step, (..., obs_dim) raw -> (..., in_dim)."""
        fo = self.feat.obs(obs)
        fa = self.feat.act(actions, tuple(obs.shape[:-1]))
        if self.config.form == "free":
            return torch.cat([fo, fa], dim=-1)
        return torch.cat([fo, fa, self.feat.obs(next_obs)], dim=-1)

    def window_returns(self, obs: Tensor, actions: Tensor, next_obs: Tensor, mask: Tensor) -> Tensor:
        """Per-member window return in label units.

        In the potential form the masked sum telescopes to ``Phi(last next_obs) - Phi(first obs)`` (windows
        are contiguous: ``next_obs[t] == obs[t + 1]``), so only two states per window are evaluated.

        Args:
            obs, next_obs: (B, W, obs_dim) or (K, B, W, obs_dim) raw.
            actions: (B, W, ...) or (K, B, W, ...).
            mask: (B, W) or (K, B, W) bool, real steps first.
        Returns:
            (K, B).
        """
        lead = obs.shape[:-2]
        w = obs.shape[-2]
        if self.config.form == "potential":
            still = (still_steps(obs, next_obs) & mask.bool()).sum(-1) if self.still_raw is not None else None
            return self.endpoint_returns(*window_endpoints(obs, next_obs, mask), still)
        flat = (*lead[:-1], lead[-1] * w)
        r = self.step_rewards(obs.reshape(*flat, -1), actions.reshape(*flat, -1), next_obs.reshape(*flat, -1))
        r = r.reshape(self.config.ensemble_size, lead[-1], w)
        return (r * mask.float()).sum(-1) + self.offset[:, None]

    def endpoint_returns(self, start: Tensor, end: Tensor, still: Tensor | None = None) -> Tensor:
        """Potential form: per-member window return from its first and last states, (..., obs_dim) -> (K, ...),
        less the cost of its ``still`` steps (counts, (...,)) where the model learns ``still_cost``."""
        ret = self.f(self.feat.obs(end)) - self.f(self.feat.obs(start)) + self.offset[:, None]
        cost = self.still_cost()
        if cost is None:
            return ret
        if still is None:
            raise ValueError("this model learns still_cost: pass each window's count of still steps")
        return ret - cost[:, None] * still.to(ret.dtype)

    # --- numpy conveniences --------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_windows(self, batch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Ensemble mean and variance of each window's return, (B,) each, in label units (variance: units^2)."""
        t = _to_tensors(batch)
        ret = self.window_returns(t["obs"], t["actions"], t["next_obs"], t["mask"])
        return ret.mean(0).numpy(), ret.var(0, unbiased=False).numpy()

    @torch.no_grad()
    def predict_steps(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ensemble mean and variance of the per-step reward, (N,) each, in label units."""
        r = self.step_rewards(*_as_tensors(obs, actions, next_obs))
        return r.mean(0).numpy(), r.var(0, unbiased=False).numpy()

    @torch.no_grad()
    def agent_reward(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        normalize: bool = True,
        optimism: float = 0.0,
    ) -> np.ndarray:
        """The per-step reward the agent is paid (before ``reward_scale``), (N,) float32.

        Potential form: divided by the per-step std on labelled data, never shifted (a shift would pay the
        agent for every step it stays out of the goal). Free forms: centred and divided by the std. Zero until
        the model has seen a label.
        """
        if not self.trained:
            return np.zeros(len(obs), dtype=np.float32)
        o, a, n = _as_tensors(obs, actions, next_obs)
        if self.config.form == "potential":
            phi_o = self._phi_of(o, optimism)
            # Rows of one trajectory in order (a replay buffer, env by env) share states: next_obs[i] is
            # obs[i + 1], whose Phi is already known. Only the other next states are evaluated.
            chained = torch.zeros(len(o), dtype=torch.bool)
            if len(o) > 1:
                chained[:-1] = (n[:-1] == o[1:]).all(-1)
            phi_n = torch.empty_like(phi_o)
            phi_n[:-1][chained[:-1]] = phi_o[1:][chained[:-1]]
            if (~chained).any():
                phi_n[~chained] = self._phi(self.feat.obs(n[~chained]), optimism)
            scale = self.r_std if normalize else torch.ones(())
            r = phi_n - phi_o
            cost = self.still_cost()
            if cost is not None:  # the ensemble mean of -c on every step that changes nothing
                r = r - cost.mean() * still_steps(o, n).to(r.dtype)
            return (r / scale).numpy().astype(np.float32)
        r = self.step_rewards(o, a, n).mean(0)
        if normalize:
            r = (r - self.r_mean) / self.r_std
        return r.numpy().astype(np.float32)

    def f_of(self, raw: Tensor) -> Tensor:
        """``f`` of raw observations, (K?, N, obs_dim) -> (K, N); without autograd, the members run once per
        distinct row of an (N, obs_dim) batch whose rows repeat.

        The members' values are spread back to every row, so the result is the same, bit for bit, as
        evaluating every row (a row's value does not depend on its batch).
        """
        f, inverse = self._f_distinct(raw)
        return f if inverse is None else f[:, inverse]

    def _f_distinct(self, raw: Tensor) -> tuple[Tensor, Tensor | None]:
        """``f`` of the distinct rows of ``raw`` and the index spreading them back to every row (``f_of``), or
        of every row and None where rows do not repeat enough to pay (or autograd is on)."""
        distinct = None if torch.is_grad_enabled() else _distinct(raw)
        if distinct is None:
            return self.f(self.feat.obs(raw)), None
        first, inverse = distinct
        return self.f(self.feat.obs(raw[first])), inverse

    def _phi_of(self, raw: Tensor, optimism: float) -> Tensor:
        """``_phi`` of raw observations (N, obs_dim); the members and the spread across them run once per
        distinct row of a batch whose rows repeat (as ``f_of``), with the same values."""
        return self._phi_stats(*self._f_distinct(raw), optimism=optimism)

    def _phi(self, feats: Tensor, optimism: float) -> Tensor:
        """The potential paid to the agent, ensemble mean (+ optimism * std) of Phi; (N, in) -> (N,)."""
        return self._phi_stats(self.f(feats), optimism=optimism)

    def _phi_stats(self, f: Tensor, inverse: Tensor | None = None, *, optimism: float) -> Tensor:
        """Ensemble mean (+ optimism * std) of Phi from the members' values ``f`` (K, M), for every row, or
        for the rows ``inverse`` spreads ``f``'s columns to (``_f_distinct``).

        torch's std over the members gives a column the same bits whatever the batch's width, so it is taken
        before the spread, which spares most of its time (some 25 ns an entry); the mean's rounding moves
        with the width, so it is taken after (and costs little).
        """
        phi = f - self.phi_center[:, None]
        out = (phi if inverse is None else phi[:, inverse]).mean(0)
        if optimism:
            std = phi.std(0, unbiased=False)
            if self.config.optimism_floor:
                std = (std - self.phi_std_floor).clamp_min_(0.0)
            out = out + optimism * (std if inverse is None else std[inverse])
        return out

    # --- persistence ---------------------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        """Writes weights, config and spaces atomically (temp file + rename), loadable with ``load``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "config": asdict(self.config),
            "observation_space": space_to_dict(self.observation_space),
            "action_space": space_to_dict(self.action_space),
            "state_dict": self.state_dict(),
            "label_scale": "target = (score - 5.5) / 4.5",
            "calibration": {name: list(ab) for name, ab in self.calibration.items()},
            "labeller_noise": dict(self.labeller_noise),
        }
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(payload, f)
                f.flush()
                os.fsync(f.fileno())
            crash_point("rp_save")
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> RewardModel:
        """Loads a model written by ``save``; raises FileNotFoundError with the path when it is missing."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"no reward model at {path}: pass the rp.pt a run wrote (runs/<name>/rp.pt)"
            )
        payload = torch.load(path, map_location="cpu", weights_only=True)
        cfg = payload["config"]
        cfg["hidden"] = tuple(cfg["hidden"])
        model = cls(
            _space_from_dict(payload["observation_space"]),
            _space_from_dict(payload["action_space"]),
            RewardNetConfig(**cfg),
        )
        state = payload["state_dict"]
        state.setdefault("phi_std_floor", torch.zeros(()))  # written before the model kept it
        model.load_state_dict(state)
        model.calibration = {
            name: (float(a), float(b)) for name, (a, b) in payload.get("calibration", {}).items()
        }
        model.labeller_noise = {name: float(v) for name, v in payload.get("labeller_noise", {}).items()}
        return model


@functools.lru_cache(maxsize=16)
def _projection(dim: int) -> np.ndarray:
    """The fixed random direction ``_distinct`` keys rows by (read-only, shared)."""
    v = np.random.default_rng(0).standard_normal(dim)
    v.flags.writeable = False
    return v


def _distinct(x: Tensor) -> tuple[Tensor, Tensor] | None:
    """(first, inverse) with ``x[first][inverse] == x`` when x's rows repeat enough to pay, else None.

    Gridworld rollouts revisit a few hundred cells thousands of times; continuous states almost never repeat,
    and there this costs one sort of N keys. Rows are keyed by a fixed random projection and the result is
    checked, so two rows that share a key only cost the shortcut, never a wrong value.
    """
    n = len(x)
    if n < 2 * MIN_DISTINCT or x.dim() != 2:
        return None
    key = x.double().numpy() @ _projection(x.shape[1])
    _, first_np, inverse_np = np.unique(key, return_index=True, return_inverse=True)
    if not MIN_DISTINCT <= len(first_np) <= n // 2:
        return None
    first, inverse = torch.as_tensor(first_np), torch.as_tensor(inverse_np.reshape(-1))
    if not torch.equal(x[first][inverse], x):
        return None
    return first, inverse


def still_steps(obs: Tensor, next_obs: Tensor) -> Tensor:
    """Which steps change nothing (``next_obs == obs`` in every entry): (..., d) -> (...,) bool."""
    return (next_obs == obs).all(-1)


def window_endpoints(obs: Tensor, next_obs: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """First observation and last real next observation of each window: (..., W, d) -> two (..., d)."""
    lead = obs.shape[:-2]
    last = (mask.long().sum(-1) - 1).clamp_min(0)
    idx = last[..., None, None].expand(*lead, 1, next_obs.shape[-1])
    return obs[..., 0, :], torch.gather(next_obs, -2, idx).squeeze(-2)


def _as_tensors(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    return (
        torch.as_tensor(np.asarray(obs, dtype=np.float32)),
        torch.as_tensor(np.asarray(actions)),
        torch.as_tensor(np.asarray(next_obs, dtype=np.float32)),
    )


def _to_tensors(batch: dict[str, np.ndarray]) -> dict[str, Tensor]:
    o, a, n = _as_tensors(batch["obs"], batch["actions"], batch["next_obs"])
    return {"obs": o, "actions": a, "next_obs": n, "mask": torch.as_tensor(batch["mask"])}


def space_to_dict(space: spaces.Space[Any]) -> dict[str, Any]:
    if isinstance(space, spaces.Discrete):
        return {"type": "discrete", "n": int(space.n)}
    assert isinstance(space, spaces.Box)
    return {"type": "box", "low": space.low.tolist(), "high": space.high.tolist(), "dtype": str(space.dtype)}


def _space_from_dict(d: dict[str, Any]) -> Any:
    if d["type"] == "discrete":
        return spaces.Discrete(d["n"])
    return spaces.Box(np.array(d["low"]), np.array(d["high"]), dtype=np.dtype(d["dtype"]))
