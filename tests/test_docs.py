"""The generated pages are their sources rendered: rerun the generator a failure names, then commit both."""

from __future__ import annotations

import dataclasses
import re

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


def test_the_postgres_page_latency_table_is_web_matrix_json_rendered() -> None:
    text = report.POSTGRES.read_text()
    assert report.render_postgres(text) == text, "run `python -m benchmarks.report --write`"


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


def test_results_md_is_its_template_rendered() -> None:
    from experiments import results_md

    page = results_md.HEADER + results_md.render(results_md.TEMPLATE.read_text())
    assert page == results_md.OUT.read_text(), "run `python -m experiments.results_md`"


def test_the_readme_results_at_a_glance_are_the_committed_outputs_rendered() -> None:
    """Every figure the README states comes from a committed file, with the command that wrote it beside it."""
    from experiments import results_md

    text = results_md.README.read_text()
    assert results_md.render_readme(text) == text, "run `python -m experiments.results_md`"


def test_the_readme_stays_short_and_its_links_resolve() -> None:
    from experiments import results_md

    text = results_md.README.read_text()
    assert len(text) < 11_000, "the README is the front page: move detail to a page under docs/"
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text)
    assert links and all((results_md.ROOT / link).exists() for link in links), links
    hashes = re.findall(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", text)
    assert not hashes, "the README names no commits; a figure's source is a committed file"


def _readme_snippet(name: str) -> str:
    from experiments import results_md

    blocks = re.findall(r"```python\n(.*?)```", results_md.README.read_text(), re.S)
    return next(b for b in blocks if name in b)


@pytest.mark.parametrize("scorer", ["people", "simulated"])
def test_the_readme_own_env_snippet_runs(tmp_path, monkeypatch, scorer) -> None:
    """The README's snippet as written, shortened to two rollouts (and with the CI section's scorer)."""
    from rp_callback.queue import FeedbackQueue

    code = (
        _readme_snippet("class Corridor")
        .replace("learn(50_000", "learn(1_024")
        .replace("label_budget=100", "label_budget=20")
    )
    if scorer == "simulated":
        code = _readme_snippet("SimulatedScorer(") + code.replace("scorer=None,", "scorer=scorer,")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {"__name__": "readme"})
    counts = FeedbackQueue(tmp_path / "runs/corridor/feedback.sqlite", create=False).counts()
    if scorer == "people":
        assert counts["labels"] == 0 and counts["pending"] > 0  # queued for the page
    else:
        assert counts["labels"] > 0 and (tmp_path / "runs/corridor/rp.pt").is_file()
