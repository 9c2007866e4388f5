import io
import json
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from conftest import random_four_rooms_windows
from fastapi.testclient import TestClient
from PIL import Image
from pydantic import ValidationError

from experiments.renderers import register
from rp_callback.queue import FeedbackQueue
from rp_callback.window import Window
from webui.app import create_app
from webui.settings import Settings

TOKEN = "a-long-random-labeller-token"


@pytest.fixture
def db(tmp_path):
    return tmp_path / "feedback.sqlite"


@pytest.fixture
def queue(db):
    q = FeedbackQueue(db)
    run = q.ensure_run("rooms", env_id="FourRooms-v0", label_budget=40)
    windows = random_four_rooms_windows(6)
    q.enqueue(run, windows, priorities=[0.1, 0.5, 0.3, 0.9, 0.2, 0.4])
    return q


def _client(db, **kw):
    return TestClient(create_app(Settings(db=db, **kw), renderers=[register]))


@pytest.fixture
def client(db, queue):
    return _client(db)


def _next(client, who="ada", **kw):
    res = client.post("/api/next", json={"labeller": who}, **kw)
    assert res.status_code == 200, res.text
    return res.json()["window"]


def _label(client, window_id, score=7, who="ada", **kw):
    return client.post(f"/api/windows/{window_id}/label", json={"score": score, "labeller": who}, **kw)


def test_next_gives_the_highest_priority_window_and_no_truth(client, queue):
    win = _next(client)
    assert win["id"] == 4  # priority 0.9
    assert set(win) == {
        *("id", "run_id", "run", "length", "gif_url", "lease_expires", "legend", "task", "rubric"),
        *("examples", "episode_step", "episode_end", "context_frames"),
    }
    assert win["run"] == "rooms" and win["task"] is None and win["context_frames"] == 0
    assert win["length"] == queue.window(4).length
    assert _next(client)["id"] == 4  # a reload gets the same lease back


@pytest.mark.parametrize("score", [5.5, "7", True, False, 0, 11, -3, None, 10.5, [7], {"v": 7}])
def test_scores_must_be_integers_from_1_to_10(client, score):
    res = _label(client, 4, score=score)
    assert res.status_code == 422
    assert "score" in res.json()["detail"]
    assert res.json()["errors"][0]["loc"] == ["score"]


def test_a_whole_json_number_is_a_score(client, queue):
    res = _label(client, 4, score=7.0)  # JSON has one number type: 7.0 is 7, while 7.5 is refused
    assert res.status_code == 201 and res.json()["score"] == 7


@pytest.mark.parametrize("score", [1, 10])
def test_the_ends_of_the_scale_are_accepted(client, queue, score):
    res = _label(client, 4, score=score)
    assert res.status_code == 201, res.text
    assert res.json() == {
        "label_id": res.json()["label_id"],
        "window_id": 4,
        "score": score,
        "labeller": "ada",
        "repeated": False,
    }


@pytest.mark.parametrize(
    "body",
    [
        '{"score": 7, "labeller": ',
        "not json",
        '{"score": 7}',
        '{"score": 7, "labeller": ""}',
        '{"score": 7, "labeller": "   "}',
        '{"score": 7, "labeller": "\\u3000\\ufeff"}',  # whitespace as JSON Schema has it
        '{"score": 7, "labeller": " ' + "a" * 100 + ' "}',  # the limit is on the name as sent
        '{"score": 7, "labeller": "a", "truth": 1}',
    ],
)
def test_malformed_bodies_get_a_readable_422(client, body):
    res = client.post("/api/windows/4/label", content=body, headers={"Content-Type": "application/json"})
    assert res.status_code == 422
    detail = res.json()["detail"]
    assert isinstance(detail, str) and len(detail) > 5


def test_a_label_stores_labeller_score_and_seconds(client, queue):
    res = client.post("/api/windows/2/label", json={"score": 3, "labeller": " bo ", "seconds": 4.5})
    assert res.status_code == 201
    (scored,) = queue.labels_since(0)
    assert (scored.window_id, scored.score) == (2, 3.0)
    assert queue.counts()["labelled"] == 1
    assert (
        client.post("/api/windows/2/label", json={"score": 3, "labeller": "bo", "seconds": -1}).status_code
        == 422
    )


