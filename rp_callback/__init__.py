"""Trajectory feedback for Stable-Baselines3: learn a reward from 1..10 scores of short windows."""

from rp_callback.callback import TrajectoryFeedbackCallback
from rp_callback.config import FeedbackConfig, RewardNetConfig, score_to_target
from rp_callback.reward_net import RewardModel
from rp_callback.window import Window, WindowBuffer

__all__ = [
    "FeedbackConfig",
    "RewardModel",
    "RewardNetConfig",
    "TrajectoryFeedbackCallback",
    "Window",
    "WindowBuffer",
    "score_to_target",
]
