"""An Atari game end to end, through SB3's Atari wrappers (``experiments/atari.py``): PPO's CnnPolicy with the
callback, windows of stacked frames queued and scored by a simulated scorer from the game's points, the page
replaying them from the agent's own frames. A few hundred steps: the study is ``python -m experiments.atari``."""

from __future__ import annotations

import io
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

pytest.importorskip("ale_py", reason="the atari extra is not installed: pip install -e '.[atari]'")
pytest.importorskip("cv2", reason="the atari extra is not installed: pip install -e '.[atari]'")

from experiments import atari  # noqa: E402
from labeller.renderers import RendererRegistry  # noqa: E402
from rp_callback.queue import FeedbackQueue  # noqa: E402
from webui.gifs import GifStore  # noqa: E402


class Points(gym.Env[np.ndarray, np.int64]):
    """Scores 3 points on every other step."""

    observation_space = gym.spaces.Box(0, 255, shape=(84, 84, 1), dtype=np.uint8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros((84, 84, 1), dtype=np.uint8), {}

    def step(self, action: np.int64) -> Any:
        self.t += 1
        return np.zeros((84, 84, 1), dtype=np.uint8), 3.0 * (self.t % 2), False, False, {}


@pytest.mark.parametrize("pay", [False, True])
def test_the_games_points_reach_the_scorer_and_the_agent_only_when_paid(pay):
    env = atari.GameScore(Points(), pay=pay)
    env.reset(seed=0)
    seen = [env.step(0) for _ in range(4)]
    assert [info["dense_reward"] for *_, info in seen] == [3.0, 0.0, 3.0, 0.0]
    assert [r for _, r, *_ in seen] == ([1.0, 0.0, 1.0, 0.0] if pay else [0.0] * 4)


def test_breakout_trains_with_the_callback_and_its_windows_replay_from_the_agents_frames(tmp_path):
    a = atari.Args(
        steps=256, n_envs=2, n_steps=64, batch_size=64, n_epochs=1, budget=4, eval_every=0, eval_episodes=1,
        eval_max_frames=400, runs=str(tmp_path), progress_bar=False,
    )  # fmt: skip
    summary = atari.main(a)
    assert summary["transitions"] == 256 and summary["labels_used"] > 0
    assert summary["windows_queued"] >= summary["labels_used"]
    assert np.isfinite(summary["game_score"])
    run_dir = tmp_path / atari.run_name(a)
    assert (run_dir / "rp.pt").exists() and (run_dir / "eval.csv").exists()

    queue = FeedbackQueue(run_dir / "feedback.sqlite", create=False)
    (run,) = queue.runs()
    assert queue.run_config(run.id)["observation_space"]["shape"] == [4, 84, 84]  # VecTransposeImage's layout
    window_id = 1  # the first window the gate queued
    window = queue.window(window_id)
    assert window.obs.shape[1:] == (4, 84, 84) and window.obs.dtype == np.uint8
    gifs = GifStore(queue, RendererRegistry())
    view = gifs.view(window_id)
    assert "own observations" in view.legend and view.context_frames == 1
    gif = Image.open(io.BytesIO(gifs.gif(window_id)))
    assert gif.n_frames == window.length + 1 and gif.size[0] == 336  # 84 px, enlarged 4x
    gif.seek(1)
    first_step = np.asarray(gif.convert("L"))[:336:4, ::4]
    error = np.abs(first_step.astype(int) - window.next_obs[0, -1])  # the newest frame of the stack
    assert error.mean() < 2 and error.max() <= 32  # as a 64-colour GIF keeps it
