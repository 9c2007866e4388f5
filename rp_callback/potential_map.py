"""The learned potential over a grid map, for the page: where each step's render state is a grid cell.

A potential-form reward model (``RewardNetConfig.form="potential"``) learns Phi(s). Where an env's render
state is two integers (its agent's row and column, as four rooms' is), the windows a fit saw say which
observation goes with which cell, so Phi can be drawn over the map with no code from the env: each visited
cell gets the ensemble-mean Phi of the observations seen there (centred as the agent is paid it). Other
envs and other forms have no map.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from rp_callback.labellers import finite
from rp_callback.reward_net import RewardModel
from rp_callback.window import Window

MAX_CELLS = 200 * 200  # a grid larger than this is not a map the page draws


def potential_grid(model: RewardModel, windows: Sequence[Window]) -> dict[str, object] | None:
    """Phi per visited cell of a grid env, or None where there is no such map.

    Args:
        model: the reward model just fit; only a potential-form model has a map.
        windows: the fitted windows; each step's render state (the state after the step, as ``next_obs``)
            names its cell when it is two non-negative integers.

    Returns:
        ``rows``, ``cols`` and ``phi``: a (rows, cols) list of lists of the mean Phi of each cell's
        observations (None: not visited), in label units.
    """
    if model.config.form != "potential" or not model.trained:
        return None
    cells, obs = [], []
    for w in windows:
        s = w.render_states
        if s is None:
            continue
        if s.dtype.kind not in "iu" or s.ndim != 2 or s.shape[1] != 2 or len(s) != len(w.mask):
            return None  # not a grid env's cells
        m = w.mask.astype(bool)
        cells.append(s[m])
        obs.append(w.next_obs[m])
    if not cells:
        return None
    at, x = np.concatenate(cells).astype(np.int64), np.concatenate(obs)
    if len(at) == 0 or at.min() < 0:
        return None
    rows, cols = int(at[:, 0].max()) + 1, int(at[:, 1].max()) + 1
    if rows * cols > MAX_CELLS:
        return None
    with torch.no_grad():
        f = model.f_of(
            torch.as_tensor(x if x.dtype == np.uint8 else x.astype(np.float32))
        )  # images stay uint8
        phi = (f - model.phi_center[:, None]).mean(0).double().numpy()
    flat = at[:, 0] * cols + at[:, 1]
    total = np.bincount(flat, weights=phi, minlength=rows * cols)
    count = np.bincount(flat, minlength=rows * cols)
    grid = np.where(count > 0, total / np.maximum(count, 1), np.nan).reshape(rows, cols)
    return {
        "rows": rows,
        "cols": cols,
        "phi": [[None if v is None else round(v, 4) for v in map(finite, row)] for row in grid],
    }
