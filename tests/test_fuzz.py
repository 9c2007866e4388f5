"""Schemathesis fuzzes the API from its own OpenAPI document: whatever it sends, no response is a 5xx and
every response matches the documented schema for its status."""

import tempfile
from pathlib import Path

import schemathesis
from conftest import random_four_rooms_windows
from hypothesis import HealthCheck, settings

from experiments.renderers import register
from rp_callback.queue import FeedbackQueue
from webui.app import create_app
from webui.settings import Settings


def _app():
    db = Path(tempfile.mkdtemp(prefix="fuzz-")) / "feedback.sqlite"
    queue = FeedbackQueue(db)
    run = queue.ensure_run("fuzz", env_id="FourRooms-v0", label_budget=50)
    queue.enqueue(run, random_four_rooms_windows(50), [0.5] * 50)
    return create_app(Settings(db=db), renderers=[register])


schema = schemathesis.openapi.from_asgi("/openapi.json", _app())


@schema.parametrize()
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_input_breaks_the_api(case):
    response = case.call()
    assert response.status_code < 500, (case.method, case.path, response.status_code, response.text[:300])
    case.validate_response(response)