def test_unknown_window_is_404(client):
    assert _label(client, 999).status_code == 404
    assert client.get("/api/windows/999/gif").status_code == 404
    assert client.post("/api/windows/999/skip", json={"labeller": "ada"}).status_code == 404
    assert "no window" in _label(client, 999).json()["detail"]


def test_second_score_is_409(client):
    assert _label(client, 3, 5).status_code == 201
    res = _label(client, 3, 6, who="bo")
    assert res.status_code == 409 and "already" in res.json()["detail"]
    assert client.post("/api/windows/3/skip", json={"labeller": "bo"}).status_code == 409
    assert _label(client, 3, 6).status_code == 409  # the same labeller, another score: still a conflict


def test_a_retried_label_is_acknowledged_once_and_stored_once(client, queue):
    first = _label(client, 4, 7)
    again = _label(client, 4, 7)  # the client lost the first response and retries
    assert first.status_code == 201 and again.status_code == 200 and again.json()["repeated"] is True
    assert again.json()["label_id"] == first.json()["label_id"]
    assert sum(1 for lab in queue.labels_since(0) if lab.window_id == 4) == 1


def test_skip_sets_the_window_aside(client, queue):
    win = _next(client)
    res = client.post(f"/api/windows/{win['id']}/skip", json={"labeller": "ada"})
    assert res.status_code == 200 and res.json()["status"] == "skipped"
    assert _next(client)["id"] != win["id"]
    assert queue.counts()["skipped"] == 1


def test_expired_lease_returns_the_window_to_the_pool(db, queue):
    # long enough that a loaded CI machine answers the second request inside it
    client = _client(db, lease_seconds=2.0)
    first = _next(client, "ada")["id"]
    leased = time.monotonic()  # the lease runs out 2 s after the server took it, so by 2 s after this at most
    assert _next(client, "bo")["id"] != first  # the lease holds
    time.sleep(max(0.0, leased + 2.2 - time.monotonic()))
    assert _next(client, "cy")["id"] == first  # expired: the highest priority window again


def test_concurrent_labellers_never_share_a_window(client):
    names = [f"labeller-{i}" for i in range(6)]
    with ThreadPoolExecutor(6) as pool:
        got = list(pool.map(lambda n: _next(client, n)["id"], names))
    assert len(set(got)) == 6
    assert _next(client, "late") is None  # all six are leased
    # asking again, each keeps their own window
    assert [_next(client, n)["id"] for n in names] == got


def test_gif_has_one_frame_per_step_and_is_cached(client, queue):
    w = queue.window(1)
    mask = np.zeros_like(w.mask)
    mask[:4] = True
    short = Window(w.obs, w.actions, w.next_obs, mask, w.render_states, w.truth)
    (short_id,) = queue.enqueue(1, [short], [0.0])
    for wid, length in ((1, w.length), (short_id, 4)):
        res = client.get(f"/api/windows/{wid}/gif")
        assert res.status_code == 200
        assert res.headers["content-type"] == "image/gif"
        assert Image.open(io.BytesIO(res.content)).n_frames == length + 1  # the start, then each step
    again = client.get("/api/windows/1/gif")
    assert again.content == client.get("/api/windows/1/gif").content
    with queue.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT COUNT(*) FROM gifs").scalar_one() == 2


def test_a_gif_another_worker_built_comes_with_its_window_in_one_read(db, queue, monkeypatch):
    builder = create_app(Settings(db=db), renderers=[register]).state.gifs
    other = create_app(Settings(db=db), renderers=[register])  # another worker: nothing in memory
    built = builder.gif(4)

    def refused(*_args):
        raise AssertionError("the GIF was read a second time")

    monkeypatch.setattr(other.state.queue, "cached_gif", refused)
    view = other.state.gifs.view(4)
    assert view.id == 4 and other.state.gifs.in_memory(4) == built


