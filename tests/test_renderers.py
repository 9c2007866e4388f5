"""The renderer contract (``labeller/renderers.py``): the registry, plug-ins by ``--renderer module:function`` and by
entry point, and what a window the page cannot show does to the page."""

from __future__ import annotations

import io
import sys
import textwrap

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from labeller.render import Clip, NoRendererError, Rendered, RenderRequest
from labeller.renderers import (
    ENTRY_POINT_GROUP,
    PluginError,
    RendererRegistry,
    load_entry_points,
    load_plugin,
)
from rp_callback.capture import CLASSIC, ENV, FRAMES, MUJOCO
from rp_callback.queue import FeedbackQueue
from rp_callback.window import Window
from webui import __main__ as entry
from webui.app import create_app
from webui.settings import Settings


class Bars:
    """A renderer written the way a user writes one: one frame per step, a bar as long as the step's state."""

    name = "bars-v1"

    def __call__(self, request: RenderRequest) -> Rendered:
        assert request.states is not None
        frames = np.zeros((len(request.states), 8, 40), dtype=np.uint8)
        for i, (x,) in enumerate(np.asarray(request.states, dtype=int)):
            frames[i, :, : x + 1] = 1
        return Rendered(
            "white: the state", frames=Clip(frames, np.array([(0, 0, 0), (255, 255, 255)], np.uint8))
        )


class Broken:
    name = "broken-v1"

    def __call__(self, request: RenderRequest) -> Rendered:
        raise ZeroDivisionError("a bug in the plug-in")


def register_bars(registry: RendererRegistry) -> None:
    registry.register("Bars-v0", Bars())


def test_windows_find_their_renderer_by_what_their_states_are_never_by_shape():
    registry = RendererRegistry()
    register_bars(registry)
    assert registry.renderer_for(ENV, "Bars-v0", True).name == "bars-v1"
    assert registry.renderer_for(ENV, "mymodule:Bars-v0", True).name == "bars-v1"  # a module: prefix
    assert registry.renderer_for(MUJOCO, "Walker2d-v5", True).name.startswith("gym-replay")
    assert registry.renderer_for(CLASSIC, "CartPole-v1", True).name.startswith("gym-replay")
    assert registry.renderer_for(FRAMES, "Anything-v0", True).name.startswith("recorded-frames")
    assert registry.renderer_for(ENV, "Bars-v0", False).name.startswith("observation-plot")
    with pytest.raises(NoRendererError) as e:  # (n, 2) integers are not taken for four rooms
        registry.renderer_for(ENV, "Grid-v0", True)
    msg = str(e.value)
    assert "no renderer for env 'Grid-v0'" in msg and "registry.register('Grid-v0'" in msg
    assert "--renderer" in msg and ENTRY_POINT_GROUP in msg and "Bars-v0" in msg
    with pytest.raises(NoRendererError, match="no env id"):
        registry.renderer_for(ENV, "", True)
    with pytest.raises(TypeError, match="RenderRequest"):
        registry.register("X-v0", object())  # type: ignore[arg-type]


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """A package on sys.path as an install puts one: a module with a registration function, and its
    distribution's metadata declaring it as an entry point."""
    (tmp_path / "tf_bars_plugin.py").write_text(
        textwrap.dedent(
            """
            import gymnasium as gym
            from test_renderers import Bars

            gym.register("BarsPlugin-v0", entry_point="gymnasium.envs.classic_control:CartPoleEnv")

            def register(registry):
                registry.register("BarsPlugin-v0", Bars())
            """
        )
    )
    info = tmp_path / "tf_bars_plugin-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tf-bars-plugin\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nbars = tf_bars_plugin:register\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("tf_bars_plugin", None)


def test_an_installed_package_ships_renderers_by_entry_point(plugin_dir):
    registry = RendererRegistry()
    assert load_entry_points(registry) == []
    assert "BarsPlugin-v0" in registry.env_ids


def test_a_broken_installed_plugin_is_left_out_and_named(plugin_dir):
    info = plugin_dir / "tf_bars_plugin-1.0.dist-info" / "entry_points.txt"
    info.write_text(f"[{ENTRY_POINT_GROUP}]\nbars = tf_bars_plugin:no_such_function\n")
    problems = load_entry_points(RendererRegistry())
    assert len(problems) == 1 and "'bars'" in problems[0] and "no_such_function" in problems[0]


def test_renderer_option_imports_the_module_then_calls_the_function(plugin_dir):
    registry = RendererRegistry()
    load_plugin("tf_bars_plugin:register", registry)
    assert registry.env_ids == ["BarsPlugin-v0"]
    import gymnasium as gym

    assert "BarsPlugin-v0" in gym.registry  # the import registered its env, as module:EnvId does
    load_plugin("tf_bars_plugin", RendererRegistry())  # a module alone: imported only
    for bad, why in (
        ("no_such_module_xyz:register", "cannot import"),
        ("tf_bars_plugin:nothing", "has no 'nothing'"),
        (":register", "give module:function"),
    ):
        with pytest.raises(PluginError, match=why):
            load_plugin(bad, registry)


