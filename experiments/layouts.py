"""The four-rooms layouts the studies use, drawn: what ``FourRoomsEnv(layout=n)`` makes.

    python -m experiments.layouts                      # layouts 0-9 and 100-104 -> results/layouts/layouts.png
    python -m experiments.layouts --layouts 0,7,42     # any others

Layout 0 is the report's map; layouts 1.. come from ``experiments.envs.four_rooms_layout``. Studies tune on
layouts 0-9 (``TUNING``) and report on 100-104 (``HELD_OUT``) as well, which no setting is ever tuned on.
Each panel shows the walls, the goal (green), the start (red) and the start's shortest-path distance to the
goal. Writes ``<out>/layouts.png`` and ``<out>/layouts.json`` (each layout's wall row and column, doors, goal and start).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from experiments.cli import parse_args
from experiments.envs import FourRoomsEnv, draw_four_rooms
from experiments.outputs import write_json

TUNING = tuple(range(10))
HELD_OUT = tuple(range(100, 105))


@dataclass
class LayoutArgs:
    layouts: str = ",".join(map(str, TUNING + HELD_OUT))  # comma-separated layout numbers
    out: str = "results/layouts"
    columns: int = 5


def role(layout: int) -> str:
    """What a layout is for in the studies: ``"tuning"``, ``"held out"`` or ``""`` (neither)."""
    return "tuning" if layout in TUNING else "held out" if layout in HELD_OUT else ""


def run(a: LayoutArgs) -> list[dict[str, object]]:
    """Draws the layouts and writes the figure and their description; returns the description."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layouts = [int(n) for n in a.layouts.split(",") if n.strip()]
    rows = -(-len(layouts) // a.columns)
    fig, axes = plt.subplots(rows, a.columns, figsize=(2.1 * a.columns, 2.3 * rows), squeeze=False)
    info = []
    for ax, layout in zip(axes.flat, layouts, strict=False):
        env = FourRoomsEnv(layout=layout)
        distance = int(env.dist[env.start])
        ax.imshow(draw_four_rooms(env.walls, env.goal, env.start, cell_pixels=1), interpolation="nearest")
        ax.set_title(
            f"layout {layout} ({role(layout) or 'other'})\nstart {distance} moves from goal", fontsize=8
        )
        info.append({"layout": layout, "role": role(layout), "start_distance": distance,
                     **dataclasses.asdict(env.rooms)})  # fmt: skip
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_frame_on(False)
    fig.tight_layout()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "layouts.png", dpi=90)
    plt.close(fig)
    write_json(out / "layouts.json", info)
    return info


if __name__ == "__main__":
    for row in run(parse_args(LayoutArgs, doc=__doc__)):
        print(json.dumps({k: row[k] for k in ("layout", "role", "start_distance", "goal", "start")}))
