"""Repeats: labelled windows shown again, within the budget, and the agreement figures measured on them."""

import csv
import math
import os

import pytest
from conftest import random_four_rooms_windows
from fastapi.testclient import TestClient
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from experiments.renderers import register
from labeller.people import Panel, Person
from labeller.scorer import SimulatedScorer
from rp_callback import TrajectoryFeedbackCallback
from rp_callback.config import FeedbackConfig
from rp_callback.labellers import logger_key
from rp_callback.queue import FeedbackQueue
from rp_callback.repeats import Agreement, RepeatPicker, ScorePairs, open_digests, repeat_count
from webui.app import create_app
from webui.settings import Settings

HOSTILE = 'bob <b>"the builder"</b>/and\nnewline'


def _run(tmp_path, env=None, steps=2048, scorer=None, **kw):
    """A small PPO run on four rooms whose windows a noisy scorer labels in-process, logging to a CSV."""
    env = env if env is not None else make_vec_env("FourRooms-v0", n_envs=4, seed=0)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=1, seed=0)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    kw = {"label_budget": 20, "repeat_fraction": 0.2, "repeat_min_delay": 0, "seed": 0, "max_epochs": 5, **kw}
    fb = TrajectoryFeedbackCallback(
        db=tmp_path / "q.sqlite",
        scorer=scorer or SimulatedScorer("noisy", -10, 10, noise_std=1.0, seed=0),
        **kw,
    )
    model.learn(steps, callback=fb)
    return fb


def _windows(queue: FeedbackQueue, run_id: int) -> list:
    """Every window row of the run, oldest first."""
    rows, i = [], 1
    while (row := queue.window_row(i)) is not None:
        rows.append(row) if row.run_id == run_id else None
        i += 1
    return rows


def _repeats(queue: FeedbackQueue, run_id: int) -> list:
    """The run's windows whose digest an earlier window of the run has."""
    seen, out = set(), []
    for row in _windows(queue, run_id):
        if row.digest in seen:
            out.append(row)
        seen.add(row.digest)
    return out


