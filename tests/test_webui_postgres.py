"""The page's API tests (``test_webui.py``) again, with the queue on the PostgreSQL server."""

import pytest
from test_webui import *  # noqa: F403  (the same tests, collected here with the fixture below)


@pytest.fixture
def db(postgres):
    url = postgres.database()
    yield url
    postgres.drop(url)
