"""Serve the labelling page: ``python -m webui --db runs/rooms/feedback.sqlite [--host 127.0.0.1] [--port 8000]``.

``--db`` is the queue file, or a database URL (``postgresql+psycopg://user@host:5432/db``) that many trainers
write; ``--workers N`` serves from N processes, which share one GIF cache in the queue; each builds the GIFs
of the next ``--prefetch`` windows in line (16; 0: none) before they are asked for.

``--task`` and ``--rubric`` state what good behaviour is and how to score a window for every run served, in
place of what each run stored (``FeedbackConfig.task``, ``rubric``): for runs that stored none, or to say it
better; without them each run shows its own.

Installed, the same is ``trajectory-feedback serve --db ...`` (``trajectory-feedback --version`` prints the
package's version). The token can come from the environment (``WEBUI_TOKEN``) instead of ``--token``, which
keeps it out of ``ps``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
from typing import Any

from rp_callback import __version__

WEB_MODULES = {"fastapi", "jinja2", "pydantic", "pydantic_settings", "starlette", "uvicorn"}
WORKER_SETTINGS = "TRAJECTORY_FEEDBACK_WORKER_SETTINGS"  # how --workers hands the settings to each process
WEB_EXTRA = (
    'the labelling page needs the web extra: pip install "trajectory-feedback[web]" (".[web]" in a checkout)'
)


def parse_args(argv: list[str] | None = None, prog: str = "python -m webui") -> dict[str, object]:
    """The command line as ``Settings`` fields (only those given, so ``WEBUI_*`` variables fill the rest)."""
    p = argparse.ArgumentParser(prog=prog, description=__doc__)
    p.add_argument(
        "--db",
        required=True,
        help="the queue the trainers write: a SQLite file, or a database URL "
        "(postgresql+psycopg://user:password@host:5432/db)",
    )
    p.add_argument("--workers", type=int, help="server processes (default 1); they share the GIF cache")
    p.add_argument("--host", help="address to bind (default 127.0.0.1; anything else needs --token)")
    p.add_argument("--port", type=int, help="TCP port (default 8000)")
    p.add_argument("--token", help="labeller token required on scores (or set WEBUI_TOKEN)")
    p.add_argument("--lease-seconds", type=float, help="how long a shown window stays with its labeller")
    p.add_argument("--run", help="serve only this run's windows")
    p.add_argument(
        "--renderer",
        dest="renderers",
        action="append",
        metavar="MODULE[:FUNCTION]",
        help="a renderer plug-in: import MODULE (it may register gymnasium envs), then call "
        "FUNCTION(registry); repeatable",
    )
    p.add_argument("--frame-ms", type=int, help="GIF milliseconds per step, where the renderer sets none")
    p.add_argument(
        "--prefetch",
        type=int,
        metavar="N",
        help="each process builds the GIFs of the next N windows ahead of demand (default 16; 0: none)",
    )
    p.add_argument(
        "--task",
        help='what the agent should do, shown for every run in place of the run\'s own ("": none); '
        "default: each run's own",
    )
    p.add_argument(
        "--rubric",
        help='how to score a window, shown for every run in place of the run\'s own ("": none); '
        "default: each run's own",
    )
    p.add_argument("--log-level", default="warning", help="uvicorn log level (default warning)")
    args = vars(p.parse_args(argv))
    return {k: v for k, v in args.items() if v is not None}


def main(argv: list[str] | None = None, prog: str = "python -m webui") -> int:
    """Builds the settings, refuses an unsafe exposure, and runs uvicorn until interrupted."""
    args = parse_args(argv, prog)
    try:  # the web extra is optional: a trainer-only install has none of these
        import uvicorn
        from pydantic import ValidationError

        from labeller.renderers import PluginError
        from webui.app import create_app
        from webui.settings import Settings
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] not in WEB_MODULES:
            raise
        print(f"{prog}: {WEB_EXTRA} ({e})", file=sys.stderr)
        return 2
    log_level = str(args.pop("log_level"))
    if args.get("renderers") and "" not in sys.path:  # a console script: import plug-ins from here too,
        sys.path.insert(0, os.getcwd())  # as `python -m webui` and uvicorn's module:app do
    try:
        settings = Settings(**args)  # type: ignore[arg-type]
    except ValidationError as e:
        msgs = "; ".join(str(err["msg"]).removeprefix("Value error, ") for err in e.errors())
        print(f"{prog}: {msgs}", file=sys.stderr)
        return 2
    from rp_callback.db import QueueFileError, describe

    try:
        # In this process too: a bad plug-in or database stops here, once.
        app = create_app(settings)
    except (PluginError, QueueFileError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    shown = describe(settings.db)
    print(f"labelling page: http://{settings.host}:{settings.port}/  (queue {shown})", flush=True)
    access_log = log_level in ("info", "debug", "trace")
    run: dict[str, Any] = dict(
        host=settings.host, port=settings.port, log_level=log_level, access_log=access_log
    )
    if settings.workers == 1:
        warm(app)
        settle()
        uvicorn.run(app, **run)
        return 0
    app.state.queue.dispose()  # each worker opens its own connections
    os.environ[WORKER_SETTINGS] = worker_settings(settings)  # the token stays out of ps
    from webui import workers

    if not workers.supported():  # uvicorn's workers, on one shared socket
        uvicorn.run(workers.APP, factory=True, workers=settings.workers, **run)
        return 0
    options = {"log_level": log_level, "access_log": access_log}
    try:
        return workers.Workers(settings.workers, settings.host, settings.port, options).run()
    except OSError as e:
        print(f"{prog}: cannot listen on {settings.host}:{settings.port}: {e}", file=sys.stderr)
        return 2


def _plain(settings: Any) -> dict[str, Any]:
    """The settings as JSON-able values, the token in clear (``model_dump`` would mask it)."""
    values = settings.model_dump(mode="json")
    values["token"] = None if settings.token is None else settings.token.get_secret_value()
    return values


def worker_settings(settings: Any) -> str:
    """What ``worker_app`` builds its app from: the settings, as JSON."""
    return json.dumps({"settings": _plain(settings)})


def worker_app() -> Any:
    """The app of one ``--workers`` process, from what ``main`` put in the environment (``worker_settings``)."""
    from webui.app import create_app
    from webui.settings import Settings

    raw = os.environ.get(WORKER_SETTINGS)
    if raw is None:
        raise RuntimeError(
            f"worker_app is started by `python -m webui --workers N`, which sets {WORKER_SETTINGS}"
        )
    given = json.loads(raw)
    app = create_app(Settings(**given["settings"]))
    warm(app)
    settle()
    return app


def warm(app: Any) -> None:
    """Does before the first labeller what a process's first requests would do once: the queue's pooled
    connections opened, its ORM mappers configured, its reads compiled, each live run's introduction read.

    Cold, a worker's first lease took 70-100 ms (in a trace of 16 labellers asking at once), and every
    labeller that worker held waited behind it. Read-only: nothing in the queue changes.
    """
    import contextlib

    from webui.deps import QUEUE_THREADS

    served = app.state.served
    queue = served.queue
    try:
        for engine in queue.engines:
            with contextlib.ExitStack() as held:  # opened together, so each thread finds one in the pool
                for _ in range(QUEUE_THREADS):
                    held.enter_context(engine.connect())
        for run in queue.runs():
            if run.finished_at is None and run.id is not None:
                served.intros.run(run.id)
        queue.window_meta(0, with_gif=True)
        queue.window_meta(0)
    except Exception as e:  # the first requests do it instead, as they always did
        import logging

        logging.getLogger(__name__).warning(
            "warming the queue's connections failed (the first requests will be slower): %s", e
        )


def settle() -> None:
    """Collects the garbage of start-up, then leaves every object alive now out of later collections.

    A server process holds some 100,000 objects once its app is built (the web stack, numpy, the renderers).
    Python's full collections walk them all: about 75 ms on a slow core, during which the process serves
    nothing; they come every few thousand allocations, so the first burst of labellers, and now and then a
    later one, waited for one. Frozen (``gc.freeze``), start-up's objects are never walked again; what
    requests allocate is collected as before.
    """
    gc.collect()
    gc.freeze()


def cli(argv: list[str] | None = None) -> int:
    """The ``trajectory-feedback`` console script: ``serve`` takes the options of ``python -m webui``."""
    p = argparse.ArgumentParser(
        prog="trajectory-feedback",
        description="Trajectory feedback for Stable-Baselines3. Training runs in your own script "
        "(rp_callback.TrajectoryFeedbackCallback); this command serves the page where people score.",
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    commands.add_parser(
        "serve",
        add_help=False,  # its options, --help included, are parsed by main()
        help="serve the labelling page over a queue file (serve --help lists the options)",
    )
    known, rest = p.parse_known_args(argv)
    assert known.command == "serve"  # the only command; argparse refuses any other
    return main(rest, prog="trajectory-feedback serve")


if __name__ == "__main__":
    sys.exit(main())
