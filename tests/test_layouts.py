"""``python -m experiments.layouts``: the figure of the layouts the studies use."""

import json

from experiments import layouts
from experiments.envs import four_rooms_layout


def test_the_figure_draws_the_layouts_asked_for_and_names_their_roles(tmp_path):
    info = layouts.run(layouts.LayoutArgs(layouts="0,7,101,300", out=str(tmp_path), columns=2))
    assert (tmp_path / "layouts.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "layouts.json").read_text()) == json.loads(json.dumps(info))
    assert [r["role"] for r in info] == ["tuning", "tuning", "held out", ""]
    assert info[2]["goal"] == four_rooms_layout(101).goal and info[0]["start_distance"] == 43


def test_tuning_and_held_out_layouts_never_overlap():
    assert set(layouts.TUNING) == set(range(10)) and set(layouts.HELD_OUT) == set(range(100, 105))
    assert not set(layouts.TUNING) & set(layouts.HELD_OUT)
