"""The labellers table and the diagnostic plots in a real browser (Debian's chromium, as test_browser.py)."""

import os

import pytest
from test_browser import _require_browser, signed_in_page
from test_labeller_qc import HOSTILE, _qc_queue

from webui.app import create_app
from webui.settings import Settings

pytestmark = pytest.mark.browser


def test_the_page_flags_bad_labellers_and_draws_the_diagnostics(tmp_path):
    _require_browser()

    db = tmp_path / "feedback.sqlite"
    _qc_queue(db)
    app = create_app(Settings(db=db, renderers=["experiments.renderers:register"]))
    with signed_in_page(app, "ada", 1400) as page:
        page.wait_for_function("() => document.querySelectorAll('#labellers tbody tr').length === 6")
        names = page.eval_on_selector_all("#labellers td.name", "tds => tds.map(td => td.title)")
        assert HOSTILE in names and names[:3] == ["contrary", "fair", "random"]
        assert page.locator("#labellers img, #labeller-flags img").count() == 0  # a name is text only
        flags = page.inner_text("#labeller-flags")
        assert "constant: gives every window the same score (7)" in flags
        assert "random: the model cannot explain their scores" in flags
        assert page.locator("#labellers tr.flagged").count() >= 3
        assert not page.is_visible("#plot-time")  # the diagnostics start closed
        page.click("#diagnostics summary")
        page.wait_for_function("() => document.querySelectorAll('#plot-scatter circle').length === 60")
        assert page.locator("#plot-time polyline").count() == 6
        assert page.locator("#plot-hist rect[fill]").count() >= 6
        assert page.locator("#plot-legend .swatch").count() == 6
        assert page.is_visible("#plot-potential") and page.locator("#plot-potential rect").count() > 50
        if os.environ.get("QC_SCREENSHOT"):  # to look at the panel by eye
            page.locator("#progress").screenshot(path=os.environ["QC_SCREENSHOT"])
