"""The generated pages are their sources rendered: rerun the generator a failure names, then commit both."""

from __future__ import annotations

import dataclasses

import pytest

from benchmarks import report
from tools import config_doc


def test_the_performance_page_is_the_committed_benchmark_outputs_rendered() -> None:
    """Every number in docs/performance.md comes from benchmarks/results through the template."""
    page = report.render_page()
    assert page == report.PAGE.read_text(), "run `python -m benchmarks.report --write`"
    assert "{" not in page  # every field filled


def test_the_operations_page_reliability_table_is_reliability_json_rendered() -> None:
    text = report.OPERATIONS.read_text()
    assert report.render_operations(text) == text, "run `python -m benchmarks.report --write`"
    assert "**0 lost**" in text


def test_a_page_without_its_markers_is_refused_with_the_markers_to_paste() -> None:
    with pytest.raises(SystemExit, match="<!-- x: end -->"):
        report.fill_section("no markers here", "x", "body", "`a command`")
    begin = "<!-- x: written by `a command`; edit that, not this -->"
    filled = report.fill_section(f"head\n{begin}\nold\n<!-- x: end -->\ntail", "x", "new", "`a command`")
    assert filled == f"head\n{begin}\nnew\n<!-- x: end -->\ntail"


def test_the_configuration_reference_is_config_py_rendered() -> None:
    page = config_doc.render(config_doc.SOURCE.read_text(encoding="utf-8"))
    assert page == config_doc.PAGE.read_text(encoding="utf-8"), "run `python -m tools.config_doc`"


def test_the_configuration_reference_has_every_field_with_its_default_and_comment() -> None:
    from rp_callback import config

    source = config_doc.SOURCE.read_text(encoding="utf-8")
    for cls in (config.FeedbackConfig, config.RewardNetConfig):
        _, rows = config_doc.fields(source, cls.__name__)
        assert [r.name for r in rows] == [f.name for f in dataclasses.fields(cls)]
        defaults = cls()
        for row in rows:
            if row.default.endswith("()"):  # a default_factory
                continue
            assert eval(row.default, vars(config)) == getattr(defaults, row.name), row.name
            assert row.comment or row.type in config_doc.CLASSES, f"{cls.__name__}.{row.name} has no comment"
