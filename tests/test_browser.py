"""The labelling page in a real browser: Debian's chromium driven by Playwright, against a real uvicorn.

Never downloads a browser. Without /usr/bin/chromium the test skips locally and fails in CI (``CI=true``).
"""

import io
import os
import threading
import time
from pathlib import Path

import pytest
import uvicorn
from conftest import random_four_rooms_windows
from PIL import Image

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
SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "labelling_page.png"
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


@pytest.fixture
def served(tmp_path):
    """A queue with windows of two lengths, served by uvicorn on a free loopback port."""
    db = tmp_path / "feedback.sqlite"
    queue = FeedbackQueue(db)
    run = queue.ensure_run("rooms", label_budget=40)
    windows = random_four_rooms_windows(5, seed=1)
    short = random_four_rooms_windows(1, window_len=6, seed=2)  # a 6-step window
    queue.enqueue(run, windows + short, priorities=[0.2, 0.3, 0.1, 0.4, 0.05, 0.9])
    queue.record_figures(
        run, 4096, {"rp_val_loss": 0.183, "labels_used": 30.0, "fits": 3.0, "rp_truth_corr": 0.777}
    )
    server = uvicorn.Server(
        uvicorn.Config(create_app(Settings(db=db)), host="127.0.0.1", port=0, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 15
    while not server.started:
        assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
        time.sleep(0.05)
    port = server.servers[0].sockets[0].getsockname()[1]
    yield f"http://127.0.0.1:{port}", queue
    server.should_exit = True
    thread.join(10)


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
            assert Image.open(io.BytesIO(gif.body())).n_frames == row.length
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
            page.wait_for_timeout(2200)  # a few frames in, so the screenshot shows the trail
            SCREENSHOT.parent.mkdir(exist_ok=True)
            page.screenshot(path=str(SCREENSHOT), full_page=True)

            page.click("#change-name")
            page.fill("#name", MARKUP)
            page.click("#name-form button[type=submit]")
            assert page.inner_text("#labeller-name") == MARKUP
            assert page.eval_on_selector("#labeller-name", "el => el.children.length") == 0
        finally:
            browser.close()