def test_a_worker_is_warmed_before_its_first_labeller_and_nothing_stored_changes(db, queue):
    from webui.__main__ import warm
    from webui.deps import QUEUE_THREADS

    app = create_app(Settings(db=db), renderers=[register])
    before = queue.counts(1)
    warm(app)
    assert 1 in app.state.intros._runs  # the live run's introduction, read
    for engine in (app.state.queue.engine, app.state.queue.fast_engine):
        assert engine.pool.checkedin() >= QUEUE_THREADS  # connections open, waiting in the pool
    assert queue.counts(1) == before


def test_a_window_without_render_states_gets_the_observation_plot(client, queue):
    w = queue.window(1)
    (wid,) = queue.enqueue(1, [Window(w.obs, w.actions, w.next_obs, w.mask)], [0.0])
    res = client.get(f"/api/windows/{wid}/gif")
    assert res.status_code == 200 and Image.open(io.BytesIO(res.content)).n_frames == w.length


def test_stats_show_progress_and_rp_figures_but_never_ground_truth(client, queue):
    queue.record_figures(1, 1000, {"rp_val_loss": 0.25, "labels_used": 1.0, "rp_truth_corr": 0.9})
    _label(client, 4, 8)
    s = client.get("/api/stats").json()
    assert (s["labelled"], s["pending"], s["label_budget"]) == (1, 5, 40)
    assert s["labels_per_minute"] > 0
    keys = {m["key"] for m in s["metrics"]}
    assert "rp_val_loss" in keys and "rp_truth_corr" not in keys
    assert "truth" not in client.get("/api/stats").text and "truth" not in client.get("/").text


def test_stats_say_when_the_trainer_waits_and_when_the_run_has_finished(client, queue):
    s = client.get("/api/stats").json()
    assert (s["finished"], s["waiting_for_labels"], s["trainer_seen_s"], s["labels_used"]) == (
        False,
        False,
        None,
        None,
    )
    assert (s["progress"], s["seconds_left"], s["labels_still_useful"]) == (None, None, 40)
    figures = {"waiting_for_labels": 6.0, "labels_used": 3.0, "progress": 0.25, "seconds_left": 181.4}
    queue.record_figures(1, 500, figures)
    s = client.get("/api/stats").json()
    assert s["waiting_for_labels"] and s["labels_used"] == 3 and 0 <= s["trainer_seen_s"] < 5
    assert (s["progress"], s["seconds_left"], s["labels_still_useful"]) == (0.25, 181, 40)
    held = _next(client)["id"]
    queue.finish_run(1)
    s = client.get("/api/stats").json()
    assert s["finished"] and not s["waiting_for_labels"]
    assert (s["seconds_left"], s["labels_still_useful"]) == (None, 0)  # a finished run uses no more labels
    assert _next(client) is None  # a finished run's windows are offered no more ...
    assert (s["pending"], s["leased"]) == (0, 0)  # ... so none of them is waiting or being scored
    assert queue.counts(1)["pending"] == 5 and queue.window_row(held).status == "leased"


def test_a_finished_run_leaves_the_waiting_windows_of_a_live_one_counted(client, queue):
    live = queue.ensure_run("live")
    queue.enqueue(live, random_four_rooms_windows(2, seed=5), [0.1, 0.2])
    queue.finish_run(1)
    s = client.get("/api/stats").json()
    assert (s["pending"], s["finished"]) == (2, False)


def test_run_scope(db, queue):
    other = queue.ensure_run("other", label_budget=5)
    queue.enqueue(other, random_four_rooms_windows(1, seed=3), [5.0])
    client = _client(db, run="rooms")
    assert _next(client)["run_id"] == 1
    assert client.get("/api/stats").json()["label_budget"] == 40
    assert _next(_client(db, run="not-yet"), "bo") is None


def test_token_guards_state_changes(db, queue):
    client = _client(db, token=TOKEN)
    assert client.post("/api/next", json={"labeller": "ada"}).status_code == 401
    assert (
        client.post("/api/next", json={"labeller": "ada"}, headers={"X-Labeller-Token": "nope"}).status_code
        == 401
    )
    assert _label(client, 4).status_code == 401
    win = _next(client, headers={"X-Labeller-Token": TOKEN})
    assert _label(client, win["id"], headers={"X-Labeller-Token": TOKEN}).status_code == 201
    assert client.get(f"/api/windows/{win['id']}/gif").status_code == 200  # reads need no token
    assert client.get("/api/stats").status_code == 200


