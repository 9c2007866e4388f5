"""Simulated people: labellers who use the 1..10 scale their own way, and a panel of them.

A perfect scorer maps a window's true return R linearly onto 1..10 (``SimulatedScorer``). A ``Person`` starts
from that same continuous score ``s* = 1 + 9 (R - low) / (high - low)`` and departs from it the ways people
do (R4's human Hopper ratings used 6.6 +- 2.3 levels each; Christiano et al. 2017 found each person's scale
differs):

1. **their own part of the scale**: s* is mapped onto ``[scale_low, scale_high]`` (a harsh person 1..5.5,
   a generous one 5.5..10);
2. **inconsistency**: Gaussian noise of ``noise_std`` score points;
3. **coarse use**: the score is rounded to one of ``levels`` evenly spaced values of their range (0: to the
   nearest integer);
4. **lapses**: with probability ``lapse`` the score is a uniformly random integer 1..10 instead.

Scores are integers in 1..10, as the page's buttons give. A ``Panel`` hands each window to one of its people
(seeded) and writes each label under that person's name, exactly as the page stores a labeller's name.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from labeller.scorer import SimulatedScorer
from rp_callback.config import SCORE_HIGH, SCORE_LOW
from rp_callback.queue import FeedbackQueue
from rp_callback.scoring import write_scores
from rp_callback.window import Window


@dataclass(frozen=True)
class Person:
    """How one simulated person uses the 1..10 scale (see the module docstring).

    Attributes:
        name: the labeller name their labels carry.
        scale_low, scale_high: the scores they give the worst and the best window.
        noise_std: Gaussian noise in score points.
        lapse: share of uniformly random scores.
        levels: distinct scores they use, evenly spaced over their range (0: every integer).
    """

    name: str
    scale_low: float = SCORE_LOW
    scale_high: float = SCORE_HIGH
    noise_std: float = 0.0
    lapse: float = 0.0
    levels: int = 0

    def __post_init__(self) -> None:
        if not SCORE_LOW <= self.scale_low < self.scale_high <= SCORE_HIGH:
            raise ValueError(
                f"{self.name}: need 1 <= scale_low < scale_high <= 10, got {self.scale_low}, {self.scale_high}"
            )
        if self.noise_std < 0 or not 0 <= self.lapse <= 1 or self.levels < 0 or self.levels == 1:
            raise ValueError(f"{self.name}: noise_std >= 0, lapse in [0, 1], levels 0 or >= 2")

    @property
    def slope_offset(self) -> tuple[float, float]:
        """The noise-free map from the pooled target scale to this person's: ``target = a * pooled + b``."""
        a = (self.scale_high - self.scale_low) / (SCORE_HIGH - SCORE_LOW)
        b = ((self.scale_low + self.scale_high) / 2 - 5.5) / 4.5
        return a, b

    def score(self, s_star: float, rng: np.random.Generator) -> float:
        """Their integer score for a window whose perfect continuous score is ``s_star`` (1..10)."""
        if self.lapse and rng.random() < self.lapse:
            return float(rng.integers(1, 11))
        frac = (s_star - SCORE_LOW) / (SCORE_HIGH - SCORE_LOW)
        s = self.scale_low + (self.scale_high - self.scale_low) * frac
        if self.noise_std:
            s += float(rng.normal(0.0, self.noise_std))
        if self.levels:
            grid = np.linspace(self.scale_low, self.scale_high, self.levels)
            s = float(grid[np.argmin(np.abs(grid - s))])
        return float(np.clip(np.rint(s), SCORE_LOW, SCORE_HIGH))


# The three-person panel of the studies: two who each use half the scale, and a careless one.
THREE_PEOPLE = (
    Person("harsh", 1.0, 5.5),
    Person("generous", 5.5, 10.0),
    Person("careless", noise_std=1.5, lapse=0.1),
)


