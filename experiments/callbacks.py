"""The callbacks a study attaches: its periodic evaluation, and the feedback callback made from its arguments."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from rp_callback import TrajectoryFeedbackCallback


class PeriodicEval(BaseCallback):
    """Evaluates the agent every ``every`` transitions and keeps the curve (SB3's ``EvalCallback`` runs
    episodes of one env; a study evaluates in its own way, and wants every figure it returns).

    Each row of ``curve`` is ``{step_key: transitions so far, **evaluate(model)}``; its figures are also
    logged as ``eval/<name>``. ``seconds`` is the time spent evaluating (to subtract from the run's).

    Args:
        evaluate: the study's evaluation of the model: figures by name.
        every: transitions between evaluations; 0: none during training.
        step_key: the name of the step column (``transitions``, ``step``).
        at_start: also evaluate the untrained agent, so every curve starts at step 0.
        at_end: also evaluate at the end of training, unless the last evaluation was at that step.
        dump: write the logger's line after each evaluation (SAC dumps only every few episodes).
    """

    def __init__(
        self,
        evaluate: Callable[[BaseAlgorithm], dict[str, float]],
        every: int,
        step_key: str = "transitions",
        at_start: bool = False,
        at_end: bool = False,
        dump: bool = False,
    ) -> None:
        super().__init__()
        self.evaluate, self.every, self.step_key = evaluate, every, step_key
        self.at_start, self.at_end, self.dump = at_start, at_end, dump
        self.curve: list[dict[str, float]] = []
        self.seconds = 0.0
        self._next = every

    def _evaluate(self) -> None:
        t0 = time.perf_counter()
        row = {self.step_key: float(self.num_timesteps), **self.evaluate(self.model)}
        self.curve.append(row)
        for k, v in row.items():
            self.logger.record(f"eval/{k}", v)
        if self.dump:
            self.logger.dump(self.num_timesteps)
        self.seconds += time.perf_counter() - t0

    def _on_training_start(self) -> None:
        if self.at_start:
            self._evaluate()

    def _on_step(self) -> bool:
        if self.every and self.num_timesteps >= self._next:
            self._next += self.every
            self._evaluate()
        return True

    def _on_training_end(self) -> None:
        if self.at_end and (not self.curve or self.curve[-1][self.step_key] != self.num_timesteps):
            self._evaluate()


def make_feedback(
    args: object, fields: Iterable[str], run_dir: Path | None, **options: Any
) -> TrajectoryFeedbackCallback:
    """The feedback callback with a study's settings: ``fields`` of ``args``, then ``options``.

    Args:
        args: the study's dataclass of arguments.
        fields: the names of its fields that are the callback's options under the same name
            (``FeedbackConfig`` and ``RewardNetConfig`` fields, ``seed``...); the others the study passes
            in ``options``, where it renames or converts them.
        run_dir: the run's folder, where the label queue ``feedback.sqlite`` (unless ``options`` has a
            ``db=``: a file or a database URL) and the reward model ``rp.pt`` go; None with a frozen
            ``reward_model=`` in ``options`` (offline: nothing is collected).
        options: the callback's other arguments (``scorer``, ``label_budget``, ``run_name``, ...).
    """
    settings = {name: getattr(args, name) for name in fields}
    db = options.pop("db", None) or (None if run_dir is None else run_dir / "feedback.sqlite")
    if run_dir is not None:  # beside a queue file, and in the run's folder with a database server
        options.setdefault("checkpoint_path", run_dir / "rp.pt")
    return TrajectoryFeedbackCallback(db=db, **{**settings, **options})
