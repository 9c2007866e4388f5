"""The labelling page in a real browser: Debian's chromium driven by Playwright, against a real uvicorn.

Never downloads a browser. Without /usr/bin/chromium the test skips locally and fails in CI (``CI=true``).
"""

import contextlib
import io
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import uvicorn
from conftest import random_four_rooms_windows
from PIL import Image
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

from labeller.render import Clip, Rendered, RenderRequest
from labeller.renderers import RendererRegistry
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.queue import FeedbackQueue
from webui.app import create_app
from webui.settings import Settings

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
DOCS = Path(__file__).resolve().parents[1] / "docs"  # the README's screenshot: test_browser_session.py
MARKUP = "Ada <b>&amp;</b>"  # markup in a name must show as text
NAME = "ada"


def _require_browser() -> None:
    why = None
    if not CHROMIUM.exists():
        why = f"no {CHROMIUM}: apt-get install -y chromium"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            why = "the playwright package is not installed: pip install -e '.[dev]'"
    if why is None:
        return
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"browser test cannot run in CI: {why}")
    pytest.skip(why)


def serve(app: Any) -> Any:
    """Runs ``app`` in uvicorn on a free loopback port; yields its URL."""
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 15
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10)


@contextlib.contextmanager
def signed_in_page(app: Any, name: str, height: int) -> Iterator[Any]:
    """The page ``app`` serves, open in Chromium (1000 x ``height``) with ``name`` signed in."""
    _require_browser()
    from playwright.sync_api import sync_playwright

    for url in serve(app):
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
            try:
                page = browser.new_page(viewport={"width": 1000, "height": height})
                page.goto(url)
                page.fill("#name", name)
                page.click("#name-form button[type=submit]")
                yield page
            finally:
                browser.close()


@pytest.fixture
def served(tmp_path):
    """A queue with four-rooms windows of two lengths, served with the study envs' renderers."""
    db = tmp_path / "feedback.sqlite"
    queue = FeedbackQueue(db)
    run = queue.ensure_run("rooms", env_id="FourRooms-v0", label_budget=40)
    windows = random_four_rooms_windows(5, seed=1)
    short = random_four_rooms_windows(1, window_len=6, seed=2)  # a 6-step window
    queue.enqueue(run, windows + short, priorities=[0.2, 0.3, 0.1, 0.4, 0.05, 0.9])
    queue.record_figures(
        run, 4096, {"rp_val_loss": 0.183, "labels_used": 30.0, "fits": 3.0, "rp_truth_corr": 0.777}
    )
    app = create_app(Settings(db=db, renderers=["experiments.renderers:register"]))
    for url in serve(app):
        yield url, queue


def test_score_with_the_keyboard_and_get_the_next_window(served):
    _require_browser()
    from playwright.sync_api import sync_playwright

    url, queue = served
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 760})
            page.goto(url)
            page.fill("#name", NAME)
            page.click("#name-form button[type=submit]")
            page.wait_for_selector('#replay[data-loaded="true"]')

            first = int(page.get_attribute("#replay", "data-window-id"))
            row = queue.window_row(first)
            assert first == 6 and row.length == 6  # highest priority first
            gif = page.request.get(url + page.get_attribute("#replay", "src"))
            assert gif.headers["content-type"] == "image/gif"
            assert Image.open(io.BytesIO(gif.body())).n_frames == row.length + 1  # the start, then each step
            assert page.eval_on_selector("#replay", "img => img.naturalWidth") >= 400  # big enough to judge
            assert page.inner_text("#labeller-name") == NAME
            assert page.evaluate("localStorage.getItem('labeller')") == NAME

            page.keyboard.press("7")
            page.wait_for_function(
                f"() => {{ const i = document.getElementById('replay');"
                f" return i.dataset.windowId && i.dataset.windowId !== '{first}' && i.dataset.loaded === 'true'; }}"
            )
            with queue.engine.connect() as conn:
                labels = conn.exec_driver_sql("SELECT window_id, score, labeller, seconds FROM labels").all()
            assert len(labels) == 1
            window_id, score, labeller, seconds = labels[0]
            assert (window_id, score, labeller) == (first, 7.0, NAME)
            assert seconds is not None and seconds >= 0
            assert int(page.get_attribute("#replay", "data-window-id")) == 4  # the next most uncertain

            page.wait_for_function("() => document.getElementById('stat-labelled').textContent === '1'")
            text = page.inner_text("body")
            assert "0.183" in text and "truth" not in text.lower() and "0.777" not in text
            page.click("#change-name")
            page.fill("#name", MARKUP)
            page.click("#name-form button[type=submit]")
            assert page.inner_text("#labeller-name") == MARKUP
            assert page.eval_on_selector("#labeller-name", "el => el.children.length") == 0
        finally:
            browser.close()


