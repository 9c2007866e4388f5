import json

import pytest

from experiments.label_curve import CurveArgs, main, points


def _study(folder, runs):
    folder.mkdir()
    (folder / "results.json").write_text(json.dumps({"runs": runs}))


def test_a_series_is_one_point_per_condition_at_its_label_count(tmp_path):
    run = {"condition": "b50", "labels_used": 50}
    _study(
        tmp_path / "a",
        [
            {**run, "success": 1.0},
            {**run, "success": 0.5},
            {"condition": "b25", "labels_used": 25, "success": 0.0},
        ],
    )
    name, pts = points(f"mine={tmp_path / 'a'}:b50,{tmp_path / 'a'}:b25")
    assert name == "mine"
    assert [
        (p["labels"], p["success_mean"], p["success_min"], p["solved_seeds"], p["seeds"]) for p in pts
    ] == [
        (25, 0.0, 0.0, 0, 1),
        (50, 0.75, 0.5, 1, 2),
    ]
    rows = main(CurveArgs(series=(f"mine={tmp_path / 'a'}:b50",), out=str(tmp_path / "out")))
    assert rows[0]["labels"] == 50
    assert (tmp_path / "out" / "curve.png").stat().st_size > 0
    assert "| mine | 0.75 (1/2) |" in (tmp_path / "out" / "table.md").read_text()


def test_a_wrong_series_says_what_to_give(tmp_path):
    _study(tmp_path / "a", [{"condition": "b50", "labels_used": 50, "success": 1.0}])
    with pytest.raises(ValueError, match="NAME=DIR:CONDITION"):
        points("no-equals-sign")
    with pytest.raises(ValueError, match="a study's output"):
        points(f"x={tmp_path / 'missing'}:b50")
    with pytest.raises(ValueError, match="no runs of condition 'b99'"):
        points(f"x={tmp_path / 'a'}:b99")