def _last_logged(tmp_path) -> dict[str, str]:
    """The last row of the run's CSV log, the figures it left blank dropped."""
    with open(tmp_path / "log" / "progress.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: v for k, v in rows[-1].items() if v != ""}


def _asserts_never_of_a_pending_window(queue: FeedbackQueue, run_id: int) -> None:
    """Each repeat was queued after every earlier copy of its window had its label."""
    rows = _windows(queue, run_id)
    for k, row in enumerate(rows):
        for earlier in rows[:k]:
            if earlier.digest == row.digest:
                label = queue.label_of(earlier.id)
                assert label is not None and label.created_at <= row.created_at, (earlier.id, row.id)


def test_repeats_are_the_share_asked_count_against_the_budget_and_reach_the_fit_and_the_logger(tmp_path):
    fb = _run(tmp_path)
    queue, run = fb.queue, fb.run_id
    counts = queue.counts(run)
    assert sum(v for k, v in counts.items() if k != "labels") == 20 == counts["labels"]  # the whole budget
    repeats = _repeats(queue, run)
    assert len(repeats) == fb.figures["repeats_queued"] and 3 <= len(repeats) <= 5  # ~0.2 of 20
    _asserts_never_of_a_pending_window(queue, run)
    assert len(fb.labels) == 20  # a repeat's label is a sample of its own
    header = (tmp_path / "log" / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("pairs", "mean_abs_diff", "correlation"):
        assert f"feedback/agreement/test_retest/{key}" in header, key
    assert fb.figures["agreement/test_retest/pairs"] == len(repeats)
    assert fb.figures["agreement/inter_labeller/pairs"] == 0  # one scorer
    assert queue.latest_figures(run)["agreement/test_retest/pairs"] == len(repeats)  # stored for the page


def test_the_same_seed_gives_the_same_repeats(tmp_path):
    runs = [_run(tmp_path / str(i)) for i in range(2)]
    seen = [[(s.window.digest(), s.score) for s in fb.queue.labels_since(0, fb.run_id)] for fb in runs]
    assert seen[0] == seen[1] and len({d for d, _ in seen[0]}) < len(seen[0])


def test_the_dedupe_still_drops_accidental_duplicates_when_repeats_bypass_it(tmp_path):
    env = make_vec_env("FourRooms-v0", n_envs=4, seed=0, env_kwargs={"max_steps": 3})  # few distinct clips
    fb = _run(tmp_path, env=env, label_budget=50, repeat_fraction=0.3)
    queue, run = fb.queue, fb.run_id
    assert fb.figures["duplicates_dropped"] > 100  # the same clip, seen again and again, is not asked again
    extra = _repeats(queue, run)
    assert len(extra) == fb.figures["repeats_queued"] > 0  # every window asked twice is a deliberate repeat
    _asserts_never_of_a_pending_window(queue, run)
    assert len(_windows(queue, run)) == 50 and 13 <= len(extra) <= 17  # ~0.3 of 50


def test_a_panel_scores_repeats_by_several_people_and_the_api_serves_the_agreement(tmp_path):
    people = (Person("ada"), Person("bob", noise_std=1.5))
    fb = _run(tmp_path, scorer=Panel(people, seed=0), repeat_fraction=0.5, label_budget=24)
    client = TestClient(create_app(Settings(db=tmp_path / "q.sqlite"), renderers=[register]))
    res = client.get(f"/api/runs/{fb.run_id}/labellers")
    assert res.status_code == 200 and "NaN" not in res.text
    out = res.json()
    assert out["labels"] == 24 and out["repeats"] == len(_repeats(fb.queue, fb.run_id)) >= 8
    total = out["test_retest"]["pairs"] + out["inter_labeller"]["pairs"]
    assert total >= out["repeats"] and out["inter_labeller"]["pairs"] > 0  # a repeat may go to another
    by = {row["name"]: row for row in out["labellers"]}
    assert (
        by["ada"]["with_others"]["pairs"]
        == by["bob"]["with_others"]["pairs"]
        == out["inter_labeller"]["pairs"]
    )
    assert (
        by["ada"]["test_retest"]["pairs"] + by["bob"]["test_retest"]["pairs"] == out["test_retest"]["pairs"]
    )
    if by["ada"]["test_retest"]["pairs"]:
        assert by["ada"]["test_retest"]["mean_abs_diff"] == 0  # noise-free: the same score again
    assert fb.figures["agreement/inter_labeller/pairs"] == out["inter_labeller"]["pairs"]
    logged = _last_logged(tmp_path)  # each labeller's own agreement, as the API gives it
    for name in ("ada", "bob"):
        for kind in ("test_retest", "with_others"):
            want = by[name][kind]
            assert float(logged[f"feedback/labeller/{name}/{kind}/pairs"]) == want["pairs"], (name, kind)
            for fig in ("mean_abs_diff", "correlation"):
                key = f"feedback/labeller/{name}/{kind}/{fig}"
                if want[fig] is None:
                    assert key not in logged, key
                else:
                    assert float(logged[key]) == pytest.approx(want[fig]), key


def _repeated_queue(db) -> tuple[FeedbackQueue, int, list]:
    """Six windows ada scored; four of them queued again, three scored (two by ada, one by bob)."""
    q = FeedbackQueue(db)
    run = q.ensure_run("rooms", env_id="FourRooms-v0", label_budget=12)
    windows = random_four_rooms_windows(6, seed=4)
    ids = q.enqueue(run, windows, [0.0] * 6)
    for wid, s in zip(ids, [2, 4, 6, 8, 9, 3], strict=True):
        q.label(wid, s, "ada")
    again = q.enqueue(run, windows[:4], [0.0] * 4)  # repeats: the same windows, new rows
    for wid, s, who in zip(again[:3], [3, 4, 9], ["ada", "ada", "bob"], strict=True):
        q.label(wid, s, who)
    return q, run, windows


def test_the_api_pairs_repeats_on_sqlite_and_postgresql(db_url):
    q, run, windows = _repeated_queue(db_url)
    assert open_digests(q, run) == {windows[3].digest()}  # the fourth is still waiting
    out = TestClient(create_app(Settings(db=db_url), renderers=[register])).get(f"/api/runs/{run}/labellers")
    assert out.status_code == 200 and "NaN" not in out.text
    got = out.json()
    assert (got["labels"], got["repeats"]) == (9, 3)
    assert got["test_retest"] == {"pairs": 2, "mean_abs_diff": 0.5, "correlation": None}  # |2-3|, |4-4|
    assert got["inter_labeller"]["pairs"] == 1 and got["inter_labeller"]["mean_abs_diff"] == 3.0  # |6-9|
    by = {row["name"]: row for row in got["labellers"]}
    assert by["ada"]["test_retest"]["pairs"] == 2 and by["bob"]["test_retest"]["pairs"] == 0
    assert (
        by["bob"]["with_others"]
        == by["ada"]["with_others"]
        == {
            "pairs": 1,
            "mean_abs_diff": 3.0,
            "correlation": None,
        }
    )


def test_a_noisy_scorers_retest_difference_is_what_its_noise_implies_and_the_discrete_scorers_is_zero():
    windows = random_four_rooms_windows(300, seed=1)
    keys = [w.digest() for w in windows] * 2
    for noise in (1.0, 2.0):
        scorer = SimulatedScorer("noisy", -10, 10, noise_std=noise, seed=2)  # noise drawn per call
        scores = [scorer.score(w) for w in windows] + [scorer.score(w) for w in windows]
        a = ScorePairs.of(keys, [scorer.name] * 600, scores).test_retest()
        # The difference of two N(0, noise) draws has mean |.| 2 noise / sqrt(pi); clipping at 1 and 10 and
        # rounding move it a little.
        assert a.pairs == 300 and a.mean_abs_diff == pytest.approx(
            2 * noise / math.sqrt(math.pi), abs=0.25 * noise
        )
        assert a.correlation is not None and 0 < a.correlation < 1
    discrete = SimulatedScorer("discrete", -10, 10)
    scores = [discrete.score(w) for w in windows] * 2
    a = ScorePairs.of(keys, ["d"] * 600, scores).test_retest()
    assert a.mean_abs_diff == 0.0 and a.correlation == pytest.approx(1.0, abs=1e-12)  # 1 up to rounding


def test_a_panel_may_give_a_repeat_to_another_person(tmp_path):
    q = FeedbackQueue(tmp_path / "q.sqlite")
    run = q.ensure_run("rooms")
    windows = random_four_rooms_windows(40, seed=2)
    panel = Panel((Person("ada"), Person("bob"), Person("cy")), seed=0)
    for _ in range(2):
        q.enqueue(run, windows, [0.0] * 40)
        panel.label_pending(q, run)
    labels = q.labels_since(0, run)
    pairs = ScorePairs.of(
        [s.window.digest() for s in labels], [s.labeller for s in labels], [s.score for s in labels]
    )
    assert pairs.test_retest().pairs + pairs.inter_labeller().pairs == 40
    assert pairs.inter_labeller().pairs > 15 and pairs.test_retest().mean_abs_diff == 0.0


def test_agreement_figures_count_pairs_and_stay_finite():
    keys = ["a", "a", "b", "b", "b", "c", None, None]
    who = ["ada", "ada", "ada", "bob", "bob", "ada", "ada", "ada"]
    scores = [5, 7, 3, 3, 9, 1, 2, 2]
    pairs = ScorePairs.of(keys, who, scores)
    assert pairs.test_retest() == Agreement(2, 4.0, None)  # (5, 7) and bob's (3, 9); unknown keys never pair
    assert pairs.inter_labeller() == Agreement(2, 3.0, None)  # ada's 3 with bob's 3 and 9
    assert pairs.with_others("bob") == Agreement(2, 3.0, None)
    assert repeat_count(keys) == 3
    assert Agreement.of([5, 5, 5], [5, 5, 5]) == Agreement(3, 0.0, None)  # no spread: no r, never NaN
    assert Agreement.of([1, 2, 3], [1, 2, 3]).correlation == pytest.approx(1.0)
    assert ScorePairs.of([], [], []).logger_figures() == {}
    assert set(pairs.logger_figures()) == {
        "agreement/test_retest/pairs",
        "agreement/test_retest/mean_abs_diff",
        "agreement/inter_labeller/pairs",
        "agreement/inter_labeller/mean_abs_diff",
    }


def test_each_labellers_agreement_is_logged_under_a_safe_key():
    keys = ["a", "a", "b", "b", "b", "c", "d"]
    who = ["ada", "ada", "ada", HOSTILE, HOSTILE, "ada", "cy"]
    scores = [5, 7, 3, 3, 9, 1, 4]
    figures = ScorePairs.of(keys, who, scores).labeller_figures()
    bob = f"labeller/{logger_key(HOSTILE)}"
    assert figures == {
        "labeller/ada/test_retest/pairs": 1.0,  # (5, 7)
        "labeller/ada/test_retest/mean_abs_diff": 2.0,
        "labeller/ada/with_others/pairs": 2.0,  # ada's 3 with the other's 3 and 9
        "labeller/ada/with_others/mean_abs_diff": 3.0,
        f"{bob}/test_retest/pairs": 1.0,  # (3, 9)
        f"{bob}/test_retest/mean_abs_diff": 6.0,
        f"{bob}/with_others/pairs": 2.0,
        f"{bob}/with_others/mean_abs_diff": 3.0,
    }  # cy scored no window twice, nor one someone else scored: no figures
    assert all(k.count("/") == 3 for k in figures)
    assert ScorePairs.of([], [], []).labeller_figures() == {}
    many = ScorePairs.of(["a", "a", "b", "b", "c", "c"], ["ada"] * 6, [1, 2, 5, 5, 9, 10])
    assert many.labeller_figures()["labeller/ada/test_retest/correlation"] == pytest.approx(
        many.test_retest("ada").correlation
    )


def test_a_window_is_drawn_again_only_once_min_delay_labels_came_in_after_its_latest():
    windows = random_four_rooms_windows(8, seed=8)
    picker = RepeatPicker(0.5, seed=0, min_delay=3)
    picker.add_labelled(windows[0])
    for w in windows[1:3]:
        assert picker.draw(8, set()) == []  # 0, then 1 label after the first window's
        picker.add_labelled(w)
    assert picker.draw(8, set()) == []  # 2 labels after it: not yet
    picker.add_labelled(windows[3])
    assert [w.digest() for w in picker.draw(8, set())] == [windows[0].digest()]  # 3 after it
    picker.add_labelled(windows[0])  # scored again: it waits again, while the others go on waiting
    digests = [w.digest() for w in windows]
    assert [w.digest() for w in picker.draw(8, set())] == [digests[1]]  # 3 after its label
    for w, ready in ((windows[4], {1, 2}), (windows[5], {1, 2, 3}), (windows[6], {0, 1, 2, 3})):
        picker.add_labelled(w)
        assert {w.digest() for w in picker.draw(8, set())} == {digests[i] for i in ready}
    assert digests[0] not in {w.digest() for w in picker.draw(8, {digests[0]})}  # still open: never


def test_a_run_never_shows_a_window_again_within_repeat_min_delay_labels_of_its_last(tmp_path):
    fb = _run(tmp_path, label_budget=40, repeat_fraction=0.3, repeat_min_delay=8)
    labels = fb.queue.labels_since(0, fb.run_id)
    assert len(labels) == 40
    last: dict[str, int] = {}
    gaps = []
    for n, s in enumerate(labels):
        d = s.window.digest()
        if d in last:
            gaps.append(n - last[d] - 1)  # the run's labels in between
        last[d] = n
    assert len(gaps) == fb.figures["repeats_queued"] > 0 and min(gaps) >= 8, gaps
    _asserts_never_of_a_pending_window(fb.queue, fb.run_id)


@pytest.mark.parametrize("bad", [-1, 2.5, "20", True, None])
def test_a_repeat_min_delay_that_is_not_a_whole_number_of_labels_is_refused(bad):
    with pytest.raises(ValueError, match="repeat_min_delay must be a whole number of labels >= 0"):
        FeedbackConfig(repeat_min_delay=bad)
    assert FeedbackConfig(repeat_min_delay=0).repeat_min_delay == 0
    assert FeedbackConfig().repeat_min_delay == 20


def test_the_picker_owes_the_share_and_never_draws_a_window_still_waiting():
    windows = random_four_rooms_windows(10, seed=5)
    picker = RepeatPicker(0.2, seed=0)
    assert [picker.how_many(5) for _ in range(4)] == [1, 1, 1, 1]
    assert picker.draw(1, set()) == []  # nothing labelled yet: owed to the next gate
    assert picker.how_many(3) == 1  # 0.6 + the 1 owed
    for w in windows[:3]:
        picker.add_labelled(w)
    picker.add_labelled(windows[0])  # labelled again: one window still
    assert len(picker.labelled) == 3
    got = picker.draw(3, {windows[0].digest()})
    assert {w.digest() for w in got} == {windows[1].digest(), windows[2].digest()}
    untouched = RepeatPicker(0.0, seed=0)
    state = untouched.rng.bit_generator.state
    assert untouched.how_many(100) == 0 and untouched.rng.bit_generator.state == state


@pytest.mark.parametrize("bad", [-0.1, 0.6, float("nan")])
def test_a_repeat_fraction_out_of_range_is_refused(bad, tmp_path):
    with pytest.raises(ValueError, match=r"repeat_fraction must be in \[0, 0.5\]"):
        FeedbackConfig(repeat_fraction=bad)
    with pytest.raises(ValueError, match="repeat_fraction"):
        TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", repeat_fraction=bad)


@pytest.mark.browser
def test_the_page_says_how_many_labels_were_repeats(tmp_path):
    from test_browser import _require_browser, signed_in_page

    _require_browser()

    db = tmp_path / "feedback.sqlite"
    _repeated_queue(db)
    app = create_app(Settings(db=db, renderers=["experiments.renderers:register"]))
    with signed_in_page(app, "cy", 1200) as page:
        page.wait_for_function("() => !document.getElementById('repeats-note').hidden")
        note = page.inner_text("#repeats-note")
        assert note.startswith("3 of the 9 labels were repeats") and "label budget" in note
        agreement = page.inner_text("#agreement-note")
        assert "by the same person, 0.5 points apart on average (2 pairs)" in agreement
        assert "by different people, 3.0 points apart on average (1 pair)" in agreement
        cells = page.eval_on_selector_all("#labellers tbody tr", "rs => rs.map(r => r.innerText)")
        assert any(c.startswith("ada") and "0.5 (2)" in c and "3.0 (1)" in c for c in cells), cells
        if os.environ.get("QC_SCREENSHOT"):  # to look at the panel by eye
            page.locator("#progress").screenshot(path=os.environ["QC_SCREENSHOT"])


def test_a_repeat_replaces_the_least_uncertain_picks_and_takes_their_priority(tmp_path):
    fb = TrajectoryFeedbackCallback(db=tmp_path / "q.sqlite", repeat_fraction=0.5, repeat_min_delay=0, seed=0)
    fb._run_id = fb.queue.ensure_run("run")
    labelled, new = random_four_rooms_windows(3, seed=6), random_four_rooms_windows(4, seed=7)
    for w in labelled:
        fb.repeats.add_labelled(w)
    picked, repeats, priorities = fb._with_repeats(new, [0.3, 0.1, 0.4, 0.2])
    assert [w.digest() for w in picked] == [new[2].digest(), new[0].digest()]  # the most uncertain kept
    assert len(repeats) == 2 and {w.digest() for w in repeats} <= set(fb.repeats.labelled)
    assert priorities == [0.4, 0.3, 0.2, 0.1]  # the repeats take the priorities of the picks they replaced
