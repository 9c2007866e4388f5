"""Example windows for a first-time labeller: each with the score it deserves under the run's rubric, and why.

They are stored with the run (its config, as JSON lists: a few small windows) and shown on the page before
the first real window, drawn by the same renderer as the run's own windows. Their truth is never stored.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from rp_callback.config import SCORE_HIGH, SCORE_LOW
from rp_callback.window import Window

EXAMPLES_LABELLER = "examples"  # who the examples' labels are from, where a run fits them (fit_examples)


@dataclass(frozen=True)
class LabelExample:
    """One example window and the score it deserves.

    Attributes:
        window: the example; what the page draws is its render states (and first observation).
        score: the score it deserves, 1..10.
        why: one line for the labeller, saying why it deserves that score.
        render_kind: what the window's render states are (``rp_callback.capture``; "" the env's own).
    """

    window: Window
    score: float
    why: str
    render_kind: str = ""

    def __post_init__(self) -> None:
        if not SCORE_LOW <= float(self.score) <= SCORE_HIGH:
            raise ValueError(f"an example's score must be from 1 to 10, got {self.score}")
        if self.window.render_states is None:
            raise ValueError("an example window needs render states: the page draws it from them")

    def to_json(self) -> dict[str, Any]:
        """The example as JSON-ready lists (what the run's config stores); the window's truth is left out."""
        w = self.window
        m = w.mask.astype(bool)
        assert w.render_states is not None
        return {
            "score": float(self.score),
            "why": self.why,
            "render_kind": self.render_kind,
            "obs": w.obs[m].tolist(),
            "actions": w.actions[m].tolist(),
            "next_obs": w.next_obs[m].tolist(),
            "render_states": w.render_states[m].tolist(),
            "episode_step": w.episode_step,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LabelExample:
        """The example ``to_json`` wrote (its real steps only, so its mask is all True)."""
        states = np.asarray(data["render_states"])
        window = Window(
            obs=np.asarray(data["obs"], dtype=np.float32),
            actions=np.asarray(data["actions"]),
            next_obs=np.asarray(data["next_obs"], dtype=np.float32),
            mask=np.ones(len(states), dtype=bool),
            render_states=states,
            episode_step=data.get("episode_step"),
        )
        return cls(window, float(data["score"]), str(data["why"]), str(data.get("render_kind", "")))