def test_exposed_host_needs_a_token(db):
    with pytest.raises(ValidationError, match="token"):
        Settings(db=db, host="0.0.0.0")
    with pytest.raises(ValidationError, match="empty"):
        Settings(db=db, token="")
    assert Settings(db=db, host="0.0.0.0", token=TOKEN).host == "0.0.0.0"
    assert Settings(db=db, host="::1").host == "::1"


def test_page_and_openapi(client):
    page = client.get("/")
    assert page.status_code == 200 and "labeller.js" in page.text
    assert client.get("/static/labeller.js").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert {
        "/api/next",
        "/api/windows/{window_id}/gif",
        "/api/windows/{window_id}/label",
        "/api/stats",
    } <= set(paths)


@pytest.mark.parametrize(
    "path",
    [
        "/api/windows/..%2F..%2Fetc%2Fpasswd/label",
        "/api/windows/1;DROP TABLE labels/label",
        "/api/windows/1.5/label",
    ],
)
def test_hostile_window_ids_are_422_and_change_nothing(client, queue, path):
    before = queue.counts()
    res = client.post(path, json={"score": 7, "labeller": "eve"})
    assert res.status_code in (404, 422) and "detail" in res.json()
    assert queue.counts() == before


def test_oversized_bodies_are_refused(client, queue):
    wid = client.post("/api/next", json={"labeller": "eve"}).json()["window"]["id"]
    big = '{"score": 7, "labeller": "' + "x" * 70_000 + '"}'
    res = client.post(f"/api/windows/{wid}/label", content=big, headers={"content-type": "application/json"})
    assert res.status_code == 413 and "bytes" in res.json()["detail"]
    assert queue.counts()["labels"] == 0
    assert client.post(f"/api/windows/{wid}/label", json={"score": 7, "labeller": "eve"}).status_code == 201


def test_a_run_says_what_good_means_with_example_windows_drawn_like_its_own(db):
    from experiments import four_rooms_rubric as rubric

    q = FeedbackQueue(db)
    examples = [e.to_json() for e in rubric.examples(10)]
    assert [e["score"] for e in examples] == [10.0, 6.0, 1.0] and all("truth" not in e for e in examples)
    config = {"task": rubric.TASK, "rubric": rubric.RUBRIC, "examples": examples}
    run = q.create_run("rooms", env_id="FourRooms-v0", label_budget=5, config=config)
    q.enqueue(run, random_four_rooms_windows(1), [0.5])
    client = _client(db)
    win = _next(client)
    assert (win["task"], win["rubric"], win["examples"]) == (rubric.TASK, rubric.RUBRIC, 3)
    info = client.get(f"/api/runs/{run}").json()
    assert (info["name"], info["task"], info["rubric"], info["finished"]) == (
        "rooms",
        rubric.TASK,
        rubric.RUBRIC,
        False,
    )
    assert [(e["index"], e["score"]) for e in info["examples"]] == [(0, 10.0), (1, 6.0), (2, 1.0)]
    assert "5 or 6" in info["rubric"] and "door" in info["examples"][0]["why"]
    gif = client.get(info["examples"][0]["gif_url"])
    assert gif.status_code == 200 and gif.headers["content-type"] == "image/gif"
    assert Image.open(io.BytesIO(gif.content)).n_frames == 11  # the start, then each of its 10 steps
    assert client.get(f"/api/runs/{run}/examples/3/gif").status_code == 404
    assert client.get("/api/runs/99").status_code == 404
    assert _client(db, run="other").get(f"/api/runs/{run}").status_code == 404  # not served there


def test_a_run_without_a_rubric_has_no_examples(client, queue):
    info = client.get("/api/runs/1").json()
    assert (info["task"], info["rubric"], info["examples"]) == (None, None, [])
    assert _next(client)["examples"] == 0


def test_the_favicon_is_served_and_linked(client):
    res = client.get("/favicon.ico")
    assert res.status_code == 200 and res.headers["content-type"].startswith("image/svg+xml")
    assert 'rel="icon"' in client.get("/").text