class Panel:
    """Several simulated people; each pending window goes to one of them, chosen at random (seeded).

    Args:
        people: who is on the panel.
        low, high: the window-return range a perfect scorer maps onto 1..10 (as ``SimulatedScorer``).
        seed: seeds who gets each window and each person's noise and lapses.
    """

    def __init__(
        self, people: Sequence[Person] = THREE_PEOPLE, low: float = -10.0, high: float = 10.0, seed: int = 0
    ) -> None:
        if not people:
            raise ValueError("a panel needs at least one Person")
        if len({p.name for p in people}) != len(people):
            raise ValueError(f"the people of a panel need distinct names, got {[p.name for p in people]}")
        if not high > low:
            raise ValueError(f"high must be greater than low, got low={low}, high={high}")
        self.people = tuple(people)
        self.low, self.high = float(low), float(high)
        self.rng = np.random.default_rng(seed)
        self.name = "panel:" + "+".join(p.name for p in self.people)

    def perfect_score(self, window: Window) -> float:
        """The noise-free continuous score s* of the window (1..10)."""
        r = window.true_return
        if r is None:
            raise ValueError(
                "this window has no per-step truth, so a simulated person cannot score it: make the env put it "
                "in info[truth_key] (TrajectoryFeedbackCallback(truth_key=...))"
            )
        s = SCORE_LOW + (SCORE_HIGH - SCORE_LOW) * (r - self.low) / (self.high - self.low)
        return float(np.clip(s, SCORE_LOW, SCORE_HIGH))

    def score(self, window: Window) -> float:
        """A score from a person drawn at random (what ``score`` alone can give: no name goes with it)."""
        person = self.people[int(self.rng.integers(len(self.people)))]
        return person.score(self.perfect_score(window), self.rng)

    def label_pending(self, queue: FeedbackQueue, run_id: int | None = None) -> int:
        """Scores every pending window of the run, each by one person, under that person's name."""
        by_person: dict[str, list[tuple[int, float | None]]] = {p.name: [] for p in self.people}
        for wid, w in queue.pending(run_id=run_id):
            person = self.people[int(self.rng.integers(len(self.people)))]
            by_person[person.name].append((wid, person.score(self.perfect_score(w), self.rng)))
        return sum(write_scores(queue, scored, name) for name, scored in by_person.items() if scored)


class StuckIsBad:
    """A person who scores a window where the agent stands still as bad, whatever its true return.

    People labelling a grid world score a window in which the agent does not move 1-2, though its progress
    is zero (neutral). This scorer does the same: where at least half of the window's steps change nothing
    (``next_obs == obs``) the score falls from 3 (half the steps) to 1 (every step); otherwise it is the
    discrete perfect score.

    Args:
        low, high: the window-return range mapped onto 1..10.
    """

    name = "stuck-is-bad"

    def __init__(self, low: float = -10.0, high: float = 10.0) -> None:
        self._perfect = Panel((Person(self.name),), low, high)

    def score(self, window: Window) -> float:
        m = window.mask
        still = (window.next_obs[m] == window.obs[m]).reshape(int(m.sum()), -1).all(1).mean()
        if still >= 0.5:
            return float(np.rint(3.0 - 4.0 * (still - 0.5)))
        return float(np.rint(self._perfect.perfect_score(window)))


SCORERS = ("discrete", "continuous", "noisy", "panel", "stuck-is-bad")


def make_scorer(
    name: str, low: float = -10.0, high: float = 10.0, noise_std: float = 1.0, seed: int = 0
) -> SimulatedScorer | Panel | StuckIsBad:
    """A simulated scorer by name (``SCORERS``), for the studies and ``make demo SCORER=...``.

    "discrete" / "continuous" / "noisy" (``noise_std`` score points) are ``SimulatedScorer``; "panel" is the
    three-person panel (``THREE_PEOPLE``); "stuck-is-bad" is ``StuckIsBad``.
    """
    if name in ("discrete", "continuous", "noisy"):
        noise = noise_std if name == "noisy" else 0.0
        return SimulatedScorer(name, low=low, high=high, noise_std=noise, seed=seed)  # type: ignore[arg-type]
    if name == "panel":
        return Panel(THREE_PEOPLE, low, high, seed=seed)
    if name == "stuck-is-bad":
        return StuckIsBad(low, high)
    raise ValueError(f"unknown scorer {name!r}; choose one of {', '.join(SCORERS)}")
