"""The app factory: one FastAPI app over the queue the trainers write (a SQLite file or a database server)."""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from labeller.renderers import RendererPlugin, RendererRegistry, load_entry_points, load_plugin
from rp_callback import __version__
from rp_callback.queue import FeedbackQueue, QueueUnavailableError
from webui.api import router
from webui.deps import Served, SettingsDep, served_run
from webui.gifs import GifStore, Prefetcher
from webui.intro import Intros
from webui.settings import Settings
from webui.writes import WriteLock

HERE = Path(__file__).parent
MAX_BODY_BYTES = 64 * 1024  # a label or a skip is a few dozen bytes
VERSION = __version__  # one version, read once from the package metadata
log = logging.getLogger("webui")


class BodyLimit:
    """Refuses request bodies over ``limit`` bytes with 413, by Content-Length or while streaming."""

    def __init__(self, app: ASGIApp, limit: int = MAX_BODY_BYTES) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.limit):
            await self._too_large(send)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.limit:
                raise _TooLarge
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._too_large(send)

    async def _too_large(self, send: Send) -> None:
        body = f'{{"detail": "the request body is over {self.limit} bytes; a score is a few dozen"}}'.encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [(b"content-type", b"application/json")],
            }
        )
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


class InFlight:
    """How many HTTP requests the process is serving (``CountInFlight`` counts them), so background work (the
    GIF prefetcher) can wait for a moment with none."""

    def __init__(self) -> None:
        self._n = 0
        self._lock = threading.Lock()
        self._idle = threading.Event()
        self._idle.set()

    def enter(self) -> None:
        with self._lock:
            self._n += 1
            self._idle.clear()

    def leave(self) -> None:
        with self._lock:
            self._n -= 1
            if self._n == 0:
                self._idle.set()

    def wait_idle(self, timeout: float) -> bool:
        """Waits up to ``timeout`` seconds for no request in flight; True if there is none."""
        return self._idle.wait(timeout)


class CountInFlight:
    """Counts each HTTP request in ``in_flight`` while it is served."""

    def __init__(self, app: ASGIApp, in_flight: InFlight) -> None:
        self.app, self.in_flight = app, in_flight

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        self.in_flight.enter()
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight.leave()


def readable_errors(errors: list[dict]) -> tuple[str, list[dict]]:
    """One line saying what is wrong with a request, and the per-field list (without echoing inputs)."""
    fields, parts = [], []
    for err in errors:
        loc = [p for p in err.get("loc", ()) if p != "body"]
        msg = str(err.get("msg", "invalid"))
        if err.get("type") == "json_invalid":
            msg = 'the body is not valid JSON; send e.g. {"score": 7, "labeller": "ada"}'
        fields.append({"loc": loc, "msg": msg, "type": str(err.get("type", ""))})
        parts.append(f"{'.'.join(map(str, loc))}: {msg}" if loc else msg)
    return "; ".join(parts) or "malformed request", fields


async def _validation_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    detail, fields = readable_errors(list(exc.errors()))
    return JSONResponse(status_code=422, content={"detail": detail, "errors": fields})


async def _queue_unavailable(_request: Request, exc: Exception) -> JSONResponse:
    """The queue's database server stayed away past the queue's retries: 503, and the request may be sent
    again (nothing it did was stored twice)."""
    return JSONResponse(status_code=503, content={"detail": str(exc)}, headers={"Retry-After": "5"})


def renderer_registry(settings: Settings, renderers: Sequence[RendererPlugin] = ()) -> RendererRegistry:
    """The built-in renderers, then every installed plug-in (entry points), ``settings.renderers``
    (``--renderer``) and ``renderers``, in that order, so a later one replaces an earlier one for the same env.

    Raises:
        labeller.renderers.PluginError: a ``--renderer`` plug-in cannot be loaded (a broken installed one is
            logged and left out).
    """
    registry = RendererRegistry()
    for problem in load_entry_points(registry):
        log.warning("renderer plug-in left out: %s", problem)
    for spec in settings.renderers:
        load_plugin(spec, registry)
    for plugin in renderers:
        plugin(registry)
    return registry


def create_app(settings: Settings, renderers: Sequence[RendererPlugin] = ()) -> FastAPI:
    """The labelling app: page, JSON API (documented at ``/docs``) and static files.

    Opens the queue at ``settings.db`` (WAL, busy timeout; created if missing unless ``create_db`` is off), so
    the web server may start before the trainer. ``renderers``: plug-in functions called with the renderer
    registry, as ``--renderer module:function`` is (``renderer_registry``). While the app runs (its lifespan),
    a thread builds the GIFs of the next ``settings.prefetch`` windows ahead of demand (``Prefetcher``).
    """
    registry = renderer_registry(settings, renderers)
    queue = FeedbackQueue(settings.db, create=settings.create_db)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.prefetcher.start()
        try:
            yield
        finally:
            await run_in_threadpool(app.state.prefetcher.stop)
            queue.dispose()  # close pooled connections, so the WAL is checkpointed on the way out
            app.state.write_lock.close()

    app = FastAPI(
        title="Trajectory feedback labeller",
        summary="Score short windows of an agent's behaviour 1..10 while it trains.",
        version=VERSION,
        lifespan=lifespan,
        # FastAPI's own OpenTelemetry, off: with no provider set up it does nothing, yet it checked for one on
        # every request (older FastAPI releases keep the argument as an unused extra)
        telemetry={"tracing": False, "metrics": False, "logs": False},
    )
    app.state.settings = settings
    app.state.queue = queue
    app.state.run_ids = {}
    app.state.write_lock = WriteLock(queue.path)
    app.state.gifs = GifStore(
        queue,
        registry,
        frame_ms=settings.frame_ms,
        last_frame_ms=settings.last_frame_ms,
        memory_items=settings.gif_memory_items,
        write_lock=app.state.write_lock,
    )
    app.state.intros = Intros(app.state.gifs)
    in_flight = InFlight()
    app.state.prefetcher = Prefetcher(
        app.state.gifs,
        settings.prefetch,
        scope=lambda: served_run(settings, queue, app.state.run_ids),
        idle=in_flight.wait_idle,
    )
    app.state.served = Served(
        settings, queue, app.state.gifs, app.state.prefetcher, app.state.intros, app.state.write_lock
    )
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(QueueUnavailableError, _queue_unavailable)
    app.add_middleware(BodyLimit)
    app.add_middleware(CountInFlight, in_flight=in_flight)
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=HERE / "static"), name="static")
    templates = Jinja2Templates(directory=HERE / "templates")

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page(request: Request, settings: SettingsDep) -> HTMLResponse:
        return templates.TemplateResponse(
            request,
            "index.html",
            {
                "token_required": settings.token is not None,
                "poll_ms": int(settings.poll_seconds * 1000),
                "run": settings.run,
                "db_name": queue.short_name,
            },
        )

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon() -> FileResponse:  # browsers ask for it whatever the page links
        return FileResponse(HERE / "static" / "favicon.svg", media_type="image/svg+xml")

    return app
