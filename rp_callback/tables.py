"""The queue's tables. Arrays are stored as ``.npy`` bytes (``allow_pickle=False``), never pickled."""

from __future__ import annotations

from sqlalchemy import Index, text
from sqlmodel import Field, SQLModel

SCHEMA_VERSION = 3  # 2: runs.asked (the run's spent budget), windows.digest (to ask about a window once);
# 3: what the page replays a window with (windows.render_kind, context_states, episode_step, episode_end; gifs.legend),
# runs.finished_at
STATUSES = ("pending", "leased", "labelled", "skipped", "expired")


class RunRow(SQLModel, table=True):
    """One training run writing into the queue."""

    __tablename__ = "runs"
    id: int | None = Field(default=None, primary_key=True)
    name: str = Field(index=True, unique=True)
    env_id: str = ""
    label_budget: int | None = None
    asked: int = 0  # windows queued for the run so far: its spent budget, shared by all its trainers
    config_json: str = "{}"
    created_at: float = 0.0
    finished_at: float | None = None  # when its training ended: the page offers its windows no more


class WindowRow(SQLModel, table=True):
    """A window waiting for (or holding) a score. ``truth`` is for simulated scorers and never served."""

    __tablename__ = "windows"
    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="runs.id", index=True)
    env_id: str = ""
    env_index: int = 0
    start_step: int = 0
    length: int = 0
    # Leases read priority through OPEN_WINDOW_INDEXES. A queue of an earlier release also has an index on it
    # (ix_windows_priority) and one on digest: neither is read, and new queues have neither.
    priority: float = 0.0
    status: str = Field(default="pending", index=True)
    lease_owner: str | None = None
    lease_expires: float | None = None
    created_at: float = 0.0
    digest: str | None = None  # Window.digest(): identical windows share it
    obs: bytes
    actions: bytes
    next_obs: bytes
    mask: bytes
    render_states: bytes | None = None
    truth: bytes | None = None
    render_kind: str = (
        ""  # what render_states are (rp_callback.capture): "env", "mujoco", "classic", "frames"
    )
    context_states: bytes | None = None  # render states of the steps just before the window
    episode_step: int | None = None  # the window's first step within its episode
    episode_end: bool | None = None  # the window's last step ended its episode


# The windows a lease can go to, most uncertain first: next_window reads the top of one of these (and scans
# none of the labelled ones) however many windows the queue holds. Indexes only: no schema version change.
_OPEN = text("status IN ('pending', 'leased')")
OPEN_WINDOW_INDEXES = (
    Index(
        "ix_windows_open",
        WindowRow.__table__.c.priority.desc(),  # type: ignore[attr-defined]
        WindowRow.__table__.c.id,  # type: ignore[attr-defined]
        sqlite_where=_OPEN,
        postgresql_where=_OPEN,
    ),
    Index(
        "ix_windows_open_run",
        WindowRow.__table__.c.run_id,  # type: ignore[attr-defined]
        WindowRow.__table__.c.priority.desc(),  # type: ignore[attr-defined]
        WindowRow.__table__.c.id,  # type: ignore[attr-defined]
        sqlite_where=_OPEN,
        postgresql_where=_OPEN,
    ),
)


class LabelRow(SQLModel, table=True):
    """A score given to a window: one per window."""

    __tablename__ = "labels"
    id: int | None = Field(default=None, primary_key=True)
    window_id: int = Field(foreign_key="windows.id", unique=True, index=True)
    run_id: int = Field(foreign_key="runs.id", index=True)
    labeller: str
    score: float
    seconds: float | None = None
    created_at: float = 0.0


class SkipRow(SQLModel, table=True):
    """A labeller said "can't tell" for a window."""

    __tablename__ = "skips"
    id: int | None = Field(default=None, primary_key=True)
    window_id: int = Field(foreign_key="windows.id", index=True)
    labeller: str
    created_at: float = 0.0


class FigureRow(SQLModel, table=True):
    """A trainer figure (RP loss, agent return, ...) that the labelling page can show."""

    __tablename__ = "metrics"
    id: int | None = Field(default=None, primary_key=True)
    run_id: int = Field(foreign_key="runs.id", index=True)
    step: int = 0
    key: str = Field(index=True)
    value: float = 0.0
    created_at: float = 0.0


class GifRow(SQLModel, table=True):
    """A window's replay GIF, built by the web process on first request and kept (the trainer never renders).

    ``key`` names the renderer and playback settings it was built with; a request with another key rebuilds it.
    """

    __tablename__ = "gifs"
    window_id: int = Field(foreign_key="windows.id", primary_key=True)
    key: str = ""
    gif: bytes
    legend: str = ""  # what the renderer says the GIF shows
    context_frames: int = 0  # leading frames that show the steps before the window (faded)
    created_at: float = 0.0
