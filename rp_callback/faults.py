"""Crash points for the crash-safety tests: the process kills itself (SIGKILL) at a named point.

Set ``RP_CALLBACK_CRASH_AT=<point>[:<n>]`` to die on the n-th time (default the first) the code passes
``crash_point("<point>")``. The points sit where a crash would hurt most: inside the enqueue transaction
(``enqueue``), in the middle of a reward-model fit (``fit``), between writing a checkpoint's temporary file
and renaming it (``rp_save``, ``agent_save``). Unset (always, outside the tests), a crash point is one dict
lookup.
"""

from __future__ import annotations

import os
import signal

ENV_VAR = "RP_CALLBACK_CRASH_AT"
_hits: dict[str, int] = {}


def crash_point(name: str) -> None:
    """SIGKILLs this process when ``RP_CALLBACK_CRASH_AT`` names this point and its count is reached."""
    spec = os.environ.get(ENV_VAR)
    if not spec:
        return
    point, _, nth = spec.partition(":")
    if point != name:
        return
    _hits[name] = _hits.get(name, 0) + 1
    if _hits[name] >= int(nth or 1):
        os.kill(os.getpid(), signal.SIGKILL)
