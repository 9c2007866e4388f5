"""Toy environments and helpers shared by the tests."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

import experiments  # noqa: F401  (registers FourRooms-v0)

torch.set_num_threads(1)

# The longest tests (minutes each) start first, so that with the suite split over workers (``make test-slow``
# runs them on ``TEST_WORKERS``) none of them begins last and runs on alone while the others idle.
FIRST = ("test_reliability.py",)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.path.name not in FIRST)  # stable: the order is kept otherwise


class PointEnv(gym.Env[np.ndarray, np.ndarray]):
    """A 1-D point pushed by a continuous action; sparse reward 0, truth -|x|; truncated after ``horizon``.

    ``nan_every`` > 0 makes every so many steps' truth NaN (a broken truth signal).
    """

    def __init__(self, horizon: int = 20, nan_every: int = 0) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.horizon = horizon
        self.nan_every = nan_every
        self._t = 0
        self._x = 0.0
        self._n = 0

    def _obs(self) -> np.ndarray:
        return np.array([self._x, self._t / self.horizon], dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._t = 0
        self._x = float(self.np_random.uniform(-1, 1))
        return self._obs(), {"dense_reward": 0.0, "render_state": np.array([self._x])}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._x = float(np.clip(self._x + 0.2 * float(np.asarray(action).reshape(-1)[0]), -2, 2))
        self._t += 1
        self._n += 1
        truth = np.nan if self.nan_every and self._n % self.nan_every == 0 else -abs(self._x)
        info = {"dense_reward": truth, "render_state": np.array([self._x])}
        return self._obs(), 0.0, False, self._t >= self.horizon, info


class NoTruthEnv(PointEnv):
    """PointEnv without the truth key in its info."""

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, r, term, trunc, info = super().step(action)
        info.pop("dense_reward")
        return obs, r, term, trunc, info


class ImageEnv(gym.Env[np.ndarray, np.int64]):
    """Image observations too small for the CNN trunk (8x8), which the reward model must refuse."""

    observation_space = spaces.Box(0, 255, shape=(8, 8, 3), dtype=np.uint8)
    action_space = spaces.Discrete(2)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        return np.zeros((8, 8, 3), dtype=np.uint8), {}

    def step(self, action: np.int64) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return np.zeros((8, 8, 3), dtype=np.uint8), 0.0, False, False, {"dense_reward": 0.0}


def sac_feedback(db: Any, **kw: Any) -> Any:
    """The feedback callback the off-policy tests attach to SAC on PointEnv: small, fast, often refit."""
    from labeller.scorer import SimulatedScorer
    from rp_callback import TrajectoryFeedbackCallback

    settings: dict[str, Any] = dict(
        scorer=SimulatedScorer("continuous", -10, 0),
        window_len=5,
        ensemble_size=3,
        label_budget=40,
        retrain_every=5,
        sync_every=100,
        reward_scale=0.3,
        max_epochs=20,
    )
    return TrajectoryFeedbackCallback(db=db, **{**settings, **kw})


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


def random_four_rooms_windows(n: int, window_len: int = 10, seed: int = 0, truth: str = "progress") -> list:
    """``n`` random-walk windows spread over the four-rooms map (see ``experiments.envs``)."""
    from experiments.envs import random_walk_windows

    return random_walk_windows(n, window_len, seed, truth)  # type: ignore[arg-type]


def fitted_four_rooms_model(k: int = 3) -> Any:
    """A potential-form model over four rooms, fit on 60 random-walk windows scored by the discrete scorer."""
    from experiments.envs import FourRoomsEnv
    from labeller.scorer import SimulatedScorer
    from rp_callback import RewardModel, RewardNetConfig
    from rp_callback.trainer import LabelSet, fit_reward_model

    env = FourRoomsEnv()
    model = RewardModel(env.observation_space, env.action_space, RewardNetConfig(ensemble_size=k))
    labels = LabelSet()
    scorer = SimulatedScorer("discrete", -10, 10)
    for w in random_four_rooms_windows(60):
        labels.add(w, scorer.score(w))
    fit_reward_model(model, *labels.batch(), np.random.default_rng(0))
    return model


# --- PostgreSQL: a throwaway server for the tests that run on both databases ------------------------------
def _postgres_bin(name: str) -> str | None:
    """A PostgreSQL server program: on PATH, or where Debian's ``postgresql`` package puts it."""
    import glob
    import shutil

    found = shutil.which(name)
    if found:
        return found
    versions = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), key=lambda p: int(p.split("/")[4]))
    return versions[-1] if versions else None


