"""The reward predictor: an ensemble of per-step nets whose sum over a window is regressed onto its score.

All members run in one batched forward (weights of shape (K, in, out)), so the ensemble costs about one net.
Image observations go through a small convolutional trunk per member (``EnsembleCNN``, grouped convolutions
over the K members) in front of the same MLP head; inside the model an observation is always one flat row,
(..., obs_dim) with ``obs_dim`` the product of the space's shape, and the CNN reshapes its rows to images.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space_channels_first
from torch import nn
from torch.nn import functional as F  # noqa: N812

from rp_callback.config import RewardNetConfig, Trunk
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
# The CNN trunk: output channels of its three conv layers and the width of the feature vector it hands the
# MLP head. Kernels and strides are Nature CNN's (8/4, 4/2, 3/1) for images of 36x36 and up, else 3/1, 3/2,
# 3/2 (a 30x30 map keeps a 6x6 grid); images need MIN_IMAGE pixels a side.
CNN_CHANNELS = (8, 16, 16)
CNN_FEATURES = 64
MIN_IMAGE = 9
# Rows per torch thread in one CNN forward without autograd (a row is a whole image, see EVAL_CHUNK).
CNN_EVAL_CHUNK = 64
# The CNN's prior reads the image blurred and pooled to at most this many cells a side (CnnPrior), scaled
# to this spread over the first labelled observations. A flat four-rooms observation in [-1, 1] moves a
# tenth of its spread (0.77) in a step; the pooled 60x60 picture a fifth of its own: at a third, one step
# moves either by about 0.07, so the two priors are alike at the prior's length scale, 1 / prior_gain.
PRIOR_GRID = 10
PRIOR_SPREAD = 1 / 3


@dataclass(frozen=True)
class ImageLayout:
    """Where an image observation's axes are: (C, H, W) channel first, or (H, W, C) channel last.

    SB3's rule (``is_image_space_channels_first``): channel first when the first axis is the smallest.
    After ``VecTransposeImage`` images are channel first; ``VecFrameStack`` stacks frames on the channel axis.
    """

    channels: int
    height: int
    width: int
    channels_last: bool

    @property
    def size(self) -> int:
        """Entries of one image."""
        return self.channels * self.height * self.width


def image_layout(observation_space: spaces.Space[Any]) -> ImageLayout | None:
    """The layout of a 3-D Box observation (uint8 or float), None for any other space."""
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
        return None
    shape = tuple(int(n) for n in observation_space.shape)
    if is_image_space_channels_first(observation_space):
        return ImageLayout(shape[0], shape[1], shape[2], channels_last=False)
    return ImageLayout(shape[2], shape[0], shape[1], channels_last=True)


def resolve_trunk(trunk: str, observation_space: spaces.Space[Any]) -> Literal["mlp", "cnn"]:
    """The trunk a model of this space gets: ``"auto"`` is the CNN for images and the MLP otherwise."""
    if trunk not in ("auto", "mlp", "cnn"):
        raise ValueError(f"trunk must be 'auto', 'mlp' or 'cnn', got {trunk!r}")
    if trunk == "auto":
        return "cnn" if image_layout(observation_space) is not None else "mlp"
    return "cnn" if trunk == "cnn" else "mlp"


def check_spaces(
    observation_space: spaces.Space[Any], action_space: spaces.Space[Any], trunk: Trunk = "auto"
) -> None:
    """Raises a ValueError that says what to change when the reward model cannot take these spaces.

    It takes one Box observation, a flat vector (an MLP) or an image of shape (H, W, C) or (C, H, W), uint8
    or float (the CNN trunk, or with ``trunk="mlp"`` an MLP over the flattened pixels), and Discrete or
    bounded Box actions.
    """
    if isinstance(observation_space, spaces.Dict) and {"achieved_goal", "desired_goal"} <= set(
        observation_space.spaces
    ):
        raise ValueError(
            "goal-conditioned Dict observations (achieved_goal/desired_goal, as HER uses) are not supported: "
            "the reward model takes one flat Box observation, and flattening the env would break HER's goal "
            "relabelling; train without HerReplayBuffer on a flat observation, or use the env's own reward"
        )
    if isinstance(observation_space, (spaces.Dict, spaces.Tuple)) and any(
        isinstance(sub, spaces.Box) and len(sub.shape) > 1
        for sub in (
            observation_space.spaces.values()
            if isinstance(observation_space, spaces.Dict)
            else observation_space.spaces
        )
    ):
        raise ValueError(
            f"{type(observation_space).__name__} observations with images (MultiInputPolicy) are not "
            "supported: the reward model takes one Box observation, a flat vector or an image; keep the "
            "image alone (a wrapper returning obs['image'], say) or flatten the rest into a vector"
        )
    if not isinstance(observation_space, spaces.Box):
        raise ValueError(
            f"the reward model needs a Box observation space, got {type(observation_space).__name__}; "
            "flatten Dict/Tuple observations (gymnasium.wrappers.FlattenObservation) first, for an agent "
            "that does not need the Dict itself"
        )
    shape = observation_space.shape
    if len(shape) not in (1, 3):
        raise ValueError(
            f"the reward model takes flat observations or images of shape (H, W, C) or (C, H, W), got shape "
            f"{shape}; give a 2-D picture a channel axis (gymnasium.wrappers.ReshapeObservation to (H, W, 1)) "
            "or wrap the env so it returns a 1-D feature vector (e.g. gymnasium.wrappers.FlattenObservation)"
        )
    chosen = resolve_trunk(trunk, observation_space)
    layout = image_layout(observation_space)
    if chosen == "cnn" and layout is None:
        raise ValueError(
            f"trunk='cnn' needs image observations, of shape (H, W, C) or (C, H, W); got shape {shape}: use "
            "trunk='mlp' (or 'auto') for a flat observation"
        )
    if chosen == "cnn" and layout is not None and min(layout.height, layout.width) < MIN_IMAGE:
        raise ValueError(
            f"the CNN trunk needs images of at least {MIN_IMAGE}x{MIN_IMAGE} pixels, got {layout.height}x"
            f"{layout.width} (shape {shape}, channels {'last' if layout.channels_last else 'first'}); "
            "give it larger pictures, pass trunk='mlp' for an MLP over the flattened pixels, or wrap the env "
            "so it returns a 1-D feature vector (e.g. gymnasium.wrappers.FlattenObservation)"
        )
    if not isinstance(action_space, (spaces.Discrete, spaces.Box)):
        raise ValueError(f"the reward model takes Discrete or Box actions, got {type(action_space).__name__}")
    if isinstance(action_space, spaces.Box) and not np.all(
        np.isfinite(action_space.low) & np.isfinite(action_space.high)
    ):
        raise ValueError("Box actions need finite bounds so the reward model can scale them to [-1, 1]")


class Featurizer(nn.Module):
    """Maps raw observations and actions to the net's inputs.

    Flat observations with finite Box bounds are scaled to [-1, 1]; others are standardised with statistics
    fitted on the labelled data (``fit``). Images (``image_layout``), flattened to one row each, are scaled
    to [0, 1] by their Box bounds where finite (uint8 0..255: ``x / 255``, as SB3 does) and taken as they are
    elsewhere, never fitted. Discrete actions become one-hot; Box actions are scaled to [-1, 1].
    """

    bounded: Tensor
    obs_center: Tensor
    obs_half: Tensor
    act_center: Tensor
    act_half: Tensor

    def __init__(self, observation_space: spaces.Box, action_space: spaces.Discrete | spaces.Box) -> None:
        super().__init__()
        check_spaces(observation_space, action_space, trunk="mlp")
        low = observation_space.low.astype(np.float64)
        high = observation_space.high.astype(np.float64)
        self.image = image_layout(observation_space)
        if (
            self.image is not None
        ):  # (x - low) / (high - low) where finite, per pixel; "bounded": never fitted
            finite = np.isfinite(low) & np.isfinite(high)
            bounded = True
            center = np.where(finite, low, 0.0).reshape(-1)
            half = np.where(finite, np.maximum(high - low, 1e-6), 1.0).reshape(-1)
            low = low.reshape(-1)
        else:
            bounded = bool(np.all(np.isfinite(low) & np.isfinite(high) & (high - low < 1e6)))
            center = (high + low) / 2 if bounded else np.zeros_like(low)
            half = np.maximum((high - low) / 2, 1e-6) if bounded else np.ones_like(low)
        self.obs_dim = int(low.shape[0])
        self.register_buffer("bounded", torch.tensor(bounded))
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
        """Fits standardisation statistics on (N, obs_dim) observations; no-op for bounded spaces and images."""
        if bool(self.bounded) or len(obs) < 2:
            return
        self.obs_center.copy_(torch.as_tensor(obs.mean(axis=0), dtype=torch.float32))
        self.obs_half.copy_(torch.as_tensor(np.maximum(obs.std(axis=0), 1e-3), dtype=torch.float32))

    def obs(self, obs: Tensor) -> Tensor:
        """(..., obs_dim) raw (float, or uint8 images) -> (..., obs_dim) scaled, float32."""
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


def conv_geometry(height: int, width: int) -> tuple[tuple[int, int], ...]:
    """(kernel, stride) of each conv layer of the CNN trunk for images of this size (see ``CNN_CHANNELS``)."""
    if min(height, width) >= 36:
        return ((8, 4), (4, 2), (3, 1))
    return ((3, 1), (3, 2), (3, 2))


def split_images(x: Tensor, image: ImageLayout, form: str, act_dim: int) -> tuple[Tensor, Tensor | None]:
    """A net input row (``RewardModel.step_inputs``' layout, (..., in)) as channel-first images and actions.

    Returns images (..., C', H, W), the observation's channels (C' = C) or, in the "sas" form, the
    observation's and the next observation's stacked (C' = 2C), and the scaled actions (..., act_dim), or
    None in the potential form.
    """
    d = image.size
    if form == "potential":
        return to_images(x, image), None
    act = x[..., d : d + act_dim]
    if form == "free":
        return to_images(x[..., :d], image), act
    return torch.cat([to_images(x[..., :d], image), to_images(x[..., d + act_dim :], image)], dim=-3), act


def to_images(flat: Tensor, image: ImageLayout) -> Tensor:
    """Flat observation rows (..., C*H*W) in the space's own layout -> channel-first images (..., C, H, W)."""
    lead = flat.shape[:-1]
    if image.channels_last:
        return flat.reshape(*lead, image.height, image.width, image.channels).movedim(-1, -3)
    return flat.reshape(*lead, image.channels, image.height, image.width)


class EnsembleCNN(nn.Module):
    """K independent conv nets with scalar output: per member three conv layers and a linear layer to a
    feature vector, then (with the actions in the free forms) an MLP head like ``EnsembleMLP``'s.

    The linear layer reads the last conv layer's map and, per channel, where in the picture it fires: the
    map's spatial softmax, its expected (row, column) in [-1, 1] (a keypoint, as in Levine et al.'s deep
    spatial autoencoders). A score that depends on where something is (an agent a few cells from a goal)
    is then a smooth function of a few coordinates, learnt from some hundred windows, where the map alone
    gives every place its own weights (on four rooms from pixels, 200 scored random walks: 0.65 correlation
    with the truth on new windows against 0.15 without the keypoints, where the vector MLP gets 0.8).

    The members' conv layers run as one grouped convolution each (``groups=K``; an input shared by every
    member meets all K members' filters in one plain convolution), their linear layers as one batched
    matmul. Inputs are flat rows in ``RewardModel.step_inputs``' layout, images scaled; ``forward`` takes
    (K, N, in) or (N, in) (shared by all members) and returns (K, N).

    ``weights`` and ``biases`` hold every layer's, convolutions first, so a fit treats this net as it treats
    ``EnsembleMLP`` (``rp_callback.trainer``); ``backward`` is autograd's, over the graph a ``forward`` given
    ``inputs`` kept.
    """

    rows: Tensor
    cols: Tensor

    def __init__(
        self,
        k: int,
        image: ImageLayout,
        form: str,
        act_dim: int,
        hidden: tuple[int, ...],
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.k, self.image, self.form, self.act_dim = k, image, form, act_dim
        self.geometry = conv_geometry(image.height, image.width)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        c_in = image.channels * (2 if form == "sas" else 1)
        h, w = image.height, image.width
        for c_out, (kernel, stride) in zip(CNN_CHANNELS, self.geometry, strict=True):
            bound = 1.0 / math.sqrt(c_in * kernel * kernel)
            self.weights.append(
                nn.Parameter(
                    (torch.rand(k * c_out, c_in, kernel, kernel, generator=generator) * 2 - 1) * bound
                )
            )
            self.biases.append(nn.Parameter((torch.rand(k * c_out, generator=generator) * 2 - 1) * bound))
            c_in, h, w = c_out, (h - kernel) // stride + 1, (w - kernel) // stride + 1
        self.n_conv = len(CNN_CHANNELS)
        self.register_buffer("rows", torch.linspace(-1.0, 1.0, h))
        self.register_buffer("cols", torch.linspace(-1.0, 1.0, w))
        extra = act_dim if form != "potential" else 0
        dims = [c_in * h * w + 2 * c_in, CNN_FEATURES, CNN_FEATURES + extra, *hidden, 1]
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            if i == 1:  # the actions join the features between the linear layer and the head: no layer
                continue
            bound = 1.0 / math.sqrt(a)
            self.weights.append(nn.Parameter((torch.rand(k, a, b, generator=generator) * 2 - 1) * bound))
            self.biases.append(nn.Parameter((torch.rand(k, 1, b, generator=generator) * 2 - 1) * bound))

    def forward(
        self, x: Tensor, inputs: list[Tensor] | None = None, side_by_side: Tensor | None = None
    ) -> Tensor:
        """The members' outputs, (K, N); ``inputs``, if given, receives the graph ``backward`` needs (the
        forward then runs with autograd, whatever the grad mode). ``side_by_side`` is not used (it is
        ``EnsembleMLP``'s)."""
        if inputs is None:
            return self._forward(x)
        with torch.enable_grad():
            out = self._forward(x)
        inputs.append(out)
        return out.detach().clone()

    def _forward(self, x: Tensor) -> Tensor:
        k = self.k
        inplace = not torch.is_grad_enabled()
        img, act = split_images(x, self.image, self.form, self.act_dim)
        shared = x.dim() == 2
        h = (
            img if shared else img.transpose(0, 1).reshape(img.shape[1], -1, *img.shape[-2:])
        )  # (N, K*C', H, W)
        for i, (_, stride) in enumerate(self.geometry):
            groups = 1 if shared and i == 0 else k  # a shared image meets every member's filters at once
            h = F.conv2d(h, self.weights[i], self.biases[i], stride=stride, groups=groups)
            h = h.relu_() if inplace else torch.relu(h)
        n, c, hh, ww = h.shape
        p = torch.softmax(h.reshape(n, c, hh * ww), dim=-1).reshape(n, c, hh, ww)
        keypoints = torch.cat(
            [p.sum(3) @ self.rows, p.sum(2) @ self.cols], dim=-1
        )  # (N, K*C) each, side by side
        # (K, N, each member's last conv map, then its keypoints' rows and columns)
        h = torch.cat(
            [h.reshape(n, k, -1), keypoints.reshape(n, 2, k, -1).transpose(1, 2).reshape(n, k, -1)], -1
        )
        h = torch.baddbmm(self.biases[self.n_conv], h.transpose(0, 1), self.weights[self.n_conv])
        h = h.relu_() if inplace else torch.relu(h)
        if act is not None:
            h = torch.cat([h, act.expand(k, *act.shape) if shared else act], dim=-1)
        last = len(self.weights) - 1
        for i in range(self.n_conv + 1, last + 1):
            h = torch.baddbmm(self.biases[i], h, self.weights[i])
            if i < last:
                h = h.relu_() if inplace else torch.relu(h)
        return h.squeeze(-1)

    def backward(
        self,
        grad: Tensor,
        inputs: list[Tensor],
        w_grads: list[Tensor],
        b_grads: list[Tensor],
        accumulate: bool = False,
    ) -> None:
        """Gradients of ``(grad * forward(x)).sum()`` for the weights and biases, ``EnsembleMLP.backward``'s
        contract: ``grad`` (K, N) and the ``inputs`` a ``forward`` kept; written (or, with ``accumulate``,
        added) into ``w_grads`` / ``b_grads``."""
        params = [*self.weights, *self.biases]
        grads = torch.autograd.grad(inputs[0], params, grad_outputs=grad)
        for dst, g in zip([*w_grads, *b_grads], grads, strict=True):
            if accumulate:
                dst.add_(g)
            else:
                dst.copy_(g)


class CnnPrior(nn.Module):
    """The CNN model's random prior functions: ``RandomFourierPrior`` over the images blurred and pooled.

    Each image (both, stacked, in the "sas" form) is pooled to at most ``PRIOR_GRID`` cells a side after a
    Gaussian blur a pooled cell wide, so a picture whose content moves a little moves the prior's input a
    little: the prior is a smooth random function of where things are in the picture, as the MLP's is of a
    flat observation (a random conv net's features would make it one random value per picture). The pooled
    picture is centred and scaled once, on the first labelled observations (``fit``), to a spread of
    ``PRIOR_SPREAD``, and the prior stays the same function from then on. The actions (free forms) join the
    pooled picture. Fixed, never trained: buffers only.
    """

    center: Tensor
    scale: Tensor
    fitted: Tensor
    kernel_rows: Tensor
    kernel_cols: Tensor

    def __init__(
        self,
        k: int,
        image: ImageLayout,
        form: str,
        act_dim: int,
        n_features: int,
        gain: float,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.image, self.form, self.act_dim = image, form, act_dim
        self.grid = (min(PRIOR_GRID, image.height), min(PRIOR_GRID, image.width))
        # First averaged by whole pixels down to about twice the grid, then blurred, then pooled to the grid.
        self.factor = (max(1, image.height // (2 * self.grid[0])), max(1, image.width // (2 * self.grid[1])))
        fine = (image.height // self.factor[0], image.width // self.factor[1])
        channels = image.channels * (2 if form == "sas" else 1)
        self.pooled_dim = channels * self.grid[0] * self.grid[1]
        for name, n, g in (("kernel_rows", fine[0], self.grid[0]), ("kernel_cols", fine[1], self.grid[1])):
            sigma = n / g  # a pooled cell, in the fine pixels
            t = torch.arange(-math.ceil(3 * sigma), math.ceil(3 * sigma) + 1, dtype=torch.float32)
            kernel = torch.exp(-(t**2) / (2 * sigma**2))
            self.register_buffer(name, kernel / kernel.sum())
        self.register_buffer("center", torch.zeros(self.pooled_dim))
        self.register_buffer("scale", torch.ones(()))
        self.register_buffer("fitted", torch.tensor(False))
        extra = act_dim if form != "potential" else 0
        self.rff = RandomFourierPrior(k, self.pooled_dim + extra, n_features, gain, generator)

    def pooled(self, img: Tensor) -> Tensor:
        """(..., C', H, W) scaled images -> (..., pooled_dim), blurred and pooled (before centring)."""
        lead, c = img.shape[:-3], img.shape[-3]
        h = img.reshape(-1, c, *img.shape[-2:])
        if self.factor != (1, 1):
            h = F.avg_pool2d(h, self.factor)
        kr, kc = self.kernel_rows, self.kernel_cols
        h = F.conv2d(h, kr.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(len(kr) // 2, 0), groups=c)
        h = F.conv2d(h, kc.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, len(kc) // 2), groups=c)
        return F.adaptive_avg_pool2d(h, self.grid).reshape(*lead, -1)

    def inputs(self, x: Tensor) -> Tensor:
        """The Fourier features' input for net input rows x, (..., in) -> (..., pooled_dim [+ act_dim])."""
        img, act = split_images(x, self.image, self.form, self.act_dim)
        z = (self.pooled(img) - self.center) * self.scale
        return z if act is None else torch.cat([z, act], dim=-1)

    @torch.no_grad()
    def fit(self, obs: Tensor) -> None:
        """Centres and scales the pooled pictures on scaled observations (N, obs_dim), once: later calls do
        nothing. In the "sas" form both stacked pictures get the observations' centre, and the scale is the
        pair's."""
        if bool(self.fitted) or len(obs) < 2:
            return
        z = self.pooled(to_images(obs, self.image))
        center = z.mean(0)
        pictures = 2 if self.form == "sas" else 1
        spread = float((z - center).pow(2).sum(-1).mean().mul(pictures).sqrt())
        if spread <= 0:  # every picture alike: nothing to scale by yet
            return
        self.center.copy_(center.repeat(pictures))
        self.scale.fill_(PRIOR_SPREAD / spread)
        self.fitted.fill_(True)

    def forward(self, x: Tensor, side_by_side: Tensor | None = None) -> Tensor:
        """The members' prior values, (K, N), for (N, in) or (K, N, in) rows (``side_by_side``: not used)."""
        return self.rff(self.inputs(x))


class RewardModel(nn.Module):
    """Ensemble reward predictor in one of three per-step forms (see ``RewardNetConfig.form``).

    A window's predicted return, per member k, is ``sum_t m_t r_k(s_t, a_t, s'_t) + b_k``, with mask m and a
    learned per-member offset b_k that absorbs the label scale's constant and is never paid to the agent. In
    the potential form ``r_k = Phi_k(s') - Phi_k(s)``, so a window's sum telescopes and a step that changes
    nothing (a bump into a wall, standing still) earns exactly 0.

    ``trunk``: what reads the observation, ``"mlp"`` (the flat observation is the MLP's input), ``"cnn"``
    (images: ``EnsembleCNN`` and ``CnnPrior``) or ``"auto"``, the CNN for image spaces and the MLP otherwise.
    Observations may be given flat, (..., obs_dim), or in the space's shape, (..., *shape): the numpy
    conveniences and the per-step and per-window forwards flatten images, and uint8 images stay uint8 until
    they are scaled.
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
        trunk: Trunk | None = None,
    ) -> None:
        super().__init__()
        self.config = config or RewardNetConfig()
        trunk = self.config.trunk if trunk is None else trunk
        check_spaces(observation_space, action_space, trunk)
        self.trunk = resolve_trunk(trunk, observation_space)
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
        k = self.config.ensemble_size
        self.net: EnsembleMLP | EnsembleCNN
        self.prior: RandomFourierPrior | CnnPrior
        # Randomised prior functions: a fixed, untrained random function per member keeps the members apart
        # where no label has pinned them down, so ensemble variance stays high on unlabelled states.
        if self.trunk == "cnn":
            assert self.feat.image is not None
            image, form = self.feat.image, self.config.form
            self.net = EnsembleCNN(k, image, form, da, self.config.hidden, gen)
            self.prior = CnnPrior(k, image, form, da, self.config.prior_features, self.config.prior_gain, gen)
        else:
            self.net = EnsembleMLP(k, in_dim, self.config.hidden, gen)
            self.prior = RandomFourierPrior(
                k, in_dim, self.config.prior_features, self.config.prior_gain, gen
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
        if isinstance(self.net, EnsembleCNN):  # an image a row: smaller chunks, nothing laid out side by side
            chunk = CNN_EVAL_CHUNK * torch.get_num_threads()
            if n > chunk and not torch.is_grad_enabled():
                return torch.cat(
                    [self._f(part) for part in torch.tensor_split(x, -(-n // chunk), dim=-2)], -1
                )
            return self._f(x)
        chunk = EVAL_CHUNK * torch.get_num_threads()
        if n > chunk and not torch.is_grad_enabled():
            parts = torch.tensor_split(x, -(-n // chunk), dim=-2)  # balanced: no chunk below half
            # A shared input's side-by-side weights are laid out once, not once per chunk (the same values).
            assert isinstance(self.prior, RandomFourierPrior)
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
        learned, and the fixed prior stays fixed, however the statistics move as labels arrive. Images are
        never standardised; the CNN's prior centres and scales its input on the first observations it is
        given (``CnnPrior.fit``) and keeps them.
        """
        if isinstance(self.prior, CnnPrior):
            if not bool(self.prior.fitted) and len(obs) >= 2:
                sample = np.asarray(obs)[:: max(1, len(obs) // 1024)]  # a thousand observations place it
                self.prior.fit(self.feat.obs(_flat_rows(sample, 1)))
            return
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
        assert isinstance(self.prior, RandomFourierPrior)
        for w, b in ((self.net.weights[0], self.net.biases[0]), (self.prior.w, self.prior.b)):
            for block in blocks:
                rows = w[:, block, :]  # (K, obs_dim, out)
                b += torch.einsum("d,kdo->ko", shift, rows)[:, None, :]
                w[:, block, :] = rows * ratio[None, :, None]

    def _flat(self, obs: Tensor, inner: int) -> Tensor:
        """Image observations in the space's shape -> flat rows; ``inner`` axes (step, window) come before
        the observation after an optional member axis. Flat ones are returned as they are."""
        shape = tuple(self.observation_space.shape)
        if tuple(obs.shape[-len(shape) :]) == shape and obs.dim() - len(shape) in (inner, inner + 1):
            return obs.reshape(*obs.shape[: obs.dim() - len(shape)], -1)
        return obs

    @property
    def trained(self) -> bool:
        """True once the model has been fit on at least one label."""
        return int(self.n_labels) > 0

    # --- per-step and per-window forwards on raw tensors -------------------------------------------------
    def still_cost(self) -> Tensor | None:
        """Per member, the cost of a step that changes nothing, (K,) in label units; None without ``still_cost``."""
        return None if self.still_raw is None else nn.functional.softplus(self.still_raw)

    def step_rewards(self, obs: Tensor, actions: Tensor, next_obs: Tensor) -> Tensor:
        """Per-member per-step reward: obs (K?, N, obs_dim) raw -> (K, N); images also (K?, N, *shape)."""
        if self.feat.image is not None:
            obs, next_obs = self._flat(obs, 1), self._flat(next_obs, 1)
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
            (K, B). Images may also come in the space's shape, (B, W, *shape) or (K, B, W, *shape).
        """
        if self.feat.image is not None:
            obs, next_obs = self._flat(obs, 2), self._flat(next_obs, 2)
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
        discount: float = 1.0,
        terminated: np.ndarray | None = None,
        top: float = 0.0,
        succeeded: np.ndarray | None = None,
        success_phi: float = 0.0,
    ) -> np.ndarray:
        """The per-step reward the agent is paid (before ``reward_scale``), (N,) float32.

        Potential form: ``Phi(s') - Phi(s)`` divided by the per-step std on labelled data, never shifted (a
        shift would pay the agent for every step it stays out of the goal). With ``discount`` < 1 (the agent's
        gamma, ``FeedbackConfig.potential_discount``) it is ``gamma * Phi(s') - Phi(s)`` with Phi measured
        from ``top`` and zero after a step that ``terminated`` the episode (N bool): Ng et al.'s (1999) form,
        under which no learned potential changes which policy is best for the env's own reward. A step that
        ``succeeded`` (N bool, ``FeedbackConfig.success_top``) is paid as if its next state's Phi were at least
        ``success_phi`` (the highest on the labelled states). Free forms:
        centred and divided by the std. Zero until the model has seen a label.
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
            # a step that finished the task: paid up to the highest Phi (success_top)
            if succeeded is not None:
                won = torch.as_tensor(np.asarray(succeeded, dtype=bool))
                phi_n = torch.where(won, phi_n.clamp(min=success_phi), phi_n)
            if discount != 1.0 or terminated is not None:
                phi_o, phi_n = phi_o - top, phi_n - top
                if terminated is not None:
                    phi_n = phi_n.masked_fill(torch.as_tensor(np.asarray(terminated, dtype=bool)), 0.0)
                phi_n = discount * phi_n
            r = phi_n - phi_o
            cost = self.still_cost()
            if cost is not None:  # the ensemble mean of -c on every step that changes nothing
                r = r - cost.mean() * still_steps(o, n).to(r.dtype)
            return (r / scale).numpy().astype(np.float32)
        r = self.step_rewards(o, a, n).mean(0)
        if normalize:
            r = (r - self.r_mean) / self.r_std
        return r.numpy().astype(np.float32)

    def potential(self, obs: np.ndarray, optimism: float = 0.0) -> np.ndarray:
        """The potential the agent is paid the difference of (ensemble mean + ``optimism`` * std of Phi, in
        label units), (N,) float64; potential form only."""
        if self.config.form != "potential":
            raise ValueError(
                f"potential() is for the potential form; this model's form is {self.config.form!r}"
            )
        with torch.no_grad():
            raw = torch.as_tensor(obs if obs.dtype == np.uint8 else np.asarray(obs, dtype=np.float32))
            return self._phi_of(raw, optimism).double().numpy()

    def f_of(self, raw: Tensor) -> Tensor:
        """``f`` of raw observations, (K?, N, obs_dim) (images also (K?, N, *shape)) -> (K, N); without
        autograd, the members run once per distinct row of an (N, obs_dim) batch whose rows repeat.

        The members' values are spread back to every row, so the result is the same, bit for bit, as
        evaluating every row (a row's value does not depend on its batch).
        """
        f, inverse = self._f_distinct(raw)
        return f if inverse is None else f[:, inverse]

    def _f_distinct(self, raw: Tensor) -> tuple[Tensor, Tensor | None]:
        """``f`` of the distinct rows of ``raw`` and the index spreading them back to every row (``f_of``), or
        of every row and None where rows do not repeat enough to pay (or autograd is on)."""
        if self.feat.image is not None:  # images may come in the space's shape
            raw = self._flat(raw, 1)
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
            "trunk": self.trunk,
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
            trunk=payload.get("trunk", "mlp"),  # written before image observations were taken: an MLP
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
    if x.dtype == torch.uint8:  # image rows: a hash of each row's bytes (a projection needs them as doubles)
        rows = np.ascontiguousarray(x.numpy())
        key = np.fromiter((hash(row.tobytes()) for row in rows), dtype=np.int64, count=n)
    else:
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


def _flat_rows(obs: np.ndarray, batch_dims: int) -> Tensor:
    """Observations with ``batch_dims`` leading axes as a tensor of flat rows, (*batch, obs_dim): an
    observation of more than one axis (an image) is flattened in its own layout and stays uint8 where it is;
    everything else is float32."""
    x = np.asarray(obs)
    if x.ndim > batch_dims + 1:
        x = x.reshape(*x.shape[:batch_dims], -1)
    # uint8 stays uint8 already flat too (a replay buffer's images): a float copy is 4x the buffer
    return torch.as_tensor(x if x.dtype == np.uint8 else x.astype(np.float32, copy=False))


def _as_tensors(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> tuple[Tensor, Tensor, Tensor]:
    return _flat_rows(obs, 1), torch.as_tensor(np.asarray(actions)), _flat_rows(next_obs, 1)


def _to_tensors(batch: dict[str, np.ndarray]) -> dict[str, Tensor]:
    """A stacked batch of windows (``stack_windows``) as tensors; observations as flat rows, (B, W, obs_dim)."""
    o, n = _flat_rows(batch["obs"], 2), _flat_rows(batch["next_obs"], 2)
    a = torch.as_tensor(np.asarray(batch["actions"]))
    return {"obs": o, "actions": a, "next_obs": n, "mask": torch.as_tensor(batch["mask"])}


def space_to_dict(space: spaces.Space[Any]) -> dict[str, Any]:
    """A space as JSON-able values: Discrete, or a Box by its bounds (an image's uniform bounds once, with
    its shape, rather than a list per pixel)."""
    if isinstance(space, spaces.Discrete):
        return {"type": "discrete", "n": int(space.n)}
    assert isinstance(space, spaces.Box)
    low, high = space.low, space.high
    if len(space.shape) > 1 and (low == low.flat[0]).all() and (high == high.flat[0]).all():
        bounds = {"low": low.flat[0].item(), "high": high.flat[0].item(), "shape": list(space.shape)}
        return {"type": "box", **bounds, "dtype": str(space.dtype)}
    return {"type": "box", "low": low.tolist(), "high": high.tolist(), "dtype": str(space.dtype)}


def _space_from_dict(d: dict[str, Any]) -> Any:
    if d["type"] == "discrete":
        return spaces.Discrete(d["n"])
    dtype = np.dtype(
        d["dtype"]
    )  # bounds in the space's dtype, so gymnasium does not warn of a lowered precision
    if "shape" in d:
        return spaces.Box(dtype.type(d["low"]), dtype.type(d["high"]), shape=tuple(d["shape"]), dtype=dtype)
    return spaces.Box(np.array(d["low"], dtype=dtype), np.array(d["high"], dtype=dtype), dtype=dtype)
