"""Crash-safe agent checkpoints for any SB3 algorithm, and resuming from them.

A run directory holds everything a killed run needs to continue::

    <run_dir>/feedback.sqlite     the label queue (windows, labels, leases: committed per transaction)
    <run_dir>/rp.pt               the reward model, rewritten after every fit (temp file + rename)
    <run_dir>/agent.json          names the latest complete agent checkpoint (replaced atomically)
    <run_dir>/agent-<step>/       model.zip; for off-policy algorithms also replay_buffer.pkl and
                                  env_rewards.npy (the env's own reward per replay slot, for re-shaping),
                                  with optimize_memory_usage terminal_next.npz (each episode end's real
                                  next observation, which such a buffer does not keep)

A checkpoint is written into ``agent-<step>.tmp/``, renamed to ``agent-<step>/``, and only then named by
``agent.json``; older ones are deleted afterwards. A crash at any point leaves the previous checkpoint
named and whole. Usage::

    model = load_agent(SAC, "runs/x", env) or SAC("MlpPolicy", env)
    feedback = TrajectoryFeedbackCallback(db="runs/x/feedback.sqlite", resume=True)
    model.learn(100_000, callback=[feedback, AgentCheckpoint("runs/x", every=10_000, feedback=feedback)],
                reset_num_timesteps=False)
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from rp_callback.faults import crash_point

if TYPE_CHECKING:
    from rp_callback.callback import TrajectoryFeedbackCallback

POINTER = "agent.json"


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The directory of the run's latest complete agent checkpoint, or None when it has none."""
    pointer = Path(run_dir) / POINTER
    if not pointer.is_file():
        return None
    name = json.loads(pointer.read_text())["checkpoint"]
    path = Path(run_dir) / name
    if not (path / "model.zip").is_file():
        raise FileNotFoundError(f"{pointer} names {name}, but {path / 'model.zip'} is missing")
    return path


def save_agent(
    model: BaseAlgorithm, run_dir: str | Path, feedback: TrajectoryFeedbackCallback | None = None
) -> Path:
    """Writes an agent checkpoint atomically (see the module docstring); returns its directory."""
    run_dir = Path(run_dir)
    name = f"agent-{model.num_timesteps}"
    tmp, final = run_dir / f"{name}.tmp", run_dir / name
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(tmp / "model.zip")
    if isinstance(model, OffPolicyAlgorithm):
        model.save_replay_buffer(tmp / "replay_buffer.pkl")
        if feedback is not None and feedback.env_rewards.size:
            np.save(tmp / "env_rewards.npy", feedback.env_rewards)
        if feedback is not None and feedback.terminal_next is not None:
            ends = sorted(feedback.terminal_next)
            pairs = [feedback.terminal_next[p] for p in ends]
            np.savez(
                tmp / "terminal_next.npz",
                positions=np.array(ends, dtype=np.int64),
                dones=np.array([d for d, _ in pairs], dtype=bool).reshape(len(ends), -1),
                next_obs=np.array([x for _, x in pairs]),
            )
    _fsync_dir_files(tmp)
    crash_point("agent_save")
    shutil.rmtree(final, ignore_errors=True)  # the same step saved twice: the new one wins
    os.replace(tmp, final)
    pointer_tmp = run_dir / f"{POINTER}.tmp"
    pointer_tmp.write_text(json.dumps({"checkpoint": name, "num_timesteps": model.num_timesteps}))
    os.replace(pointer_tmp, run_dir / POINTER)
    for old in run_dir.glob("agent-*"):
        if old.is_dir() and old.name != name:
            shutil.rmtree(old, ignore_errors=True)
    return final


def load_agent(cls: type[BaseAlgorithm], run_dir: str | Path, env: Any, **kwargs: Any) -> Any:
    """The latest checkpoint's agent (and replay buffer), or None when the run has no checkpoint yet."""
    path = latest_checkpoint(run_dir)
    if path is None:
        return None
    model = cls.load(path / "model.zip", env=env, **kwargs)
    if isinstance(model, OffPolicyAlgorithm) and (path / "replay_buffer.pkl").is_file():
        model.load_replay_buffer(path / "replay_buffer.pkl")
    return model


def load_env_rewards(run_dir: str | Path) -> np.ndarray | None:
    """The env's own rewards per replay slot saved with the latest checkpoint, or None."""
    path = latest_checkpoint(run_dir)
    if path is None or not (path / "env_rewards.npy").is_file():
        return None
    return np.load(path / "env_rewards.npy", allow_pickle=False)


def load_terminal_next(run_dir: str | Path) -> dict[int, tuple[np.ndarray, np.ndarray]] | None:
    """The real next observations of the episode ends in a memory-optimised replay buffer, saved with the
    latest checkpoint (``TrajectoryFeedbackCallback.terminal_next``), or None."""
    path = latest_checkpoint(run_dir)
    if path is None or not (path / "terminal_next.npz").is_file():
        return None
    with np.load(path / "terminal_next.npz", allow_pickle=False) as f:
        return {int(p): (d, x) for p, d, x in zip(f["positions"], f["dones"], f["next_obs"], strict=True)}


class AgentCheckpoint(BaseCallback):
    """Saves an agent checkpoint (``save_agent``) every ``every`` transitions and at the end of training."""

    def __init__(
        self, run_dir: str | Path, every: int, feedback: TrajectoryFeedbackCallback | None = None
    ) -> None:
        super().__init__()
        self.run_dir, self.every, self.feedback = Path(run_dir), every, feedback
        self._next = every

    def _on_training_start(self) -> None:
        self._next = self.num_timesteps + self.every

    def _on_step(self) -> bool:
        if self.every and self.num_timesteps >= self._next:
            self._next = self.num_timesteps + self.every
            save_agent(self.model, self.run_dir, self.feedback)
        return True

    def _on_training_end(self) -> None:
        save_agent(self.model, self.run_dir, self.feedback)


def _fsync_dir_files(path: Path) -> None:
    for f in path.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
