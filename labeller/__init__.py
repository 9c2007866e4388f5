"""People and simulated scorers around the queue: simulated scorers and window rendering."""

from labeller.scorer import SimulatedScorer
from rp_callback.scoring import Scorer

__all__ = ["Scorer", "SimulatedScorer"]
