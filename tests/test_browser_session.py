"""A whole labelling session in a real browser: a four-rooms PPO run trains while a person scores in Chromium.

The trainer (the callback in human mode, pacing on) runs in a thread of this process; the person is the test,
pressing keys on the page. It checks what a person at the page relies on: the trainer waits for them, every
label they give is used, no window is asked twice, and the page says when the run has finished.
"""

import threading
import time
from pathlib import Path

import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from test_browser import _require_browser, signed_in_page

from experiments import four_rooms_rubric as rubric
from labeller.scorer import SimulatedScorer
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.queue import FeedbackQueue
from webui.app import create_app
from webui.settings import Settings

pytestmark = pytest.mark.browser

DOCS = Path(__file__).resolve().parents[1] / "docs"
BUDGET = 8
NEW_WINDOW = (
    "shown => { const i = document.getElementById('replay');"
    " return !i.hidden && i.dataset.windowId && i.dataset.windowId !== shown && i.dataset.loaded === 'true'"
    " && document.getElementById('intro').hidden; }"
)
FINISHED = "() => document.getElementById('message').textContent.startsWith('This run has finished')"


class Trainer(threading.Thread):
    """Four-rooms PPO learning from the page's scores: a label budget of ``BUDGET``, the trainer holding at a
    sync while any asked window is unanswered (``label_lag=0``)."""

    def __init__(self, db: Path) -> None:
        super().__init__(daemon=True)
        env = make_vec_env("FourRooms-v0", n_envs=2, seed=0)
        self.model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, seed=0)
        self.callback = TrajectoryFeedbackCallback(
            db=db, scorer=None, label_budget=BUDGET, ensemble_size=2, run_name="rooms", task=rubric.TASK,
            rubric=rubric.RUBRIC, examples=rubric.examples(10), label_lag=0, max_label_wait=30,
            retrain_every=4, max_epochs=5, budget_horizon=0.5, uniform_fraction=0.5,
        )  # fmt: skip
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self.model.learn(4096, callback=self.callback)
        except BaseException as e:  # the test reports it
            self.error = e


def test_a_whole_session_paces_the_trainer_uses_every_label_and_ends_on_the_finished_page(tmp_path):
    _require_browser()

    db = tmp_path / "feedback.sqlite"
    queue = FeedbackQueue(db)
    app = create_app(Settings(db=db, poll_seconds=0.4, renderers=["experiments.renderers:register"]))
    person = SimulatedScorer("discrete", -10, 10)  # scores as the rubric says, from what the window shows
    trainer = Trainer(db)
    offered: list[int] = []
    with signed_in_page(app, "ada", 900) as page:
        trainer.start()

        # A first-time labeller: the run's examples, with their scores, before the first window.
        page.wait_for_selector("#intro:not([hidden])", timeout=30_000)
        scores = page.locator(".example strong").all_inner_texts()
        assert scores == ["Score 10", "Score 6", "Score 1"]
        assert page.inner_text("#intro-task") == f"Task: {rubric.TASK}"
        assert "5 or 6" in page.inner_text("#intro-rubric")
        page.wait_for_function(
            "() => [...document.querySelectorAll('.example img')].every(i => i.complete && i.naturalWidth > 0)"
        )
        page.screenshot(path=str(DOCS / "labelling_page_examples.png"), full_page=True)
        page.keyboard.press("7")  # no score reaches the window behind the examples
        assert queue.counts()["labels"] == 0
        page.keyboard.press("Enter")

        # The trainer is held while the window on screen is unanswered, and the page says so.
        page.wait_for_function(NEW_WINDOW, arg="", timeout=30_000)
        page.wait_for_function(
            "() => document.getElementById('stat-trainer').textContent.startsWith('waiting for your labels, ')",
            timeout=30_000,  # the trainer's first rollout and sync, on a machine the other tests load too
        )
        held_at = trainer.model.num_timesteps
        time.sleep(1.0)
        assert trainer.model.num_timesteps == held_at and trainer.is_alive()
        assert page.inner_text("#task") == f"Task: {rubric.TASK}"
        assert page.inner_text("#rubric") == f"How to score: {rubric.RUBRIC}"

        shown = ""
        while True:
            shown = page.get_attribute("#replay", "data-window-id") or ""
            offered.append(int(shown))
            if len(offered) == 3:  # the whole clip played: the start, the ordered trail
                page.wait_for_timeout(3400)
                page.screenshot(path=str(DOCS / "labelling_page.png"), full_page=True)
            score = person.score(queue.window(int(shown)))
            page.keyboard.press("0" if score == 10 else str(int(score)))
            page.wait_for_function(
                f"shown => ({NEW_WINDOW})(shown) || ({FINISHED})()", arg=shown, timeout=40_000
            )
            if page.evaluate(FINISHED):
                break
        page.wait_for_function(
            f"() => document.getElementById('message').textContent.includes('{BUDGET} of the labels')",
            timeout=10_000,
        )
        assert page.inner_text("#stat-trainer") == "finished" and page.is_hidden("#replay")
        assert page.inner_text("#stat-useful") == "0"
        assert page.inner_text("#stat-pending") == "0"
    trainer.join(60)
    assert trainer.error is None and not trainer.is_alive()

    run = queue.runs()[0]
    with queue.engine.connect() as conn:
        given = conn.exec_driver_sql("SELECT window_id, created_at FROM labels").all()
    assert sorted(w for w, _ in given) == sorted(offered)  # each offered window scored once, at the page
    assert all(t <= run.finished_at for _, t in given)  # while the run was live
    figures = queue.latest_figures(run.id)
    assert len(given) == BUDGET == figures["labels_used"] == len(trainer.callback.labels)  # every one used
    assert trainer.callback.reward_model.n_labels == BUDGET
    assert figures["label_wait_seconds"] > 1.0  # it waited for the person
    digests = [queue.window_row(i).digest for i in offered]
    assert len(set(digests)) == len(digests)  # no window was asked twice