def test_the_command_line_refuses_a_renderer_it_cannot_load(tmp_path, capsys):
    args = ["--db", str(tmp_path / "q.sqlite"), "--renderer", "no_such_module_xyz:register"]
    assert entry.main(args) == 2
    assert "cannot import 'no_such_module_xyz'" in capsys.readouterr().err
    assert entry.parse_args(["--db", "x", "--renderer", "a:b", "--renderer", "c"])["renderers"] == [
        "a:b",
        "c",
    ]


def _windows(n: int, states: bool = True) -> list[Window]:
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n):
        obs = rng.normal(size=(5, 3)).astype(np.float32)
        rs = rng.integers(0, 30, size=(5, 1)) if states else None
        out.append(Window(obs, np.zeros(5, dtype=np.int64), obs + 0.1, np.ones(5, dtype=bool), rs))
    return out


def test_a_window_that_cannot_be_shown_is_released_named_and_passed_over(tmp_path):
    """A renderer that raises, an env with no renderer, states that do not fit, an env not installed: the page
    gets the next window with a reason for each one passed over; nothing stored changes."""
    db = tmp_path / "q.sqlite"
    queue = FeedbackQueue(db)
    runs = {name: queue.ensure_run(name, env_id=env) for name, env in (
        ("bars", "Bars-v0"), ("broken", "Broken-v0"), ("nobody", "Nobody-v0"), ("cart", "CartPole-v1"),
        ("gone", "NotInstalled-v3"),
    )}  # fmt: skip
    queue.enqueue(runs["bars"], _windows(1), [0.1])
    queue.enqueue(runs["broken"], _windows(1), [0.9])
    queue.enqueue(runs["nobody"], _windows(1), [0.8])
    queue.enqueue(runs["cart"], _windows(1), [0.7], render_kind=CLASSIC)  # 1 number a state, CartPole has 4
    queue.enqueue(runs["gone"], _windows(1), [0.6], render_kind=CLASSIC)

    def plugin(registry: RendererRegistry) -> None:
        registry.register("Bars-v0", Bars())
        registry.register("Broken-v0", Broken())

    client = TestClient(create_app(Settings(db=db), renderers=[plugin]))
    res = client.post("/api/next", json={"labeller": "ada"}).json()
    assert res["window"]["id"] == 1 and res["window"]["run"] == "bars"
    unshown = {u["id"]: u["detail"] for u in res["unshown"]}
    assert set(unshown) == {2, 3, 4, 5}
    assert (
        "renderer 'broken-v1' for env 'Broken-v0' failed" in unshown[2] and "ZeroDivisionError" in unshown[2]
    )
    assert "no renderer for env 'Nobody-v0'" in unshown[3]
    assert "do not fit CartPole-v1" in unshown[4]
    assert "no env 'NotInstalled-v3' in the web process" in unshown[5]
    counts = queue.counts()
    assert counts["pending"] == 4 and counts["leased"] == 1  # released, not leased forever; nothing lost
    assert client.get("/api/windows/2/gif").status_code == 404
    assert "ZeroDivisionError" in client.get("/api/windows/2/gif").json()["detail"]
    gif = client.get(f"/api/windows/{res['window']['id']}/gif")
    assert Image.open(io.BytesIO(gif.content)).n_frames == 5
    client.post("/api/windows/1/label", json={"score": 6, "labeller": "ada"})
    again = client.post("/api/next", json={"labeller": "ada"}).json()
    assert again["window"] is None and again["unshown"] == []  # the server does not offer them again
    # a fixed page (here: the renderer registered) shows the same windows, as stored
    fixed = TestClient(
        create_app(Settings(db=db), renderers=[plugin, lambda r: r.register("Nobody-v0", Bars())])
    )
    assert fixed.post("/api/next", json={"labeller": "bo"}).json()["window"]["id"] == 3


def test_the_observation_plot_draws_any_window_with_one_frame_a_step():
    from labeller.fallback import MAX_LINES, ObservationPlot

    obs = np.random.default_rng(0).normal(size=(7, 20))
    obs[:, 3] = 0.0  # a constant value, and a NaN, do not break it
    obs[2, 5] = np.nan
    request = RenderRequest(None, np.ones(7, dtype=bool), "", obs=obs, next_obs=obs + 1)
    rendered = ObservationPlot()(request)
    assert isinstance(rendered.frames, Clip) and len(rendered.frames.frames) == 7
    assert f"{MAX_LINES} of 20 values" in rendered.legend
    gif = rendered.to_gif(300, 1200)
    assert Image.open(io.BytesIO(gif)).n_frames == 7


