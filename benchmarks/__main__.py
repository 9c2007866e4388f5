"""Every benchmark, one after another: ``python -m benchmarks`` (or ``make bench``); ``--quick`` for a smoke run.

Each writes its JSON under ``benchmarks/results/`` and prints its table; a full run then writes
``docs/performance.md`` and the reliability table of ``docs/operations.md`` from them (``benchmarks.report
--write``).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from benchmarks import (
    callback_profile,
    core_bench,
    hopper_render,
    image_bench,
    reliability,
    report,
    web_bench,
)


def main(argv: list[str]) -> None:
    quick = "--quick" in argv
    tmp = Path(tempfile.mkdtemp())  # a smoke run never overwrites the committed figures
    out = (lambda name: ["--out", str(tmp / name)]) if quick else (lambda name: [])
    print("## Core: callback overhead, reward model, queue, scaling")
    core_bench.main((["--quick"] if quick else []) + out("core.json"))
    print("\n## Where the callback's time goes inside a PPO run")
    callback_profile.main((["--quick"] if quick else []) + out("callback_profile.json"))
    print("\n## Agents that see pixels: the callback with PPO's CnnPolicy")
    image_bench.main((["--quick"] if quick else []) + out("image.json"))
    print("\n## Web: GIF build and labelling latency")
    web_bench.main(
        (["--windows", "10", "--rounds", "5", "--max-seconds", "5"] if quick else []) + out("web.json")
    )
    print("\n## Hopper rendering")
    hopper_render.main((["--repeats", "2"] if quick else []) + out("hopper_render.json"))
    print("\n## Reliability: kills and load")
    reliability.main(
        (["--kills", "1", "--server-kills", "1", "--load-seconds", "5"] if quick else [])
        + out("reliability.json")
    )
    if not quick:
        report.main(["--write"])


if __name__ == "__main__":
    main(sys.argv[1:])
