"""FastAPI dependencies: the app's parts as one (``Served``), its settings and queue, the run scope, and the
token check.

They are ``async`` because they only read the app's state: FastAPI runs a plain ``def`` dependency in its
thread pool, one hop per dependency per request, which shows up in latency with many labellers at once.
"""

from __future__ import annotations

import hmac
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, TypeVar

from fastapi import Depends, Header, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from rp_callback.queue import FeedbackQueue
from webui.gifs import GifStore, Prefetcher
from webui.intro import Intros
from webui.settings import Settings
from webui.writes import WriteLock

NO_RUN = 0  # run ids start at 1: a scope that matches nothing (the named run does not exist yet)
# Threads that do the labelling routes' queue work at once, per process: fewer than the queue's pooled
# connections (5), so a burst of labellers never opens and closes connections beyond the pool (each new one
# costs a millisecond and a cold page cache), and two cores are not shared among dozens of busy threads.
QUEUE_THREADS = 4
T = TypeVar("T")


async def get_settings(request: Request) -> Settings:
    """The settings the app was made with."""
    return request.app.state.settings


async def get_queue(request: Request) -> FeedbackQueue:
    """The queue the app opened in ``create_app``."""
    return request.app.state.queue


@dataclass(frozen=True)
class Served:
    """Everything a labelling request works with, as one dependency: the routes labellers call every few
    seconds resolve it once, where one dependency per part cost each request a dependency solve per part."""

    settings: Settings
    queue: FeedbackQueue
    gifs: GifStore
    prefetcher: Prefetcher
    intros: Intros
    writes: WriteLock
    threads: threading.BoundedSemaphore = field(
        default_factory=lambda: threading.BoundedSemaphore(QUEUE_THREADS)
    )

    async def call(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` in the thread pool, as one of at most ``QUEUE_THREADS`` doing queue work at once (a
        thread semaphore, not an event-loop one: the app may be driven from several loops, as tests do)."""

        def bounded() -> T:
            with self.threads:
                return fn(*args)

        return await run_in_threadpool(bounded)


async def get_served(request: Request) -> Served:
    """The app's ``Served`` parts (``create_app``)."""
    return request.app.state.served


ServedDep = Annotated[Served, Depends(get_served)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
QueueDep = Annotated[FeedbackQueue, Depends(get_queue)]


def _run_id(queue: FeedbackQueue, name: str) -> int | None:
    return next((r.id for r in queue.runs() if r.name == name), None)


def served_run(settings: Settings, queue: FeedbackQueue, known: dict[str, int]) -> int | None:
    """The run id the app serves: None for every run, ``NO_RUN`` while ``settings.run`` does not exist yet.
    ``known``: the app's run ids by name, filled in here (a run's id never changes once it exists)."""
    if settings.run is None:
        return None
    if settings.run not in known:
        run_id = _run_id(queue, settings.run)
        if run_id is None:
            return NO_RUN
        known[settings.run] = run_id
    return known[settings.run]


async def run_scope(request: Request, served: ServedDep) -> int | None:
    """The run id the app serves (``served_run``); reads the queue only until the run's id is known."""
    known: dict[str, int] = request.app.state.run_ids
    settings, queue = served.settings, served.queue
    if settings.run is None or settings.run in known:
        return served_run(settings, queue, known)
    return await run_in_threadpool(served_run, settings, queue, known)


RunDep = Annotated[int | None, Depends(run_scope)]


async def require_token(
    served: ServedDep,
    x_labeller_token: Annotated[str | None, Header(description="the labeller token, when one is set")] = None,
) -> None:
    """Refuses a state-changing request without the right ``X-Labeller-Token`` (when a token is set)."""
    settings = served.settings
    if settings.token is None:
        return
    expected = settings.token.get_secret_value().encode()
    if x_labeller_token is None or not hmac.compare_digest(x_labeller_token.encode(), expected):
        raise HTTPException(
            status_code=401,
            detail="missing or wrong X-Labeller-Token header: ask whoever runs the server for the labeller token",
        )
