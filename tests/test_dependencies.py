"""Dependencies point one way: ``webui -> labeller -> rp_callback``, and the library never imports the studies.

Every import statement of every library module is read (an AST walk, so imports inside functions and under
``TYPE_CHECKING`` count too).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# What each top-level package may import of the project's own packages.
ALLOWED = {
    "rp_callback": {"rp_callback"},
    "labeller": {"rp_callback", "labeller"},
    "webui": {"rp_callback", "labeller", "webui"},
}
PROJECT = {"rp_callback", "labeller", "webui", "experiments", "benchmarks", "tests", "tools"}


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """(top-level package, line) of every absolute import in a module."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out |= {(alias.name.split(".")[0], node.lineno) for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add((node.module.split(".")[0], node.lineno))
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_library_imports_point_one_way(package):
    bad = [
        f"{path.relative_to(ROOT)}:{line} imports {top}"
        for path in sorted((ROOT / package).rglob("*.py"))
        for top, line in sorted(imported_packages(path))
        if top in PROJECT and top not in ALLOWED[package]
    ]
    assert not bad, "imports against the direction webui -> labeller -> rp_callback:\n" + "\n".join(bad)


def test_the_walk_sees_imports_inside_functions(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from experiments.envs import GOAL\n    import webui.app\n")
    assert {top for top, _ in imported_packages(module)} == {"experiments", "webui"}


@pytest.mark.parametrize("module", ["webui.app", "labeller", "rp_callback.queue", "rp_callback.dataset"])
def test_the_page_and_the_queue_load_without_torch_or_sb3(module):
    # A web worker, a labeller or an export needs the database layer only: torch alone would add seconds to
    # every start and some hundred MB to every worker (rp_callback's own names are imported on first use).
    code = f"import sys, {module}; print(sorted({{'torch', 'stable_baselines3'}} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]", f"importing {module} loads {out.stdout.strip()}"


def test_the_package_names_load_on_first_use():
    import rp_callback

    assert rp_callback.TrajectoryFeedbackCallback.__module__ == "rp_callback.callback"
    assert rp_callback.score_to_target(10.0) == 1.0 and "RewardModel" in dir(rp_callback)
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        rp_callback.Nope  # noqa: B018
    assert set(rp_callback.__all__) == {*rp_callback._HOME, "__version__"}
