"""Serve the labelling page: ``python -m webui --db runs/rooms/feedback.sqlite [--host 127.0.0.1] [--port 8000]``.

The token can come from the environment (``WEBUI_TOKEN``) instead of ``--token``, which keeps it out of ``ps``.
"""

from __future__ import annotations

import argparse
import sys

import uvicorn
from pydantic import ValidationError

from webui.app import create_app
from webui.settings import Settings


def parse_args(argv: list[str] | None = None) -> dict[str, object]:
    """The command line as ``Settings`` fields (only those given, so ``WEBUI_*`` variables fill the rest)."""
    p = argparse.ArgumentParser(prog="python -m webui", description=__doc__)
    p.add_argument("--db", required=True, help="the SQLite queue file the trainer writes")
    p.add_argument("--host", help="address to bind (default 127.0.0.1; anything else needs --token)")
    p.add_argument("--port", type=int, help="TCP port (default 8000)")
    p.add_argument("--token", help="labeller token required on scores (or set WEBUI_TOKEN)")
    p.add_argument("--lease-seconds", type=float, help="how long a shown window stays with its labeller")
    p.add_argument("--run", help="serve only this run's windows")
    p.add_argument("--frame-ms", type=int, help="GIF milliseconds per step")
    p.add_argument("--log-level", default="warning", help="uvicorn log level (default warning)")
    args = vars(p.parse_args(argv))
    return {k: v for k, v in args.items() if v is not None}


def main(argv: list[str] | None = None) -> int:
    """Builds the settings, refuses an unsafe exposure, and runs uvicorn until interrupted."""
    args = parse_args(argv)
    log_level = str(args.pop("log_level"))
    try:
        settings = Settings(**args)  # type: ignore[arg-type]
    except ValidationError as e:
        msgs = "; ".join(str(err["msg"]).removeprefix("Value error, ") for err in e.errors())
        print(f"python -m webui: {msgs}", file=sys.stderr)
        return 2
    app = create_app(settings)
    print(f"labelling page: http://{settings.host}:{settings.port}/  (queue {settings.db})", flush=True)
    access_log = log_level in ("info", "debug", "trace")
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=log_level, access_log=access_log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