class Corridor(gym.Env):
    """An env that exists only in this file: a walk along 21 cells; the render state is the cell."""

    observation_space = gym.spaces.Box(0.0, 1.0, shape=(1,))
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.x, self.t = 10, 0
        return np.array([0.5], dtype=np.float32), {"render_state": np.array([self.x])}

    def step(self, action: Any) -> Any:
        self.x, self.t = min(max(self.x + (1 if action == 1 else -1), 0), 20), self.t + 1
        obs = np.array([self.x / 20], dtype=np.float32)
        return obs, 0.0, False, self.t >= 30, {"render_state": np.array([self.x])}


class CorridorRenderer:
    """Its renderer, written against the public contract: one 16x336 frame per step, the cell lit."""

    name = "corridor-browser-test-v1"

    def __call__(self, request: RenderRequest) -> Rendered:
        assert request.states is not None
        frames = np.zeros((len(request.states), 16, 336), dtype=np.uint8)
        for i, (x,) in enumerate(np.asarray(request.states, dtype=int)):
            frames[i, :, 16 * x : 16 * x + 16] = 1
            frames[i, -2:, : 16 * (i + 1)] = 2  # a progress line keeps every frame distinct
        palette = np.array([(240, 240, 240), (200, 30, 30), (60, 60, 200)], dtype=np.uint8)
        return Rendered("red: the walker", frames=Clip(frames, palette))


def register_corridor(registry: RendererRegistry) -> None:
    registry.register("BrowserCorridor-v0", CorridorRenderer())


TASKS = {
    "corridor": "walk to the right end",
    "cartpole": "keep the pole up",
    "pendulum": "balance",
    "breakout": "break bricks",
}


@pytest.fixture
def trained(tmp_path):
    """Four short runs in one queue, with the callback alone: the test's own env, two gymnasium envs the
    project does not ship (classic control, MuJoCo), and an Atari game through SB3's wrappers (CnnPolicy)."""
    from experiments.atari import make_env

    if "BrowserCorridor-v0" not in gym.registry:
        gym.register("BrowserCorridor-v0", entry_point=Corridor)
    db = tmp_path / "feedback.sqlite"
    for run, env_id, extra in (
        ("corridor", "BrowserCorridor-v0", {}),
        ("cartpole", "CartPole-v1", {"context_steps": 2}),
        ("pendulum", "InvertedPendulum-v5", {}),
        ("breakout", "BreakoutNoFrameskip-v4", {}),
    ):
        cb = TrajectoryFeedbackCallback(
            db=db, scorer=None, window_len=6, label_budget=2, gate="threshold", threshold=-1.0,
            ensemble_size=2, run_name=run, task=TASKS[run], **extra,
        )  # fmt: skip
        atari = run == "breakout"
        env = make_env(env_id, n_envs=1, seed=0) if atari else make_vec_env(env_id, n_envs=1, seed=0)
        policy = "CnnPolicy" if atari else "MlpPolicy"
        PPO(policy, env, n_steps=64, batch_size=64, n_epochs=1, seed=0).learn(128, callback=cb)
    queue = FeedbackQueue(db, create=False)
    for (
        run
    ) in queue.runs():  # the page offers windows of live runs only: these go on, as a later learn() would
        queue.finish_run(run.id, finished=False)  # type: ignore[arg-type]
    app = create_app(Settings(db=db, frame_ms=100), renderers=[register_corridor])
    for url in serve(app):
        yield url, queue


