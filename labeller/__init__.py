"""The label queue (SQLite), simulated scorers and window rendering."""

from labeller.queue import FeedbackQueue
from labeller.scorer import Scorer, SimulatedScorer

__all__ = ["FeedbackQueue", "Scorer", "SimulatedScorer"]