@pytest.mark.parametrize(
    "shape, order",
    [((4, 12, 14), "first"), ((12, 14, 4), "last"), ((12, 14, 3), "last"), ((6, 12, 14), "first")],
)
@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_image_observations_are_shown_as_their_newest_frame_with_the_windows_start_first(shape, order, dtype):
    from labeller.fallback import ObservationFrames

    rng = np.random.default_rng(0)
    n = 5
    obs = rng.integers(0, 256, size=(n, *shape)).astype(np.uint8)
    nxt = rng.integers(0, 256, size=(n, *shape)).astype(np.uint8)
    channels = shape[0] if order == "first" else shape[-1]

    def newest(o: np.ndarray) -> np.ndarray:  # what a person should see: (H, W, 3) of the newest frame
        hwc = o.transpose(1, 2, 0) if order == "first" else o
        return hwc[..., -3:] if channels % 3 == 0 else hwc[..., -1:].repeat(3, axis=-1)

    given = (obs, nxt) if dtype == np.uint8 else (obs / np.float32(255), nxt / np.float32(255))
    request = RenderRequest(None, np.ones(n, dtype=bool), "", obs=given[0], next_obs=given[1])
    rendered = ObservationFrames(min_side=36)(request)
    frames = np.asarray(rendered.frames)
    assert frames.shape == (n + 1, 36, 42, 3) and frames.dtype == np.uint8  # enlarged 3x, whole pixels
    assert rendered.context_frames == 1 and "observations" in rendered.legend
    expected = [newest(o) for o in [obs[0], *nxt]]  # the start, then what each step led to
    for frame, want in zip(frames, expected, strict=True):
        assert np.array_equal(frame[::3, ::3], want)
    gif = rendered.to_gif(300, 1200)
    assert Image.open(io.BytesIO(gif)).n_frames == n + 1


def test_windows_without_render_states_go_to_the_observation_frames_when_they_are_images():
    from webui.gifs import image_space

    registry = RendererRegistry()
    assert registry.renderer_for(ENV, "Breakout-v4", False, image_obs=True).name.startswith(
        "observation-frames"
    )
    assert registry.renderer_for(ENV, "Breakout-v4", False).name.startswith("observation-plot")
    assert registry.renderer_for(MUJOCO, "Hopper-v5", True, image_obs=True).name.startswith("gym-replay")
    box = {"type": "box", "low": 0, "high": 255, "dtype": "uint8"}
    assert image_space({**box, "shape": [4, 84, 84]}) and not image_space({**box, "shape": [84, 84]})
    assert image_space({**box, "low": np.zeros((2, 3, 3)).tolist()})
    assert not image_space({"type": "box", "low": [0.0, 0.0], "high": [1.0, 1.0], "dtype": "float32"})
    assert not image_space({"type": "discrete", "n": 3}) and not image_space(None) and not image_space({})


def test_the_readme_renderer_snippet_draws_every_step_and_names_the_entry_point_group():
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    code = next(b for b in re.findall(r"```python\n(.*?)```", readme, re.S) if "class CorridorRenderer" in b)
    namespace: dict = {"__name__": "corridor_render"}
    exec(compile(code, "README.md", "exec"), namespace)
    registry = RendererRegistry()
    namespace["register"](registry)
    states = np.array([[3], [3], [4], [4], [4]])  # standing still: frames that would be identical
    renderer = registry.renderer_for(ENV, "Corridor-v0", True)
    gif = renderer(RenderRequest(states, np.ones(5, dtype=bool), "Corridor-v0")).to_gif(300, 1200)
    assert Image.open(io.BytesIO(gif)).n_frames == 5
    assert f'[project.entry-points."{ENTRY_POINT_GROUP}"]' in readme
    assert "--renderer corridor_render:register" in readme


def test_a_run_on_a_generated_layout_is_drawn_on_that_layout_by_the_page(tmp_path):
    """PPO + the callback on layout 7 for a few rollouts; the page draws its windows (and examples) on layout 7."""
    from experiments import four_rooms, four_rooms_rubric
    from experiments.envs import four_rooms_layout
    from experiments.renderers import FOUR_ROOMS_PALETTE, WALL
    from experiments.renderers import register as four_rooms_renderers

    args = four_rooms.Args(
        layout=7, steps=1024, budget=10, n_steps=128, n_epochs=1, eval_every=0, eval_episodes=2,
        runs=str(tmp_path), name="l7", progress_bar=False,
    )  # fmt: skip
    summary = four_rooms.main(args)
    assert summary["layout"] == 7 and summary["labels_used"] > 0
    queue = FeedbackQueue(tmp_path / "l7" / "feedback.sqlite", create=False)
    run = queue.runs()[0].id
    config = queue.run_config(run)
    assert config["env_spec"]["kwargs"]["layout"] == 7 and config["task"] == four_rooms_rubric.task(7)
    client = TestClient(
        create_app(Settings(db=tmp_path / "l7" / "feedback.sqlite"), renderers=[four_rooms_renderers])
    )
    for url in ("/api/windows/1/gif", *(f"/api/runs/{run}/examples/{i}/gif" for i in range(3))):
        gif = client.get(url)
        assert gif.status_code == 200, gif.text
        frame = np.asarray(Image.open(io.BytesIO(gif.content)).convert("RGB"))
        px = frame.shape[1] // 30
        cells = frame[px // 2 : 30 * px : px, px // 2 :: px].astype(int)
        is_wall = np.abs(cells - FOUR_ROOMS_PALETTE[WALL]).sum(-1) < 30
        assert np.array_equal(is_wall, four_rooms_layout(7).walls()), url
