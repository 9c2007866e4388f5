"""Trajectory feedback for Stable-Baselines3: learn a reward from 1..10 scores of short windows.

The names below are imported on first use, so a process that needs only the queue (the web page, a
labeller, a dataset export) never loads torch or Stable-Baselines3: ``from rp_callback.queue import
FeedbackQueue`` costs the database layer alone.
"""

from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rp_callback.callback import TrajectoryFeedbackCallback
    from rp_callback.config import FeedbackConfig, RewardNetConfig, score_to_target
    from rp_callback.queue import FeedbackQueue
    from rp_callback.reward_net import RewardModel
    from rp_callback.window import Window, WindowBuffer

try:
    __version__ = version("trajectory-feedback")  # one version: pyproject.toml's, through the metadata
except PackageNotFoundError:  # imported from a checkout that was never installed
    __version__ = "0+unknown"

_HOME = {
    "FeedbackConfig": "rp_callback.config",
    "FeedbackQueue": "rp_callback.queue",
    "RewardModel": "rp_callback.reward_net",
    "RewardNetConfig": "rp_callback.config",
    "TrajectoryFeedbackCallback": "rp_callback.callback",
    "Window": "rp_callback.window",
    "WindowBuffer": "rp_callback.window",
    "score_to_target": "rp_callback.config",
}

__all__ = [
    "FeedbackConfig",
    "FeedbackQueue",
    "RewardModel",
    "RewardNetConfig",
    "TrajectoryFeedbackCallback",
    "Window",
    "WindowBuffer",
    "__version__",
    "score_to_target",
]


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module 'rp_callback' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOME[name]), name)
    globals()[name] = value  # once: later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOME})
