"""A state-novelty bonus that makes the agent explore while the first labels arrive.

A reward learned from a few labels is only right where its windows were; a policy that settles where the
reward has its (wrong) peak never shows the gate the windows that would correct it. The bonus pays each step
for how far its next state lies from the k-th nearest of the other next states in the same batch (the
particle estimate of state entropy of APT/PEBBLE), so rarely reached states pay more. It fades out linearly
over ``explore_horizon`` of the run, so the agent ends training on the env reward and the learned one alone.
"""

from __future__ import annotations

import numpy as np
import torch

CHUNK = 2048  # rows of the distance matrix computed at once (CHUNK x batch floats)


def knn_distance(states: np.ndarray, k: int, reference: np.ndarray | None = None) -> np.ndarray:
    """Distance of each row of ``states`` (N, D) to its ``k``-th nearest row of ``reference`` (default:
    ``states`` itself, not counting the row), after scaling each dimension by its spread in ``reference``.

    Per-dimension scaling keeps one large-valued coordinate (a velocity) from deciding every neighbour.
    """
    x = torch.as_tensor(np.asarray(states, dtype=np.float32).reshape(len(states), -1))
    ref = (
        x
        if reference is None
        else torch.as_tensor(np.asarray(reference, dtype=np.float32).reshape(len(reference), -1))
    )
    if len(ref) == 0 or len(x) == 0:
        return np.zeros(len(x), dtype=np.float32)
    scale = ref.std(dim=0, unbiased=False)
    scale = torch.where(scale > 1e-8, scale, torch.ones_like(scale))
    x, ref = x / scale, ref / scale
    self_match = reference is None
    kk = min(k + int(self_match), len(ref))  # a row is its own nearest neighbour at distance 0
    out = np.empty(len(x), dtype=np.float32)
    for i in range(0, len(x), CHUNK):
        d = torch.cdist(x[i : i + CHUNK], ref)
        out[i : i + CHUNK] = d.topk(kk, dim=1, largest=False).values[:, -1].numpy()
    return out


def explore_weight(scale: float, horizon: float, progress: float) -> float:
    """The bonus's weight at ``progress`` (0..1) of the run: ``scale`` falling linearly to 0 at ``horizon``."""
    if scale <= 0.0 or horizon <= 0.0:
        return 0.0
    return scale * max(0.0, 1.0 - progress / horizon)


class NoveltyBonus:
    """The per-step bonus ``weight * d_k(s') / mean d_k``: about ``weight`` on an average step of the batch.

    Args:
        scale: the bonus's weight at the start of the run, in units of the learned reward's per-step scale
            (it is multiplied by ``reward_scale`` like the learned reward).
        horizon: share of the run over which the weight falls to 0.
        k: the neighbour whose distance is paid (larger: smoother, less noisy).
    """

    def __init__(self, scale: float, horizon: float, k: int = 5) -> None:
        self.scale, self.horizon, self.k = scale, horizon, k

    def __call__(self, next_obs: np.ndarray, progress: float) -> np.ndarray | None:
        """The bonus of each transition (None once the weight is 0)."""
        w = explore_weight(self.scale, self.horizon, progress)
        if w == 0.0:
            return None
        d = knn_distance(next_obs, self.k)
        mean = float(d.mean())
        return (w * d / mean if mean > 0 else np.zeros_like(d)).astype(np.float32)
