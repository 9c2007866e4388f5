"""FastAPI dependencies: the app's queue, GIF store, prefetcher and settings, the run scope, and the token check.

They are ``async`` because they only read the app's state: FastAPI runs a plain ``def`` dependency in its
thread pool, one hop per dependency per request, which shows up in latency with many labellers at once.
"""

from __future__ import annotations

import hmac
import threading
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request
from starlette.concurrency import run_in_threadpool

from rp_callback.queue import FeedbackQueue
from webui.gifs import GifStore, Prefetcher
from webui.settings import Settings

NO_RUN = 0  # run ids start at 1: a scope that matches nothing (the named run does not exist yet)


async def get_settings(request: Request) -> Settings:
    """The settings the app was made with."""
    return request.app.state.settings


async def get_queue(request: Request) -> FeedbackQueue:
    """The queue the app opened in ``create_app``."""
    return request.app.state.queue


async def get_gifs(request: Request) -> GifStore:
    """The app's GIF store."""
    return request.app.state.gifs


async def get_prefetcher(request: Request) -> Prefetcher:
    """The app's GIF prefetcher (``webui.gifs.Prefetcher``), woken after each lease."""
    return request.app.state.prefetcher


async def get_write_lock(request: Request) -> threading.Lock:
    """The lock the app's writes to the queue take, one at a time.

    SQLite admits one writer and makes the others retry with growing sleeps (the busy timeout), which with
    many labellers at once left some requests waiting seconds; queueing on a lock in the process is fairer.
    """
    return request.app.state.write_lock


SettingsDep = Annotated[Settings, Depends(get_settings)]
WriteLockDep = Annotated[threading.Lock, Depends(get_write_lock)]
QueueDep = Annotated[FeedbackQueue, Depends(get_queue)]
GifsDep = Annotated[GifStore, Depends(get_gifs)]
PrefetcherDep = Annotated[Prefetcher, Depends(get_prefetcher)]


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


async def run_scope(request: Request, settings: SettingsDep, queue: QueueDep) -> int | None:
    """The run id the app serves (``served_run``); reads the queue only until the run's id is known."""
    known: dict[str, int] = request.app.state.run_ids
    if settings.run is None or settings.run in known:
        return served_run(settings, queue, known)
    return await run_in_threadpool(served_run, settings, queue, known)


RunDep = Annotated[int | None, Depends(run_scope)]


async def require_token(
    settings: SettingsDep,
    x_labeller_token: Annotated[str | None, Header(description="the labeller token, when one is set")] = None,
) -> None:
    """Refuses a state-changing request without the right ``X-Labeller-Token`` (when a token is set)."""
    if settings.token is None:
        return
    expected = settings.token.get_secret_value().encode()
    if x_labeller_token is None or not hmac.compare_digest(x_labeller_token.encode(), expected):
        raise HTTPException(
            status_code=401,
            detail="missing or wrong X-Labeller-Token header: ask whoever runs the server for the labeller token",
        )
