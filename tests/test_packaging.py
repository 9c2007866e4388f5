"""The wheel is the library only and its console script is declared (``test_dependencies.py``: the library
never imports the studies)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LIBRARY = ("rp_callback", "labeller", "webui")
STUDIES = ("experiments", "benchmarks")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    """A wheel built from a copy of the checkout (pip builds in the source folder; the checkout stays clean)."""
    src, out = tmp_path_factory.mktemp("src"), tmp_path_factory.mktemp("wheel")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "results")
    for package in LIBRARY + STUDIES:  # the studies too: the wheel must leave them out, not just lack them
        shutil.copytree(ROOT / package, src / package, ignore=skip)
    cmd = [
        sys.executable,
        "-m",
        "pip",
        "wheel",
        str(src),
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(out),
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    (path,) = out.glob("trajectory_feedback-*.whl")
    return zipfile.ZipFile(path)


def test_the_wheel_ships_the_library_with_its_page_and_types_and_no_studies(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    tops = {n.split("/")[0] for n in names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert tops - dist_info == set(LIBRARY)
    for must in (
        "rp_callback/__init__.py",
        "rp_callback/callback.py",
        "rp_callback/fit_worker.py",  # the background fit's child process imports it from the install
        "rp_callback/queue.py",
        "webui/app.py",
        "webui/templates/index.html",
        "webui/static/labeller.js",
        "webui/static/labeller.css",
    ):
        assert must in names, must
    for package in LIBRARY:
        assert f"{package}/py.typed" in names, package
    assert not any(n.startswith(STUDIES) for n in names)
    assert not any("/tests/" in n or n.startswith("tests/") for n in names)


def test_the_wheel_declares_the_console_script_and_bounded_core_dependencies(wheel: zipfile.ZipFile) -> None:
    (entry_points,) = (n for n in wheel.namelist() if n.endswith(".dist-info/entry_points.txt"))
    text = wheel.read(entry_points).decode()
    assert "[console_scripts]" in text and "trajectory-feedback = webui.__main__:cli" in text
    (metadata,) = (n for n in wheel.namelist() if n.endswith(".dist-info/METADATA"))
    requires = [
        line.removeprefix("Requires-Dist: ")
        for line in wheel.read(metadata).decode().splitlines()
        if line.startswith("Requires-Dist: ")
    ]
    core = [r for r in requires if "extra ==" not in r]
    assert any(r.replace(" ", "").startswith("stable-baselines3<3,>=2.3") for r in core), core
    for study_only in ("matplotlib", "tqdm", "rich"):  # imported by experiments/ and benchmarks/ only
        assert not any(r.startswith(study_only) for r in core), study_only
        assert any(r.startswith(study_only) and 'extra == "studies"' in r for r in requires), study_only


def test_the_console_script_is_the_web_entry_point_and_reports_the_installed_version(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from webui import __main__ as entry
    from webui.app import VERSION

    assert version("trajectory-feedback") == VERSION
    with pytest.raises(SystemExit) as e:
        entry.cli(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"trajectory-feedback {VERSION}"
    with pytest.raises(SystemExit) as e:
        entry.cli(["serve", "--help"])
    assert e.value.code == 0 and "usage: trajectory-feedback serve" in capsys.readouterr().out


def test_serving_without_the_web_extra_says_which_extra_to_install(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from webui import __main__ as entry

    monkeypatch.setitem(sys.modules, "uvicorn", None)  # import uvicorn now raises ModuleNotFoundError
    assert entry.cli(["serve", "--db", "unused.sqlite"]) == 2
    assert 'pip install "trajectory-feedback[web]"' in capsys.readouterr().err