def test_windows_of_a_users_env_and_of_zero_code_envs_are_labelled_in_the_browser(trained):
    _require_browser()
    from playwright.sync_api import sync_playwright

    url, queue = trained
    total = sum(queue.counts(r.id)["pending"] for r in queue.runs())
    assert total == 8
    seen: dict[str, set[int]] = {}
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 900})
            page.goto(url)
            page.fill("#name", NAME)
            page.click("#name-form button[type=submit]")
            shown = ""
            for _ in range(total):
                page.wait_for_function(
                    f"() => {{ const i = document.getElementById('replay');"
                    f" return i.dataset.windowId && i.dataset.windowId !== '{shown}' && i.dataset.loaded === 'true'; }}",
                    timeout=60_000,
                )
                shown = page.get_attribute("#replay", "data-window-id")
                row = queue.window_row(int(shown))
                run = next(r.name for r in queue.runs() if r.id == row.run_id)
                seen.setdefault(run, set()).add(int(shown))
                assert page.inner_text("#task") == f"Task: {TASKS[run]}"  # above the score buttons
                assert "of its episode" in page.inner_text("#position")
                assert page.eval_on_selector("#replay", "img => img.naturalWidth") >= 300
                gif = Image.open(
                    io.BytesIO(page.request.get(url + page.get_attribute("#replay", "src")).body())
                )
                context = 0  # the corridor's own renderer draws each step
                if (
                    run != "corridor"
                ):  # zero-code replay: the window's start leads, after the steps kept before it
                    kept = 2 if run == "cartpole" else 0  # context_steps
                    context = max(1, min(kept, queue.window(int(shown)).episode_step or 0))
                    assert "faded" in page.inner_text("#position")
                assert gif.n_frames == context + row.length
                legend = page.inner_text("#legend")
                assert {
                    "corridor": "red: the walker",
                    "cartpole": "CartPole-v1",
                    "pendulum": "InvertedPendulum-v5",
                    "breakout": "own observations",
                }[run] in legend
                if run == "pendulum":
                    page.wait_for_timeout(300)
                    page.screenshot(path=str(DOCS / "labelling_page_mujoco.png"))
                page.keyboard.press("6")
            page.wait_for_function("() => document.getElementById('stat-labelled').textContent !== '-'")
        finally:
            browser.close()
    assert {run: len(ids) for run, ids in seen.items()} == {
        "corridor": 2,
        "cartpole": 2,
        "pendulum": 2,
        "breakout": 2,
    }
    with queue.engine.connect() as conn:
        labels = conn.exec_driver_sql("SELECT window_id, score, labeller FROM labels").all()
    assert sorted(w for w, _, _ in labels) == sorted(i for ids in seen.values() for i in ids)
    assert {(s, who) for _, s, who in labels} == {(6.0, NAME)}


def test_the_page_says_when_its_server_has_gone(tmp_path):
    _require_browser()
    from playwright.sync_api import sync_playwright

    app = create_app(Settings(db=tmp_path / "feedback.sqlite", poll_seconds=0.3))
    server = serve(app)
    url = next(server)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page()
            page.goto(url)
            page.fill("#name", NAME)
            page.click("#name-form button[type=submit]")
            page.wait_for_function(
                "() => document.getElementById('message').textContent.includes('No windows')"
            )
            next(server, None)  # the server stops
            page.wait_for_function(
                "() => document.getElementById('message').textContent.includes('does not answer')",
                timeout=10_000,
            )
        finally:
            browser.close()