def _shown(client, run):
    """The task and rubric the page shows for the run: with its next window, and in its introduction."""
    win, info = _next(client), client.get(f"/api/runs/{run}").json()
    return (win["task"], win["rubric"]), (info["task"], info["rubric"])


def test_the_servers_task_and_rubric_are_shown_in_place_of_the_runs_own(db):
    q = FeedbackQueue(db)
    bare = q.create_run("bare", env_id="FourRooms-v0", label_budget=5)
    stated = q.create_run(
        "stated", env_id="FourRooms-v0", label_budget=5, config={"task": "its own task", "rubric": "its own"}
    )
    for run in (bare, stated):
        q.enqueue(run, random_four_rooms_windows(1), [0.5])
    mine = ("Reach the green goal.", "10: every step closer; 1: every step away.")
    for run in (bare, stated):
        settings = Settings(db=db, run=q.run_by_id(run).name, task=mine[0], rubric=mine[1])
        client = TestClient(create_app(settings, [register]))
        assert _shown(client, run) == (mine, mine)
    own = _client(db, run="stated")
    assert _shown(own, stated) == (("its own task", "its own"),) * 2  # no flag: the run's own
    none = TestClient(create_app(Settings(db=db, run="stated", task="", rubric=None), [register]))
    assert _shown(none, stated) == ((None, "its own"),) * 2  # "": no task; the rubric stays the run's
    assert _client(db, run="bare").get(f"/api/runs/{bare}").json()["task"] is None
    assert json.loads(q.run_by_id(stated).config_json or "{}")["task"] == "its own task"  # stored as it was


def test_the_command_line_states_the_task_and_rubric_for_one_server_or_several_workers(db, monkeypatch):
    import uvicorn

    from webui import __main__ as entry
    from webui import workers

    q = FeedbackQueue(db)
    run = q.ensure_run("rooms", env_id="FourRooms-v0", label_budget=5)
    q.enqueue(run, random_four_rooms_windows(2), [0.5, 0.4])
    served: list = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.append(app))
    monkeypatch.setenv(entry.WORKER_SETTINGS, "")  # main sets it for the workers; gone after the test
    argv = ["--db", str(db), "--renderer", "experiments.renderers:register", "--task", " Reach the goal. "]
    assert entry.parse_args([*argv, "--rubric", "1..10"])["rubric"] == "1..10"
    assert entry.main([*argv, "--rubric", "10: closer, 1: away"]) == 0
    client = TestClient(served.pop())
    assert _shown(client, run) == (("Reach the goal.", "10: closer, 1: away"),) * 2
    monkeypatch.setattr(workers.Workers, "run", lambda self: served.append((workers.APP, self.n)) or 0)
    assert entry.main(["--db", str(db), "--workers", "2", "--task", "Reach the goal."]) == 0
    assert served.pop() == ("webui.__main__:worker_app", 2)  # each worker builds its app from the environment
    import gc

    try:
        worker = TestClient(entry.worker_app())
        assert gc.get_freeze_count() > 0  # start-up's objects are left out of later collections
    finally:
        gc.unfreeze()
    assert worker.get(f"/api/runs/{run}").json()["task"] == "Reach the goal."
    assert worker.get(f"/api/runs/{run}").json()["rubric"] is None  # no --rubric: the run's own (none)


def _gif_keys(queue, ids):
    """Each window's cached GIF key (None: no GIF cached)."""
    return {i: queue.window_meta(i).gif_key for i in ids}


