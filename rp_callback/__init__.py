"""Trajectory feedback for Stable-Baselines3: learn a reward from 1..10 scores of short windows."""

from importlib.metadata import PackageNotFoundError, version

from rp_callback.callback import TrajectoryFeedbackCallback
from rp_callback.config import FeedbackConfig, RewardNetConfig, score_to_target
from rp_callback.queue import FeedbackQueue
from rp_callback.reward_net import RewardModel
from rp_callback.window import Window, WindowBuffer

try:
    __version__ = version("trajectory-feedback")  # one version: pyproject.toml's, through the metadata
except PackageNotFoundError:  # imported from a checkout that was never installed
    __version__ = "0+unknown"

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