class PostgresServer:
    """A cluster of its own (temp data directory, free loopback port), run as the ``postgres`` user when the
    tests run as root (``initdb`` refuses root); ``database()`` makes a fresh empty database per test.

    ``durable=False`` (the tests) turns off the server's fsync: the cluster is thrown away, and a power cut is
    not what the tests simulate. Benchmarks run it durable, as a real server is.
    """

    def __init__(self, durable: bool = False) -> None:
        self.durable = durable
        import os
        import socket
        import tempfile

        self.initdb, self.pg_ctl = _postgres_bin("initdb"), _postgres_bin("pg_ctl")
        if self.initdb is None or self.pg_ctl is None:
            raise FileNotFoundError(
                "no PostgreSQL server programs (initdb, pg_ctl): apt-get install postgresql"
            )
        self.as_postgres = os.geteuid() == 0
        self.dir = tempfile.mkdtemp(prefix="rp-postgres-")
        self.data, self.log = f"{self.dir}/data", f"{self.dir}/server.log"
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.count = 0

    def _run(self, *cmd: str) -> None:
        import subprocess

        prefix = ["runuser", "-u", "postgres", "--"] if self.as_postgres else []
        subprocess.run(
            [*prefix, *cmd], check=True, stdin=subprocess.DEVNULL, capture_output=True, timeout=120
        )

    def start(self) -> None:
        import os
        import shutil

        if self.as_postgres:
            shutil.chown(self.dir, "postgres", "postgres")
        os.chmod(self.dir, 0o755)
        self._run(self.initdb, "-D", self.data, "-U", "postgres", "-A", "trust", "-E", "UTF8", "--no-sync")
        self.resume()

    def resume(self) -> None:
        """Starts the server (again); ``-l`` keeps it off the caller's pipes."""
        options = f"-p {self.port} -c listen_addresses=127.0.0.1 -c unix_socket_directories='' -c max_connections=300"
        if not self.durable:
            options += " -c fsync=off -c full_page_writes=off"
        self._run(self.pg_ctl, "-D", self.data, "-l", self.log, "-o", options, "-w", "-t", "60", "start")

    def stop(self, mode: str = "fast") -> None:
        self._run(self.pg_ctl, "-D", self.data, "-m", mode, "-w", "stop")

    def url(self, name: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{name}"

    def admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(self.url().replace("+psycopg", ""), autocommit=True) as conn:
            conn.execute(sql)

    def database(self) -> str:
        """The URL of a new empty database."""
        self.count += 1
        name = f"t{self.count}"
        self.admin(f"CREATE DATABASE {name}")
        return self.url(name)

    def drop(self, url: str) -> None:
        self.admin(f"DROP DATABASE IF EXISTS {url.rsplit('/', 1)[1]} WITH (FORCE)")

    def close(self) -> None:
        import contextlib
        import shutil
        import subprocess

        with contextlib.suppress(subprocess.CalledProcessError):  # not running
            self.stop("immediate")
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres() -> Any:
    """The tests' PostgreSQL server, started once. Missing server programs skip the PostgreSQL cases, except
    under CI (``CI`` set), where ``.ci/run`` installs them and their absence is a failure."""
    import os

    try:
        server = PostgresServer()
        import psycopg  # noqa: F401
    except (FileNotFoundError, ImportError) as e:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"PostgreSQL cases skipped: {e}")
    try:
        server.start()
    except BaseException:
        server.close()
        raise
    yield server
    server.close()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Any) -> Any:
    """A fresh queue database, once as a SQLite file and once on the PostgreSQL server (a ``str``)."""
    if request.param == "sqlite":
        yield str(tmp_path / "q.sqlite")
        return
    server = request.getfixturevalue("postgres")
    url = server.database()
    yield url
    server.drop(url)