def _wait_for(condition, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_upcoming_is_the_lease_order_less_the_windows_whose_gif_is_cached(queue):
    assert queue.upcoming(4) == [4, 2, 6, 3] == queue.upcoming(4, run_id=1)  # priority, highest first
    assert queue.upcoming(0) == [] and queue.upcoming(10, run_id=99) == []
    assert queue.upcoming(3, exclude=[2]) == [4, 6, 3]
    queue.store_gif(2, "bars@300/1200ms", b"GIF89a")
    queue.store_gif(2, "bars@300/1200ms", b"GIF89a, built again")  # by another worker at the same time
    assert queue.cached_gif(2, "bars@300/1200ms") == b"GIF89a"  # the first one stored is kept
    assert queue.upcoming(3, without_gif_key="bars@300/1200ms") == [4, 6]  # of the next 3, those uncached
    assert queue.upcoming(3, without_gif_key={"other", "bars@300/1200ms"}) == [4, 6]
    assert queue.upcoming(3, without_gif_key="other") == [4, 2, 6]  # cached under another key: rebuilt
    assert queue.next_window("ada", lease_seconds=1.5) == 4
    leased = time.monotonic()  # the lease runs out by 1.5 s after this
    assert queue.upcoming(2) == [2, 6]  # leased: not next in line ...
    time.sleep(max(0.0, leased + 1.7 - time.monotonic()))
    assert queue.upcoming(2) == [4, 2]  # ... until its lease runs out
    other = queue.ensure_run("other")
    queue.enqueue(other, random_four_rooms_windows(1, seed=4), [5.0])
    assert queue.upcoming(1) == [7] and queue.upcoming(1, run_id=1) == [4]
    queue.finish_run(other)
    assert queue.upcoming(1) == [4]  # a finished run's windows are leased no more


def test_the_next_windows_gifs_are_built_ahead_of_any_request(db, queue):
    order = [4, 2, 6, 3, 5, 1]  # the fixture's windows in lease order
    with TestClient(create_app(Settings(db=db, prefetch=3), [register])) as client:
        _wait_for(lambda: all(_gif_keys(queue, order[:3]).values()))
        time.sleep(0.6)  # a few more passes: nothing past the next 3
        assert not any(_gif_keys(queue, order[3:]).values())
        gifs = client.app.state.gifs
        assert all(gifs.in_memory(i) for i in order[:3])  # the lease and the GIF request find them built
        assert _next(client)["id"] == 4
        _wait_for(lambda: _gif_keys(queue, [3])[3] is not None)  # the line moved up: the 4th is built
        assert _gif_keys(queue, [5, 1]) == {5: None, 1: None}
        res = client.get("/api/windows/4/gif")
        assert res.status_code == 200 and Image.open(io.BytesIO(res.content)).n_frames == 11
    with queue.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT COUNT(*) FROM gifs").scalar_one() == 4


def test_prefetch_0_builds_nothing_ahead(db, queue):
    with TestClient(create_app(Settings(db=db, prefetch=0), [register])) as client:
        time.sleep(0.8)  # several prefetch intervals
        assert not any(_gif_keys(queue, range(1, 7)).values())
        assert _next(client)["id"] == 4  # built when leased, as before
        time.sleep(0.5)
        assert [i for i, key in _gif_keys(queue, range(1, 7)).items() if key] == [4]


class _Broken:
    name = "broken-v1"

    def __call__(self, request):
        raise RuntimeError("this renderer always fails")


def test_a_window_that_cannot_be_drawn_does_not_stop_the_prefetcher(db, queue):
    broken = queue.ensure_run("broken", env_id="Broken-v0")
    (bad,) = queue.enqueue(broken, random_four_rooms_windows(1, seed=9), [5.0])  # first in line
    plugins = [register, lambda r: r.register("Broken-v0", _Broken())]
    with TestClient(create_app(Settings(db=db, prefetch=3), plugins)) as client:
        gifs = client.app.state.gifs
        _wait_for(lambda: bad in gifs.failed and all(_gif_keys(queue, [4, 2, 6]).values()))
        assert "this renderer always fails" in gifs.failed[bad] and _gif_keys(queue, [bad])[bad] is None
        assert client.app.state.prefetcher._thread.is_alive()
        res = client.post("/api/next", json={"labeller": "ada"}).json()
        assert res["window"]["id"] == 4 and res["unshown"] == []  # passed over before it was offered
        _wait_for(lambda: _gif_keys(queue, [3])[3] is not None)  # and the prefetcher goes on


def test_prefetch_is_a_setting_an_environment_variable_and_a_flag(db, monkeypatch):
    from webui import __main__ as entry

    assert Settings(db=db).prefetch == 16
    assert entry.parse_args(["--db", str(db), "--prefetch", "0"])["prefetch"] == 0
    monkeypatch.setenv("WEBUI_PREFETCH", "4")
    assert Settings(db=db).prefetch == 4
    with pytest.raises(ValidationError, match="prefetch"):
        Settings(db=db, prefetch=-1)
