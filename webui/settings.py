"""The web app's settings: one pydantic model, read from arguments or ``WEBUI_*`` environment variables."""

from __future__ import annotations

import ipaddress
import os
from typing import Any

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from rp_callback.db import QueueFileError, database


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class Settings(BaseSettings):
    """Where the queue is, how the server is exposed, and how windows are leased and replayed.

    Every field can also come from the environment, e.g. ``WEBUI_TOKEN=...`` (keeps the token out of ``ps``).
    """

    model_config = SettingsConfigDict(env_prefix="WEBUI_", frozen=True, extra="forbid")

    db: str = Field(
        description="the queue the trainers write: a SQLite file (created if missing) or a database URL "
        "(postgresql+psycopg://user:password@host:5432/db)"
    )
    host: str = Field("127.0.0.1", description="address to bind; anything but loopback needs a token")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    token: SecretStr | None = Field(
        None, description="labeller token; when set, state-changing requests need X-Labeller-Token"
    )
    lease_seconds: float = Field(120.0, gt=0, description="how long a window shown to one labeller is theirs")
    run: str | None = Field(
        None, description="serve only this run's windows (default: every run in the file)"
    )
    create_db: bool = Field(True, description="create the queue file if the trainer has not yet")
    renderers: list[str] = Field(
        default_factory=list,
        description="renderer plug-ins, each module[:function]: the module is imported, then "
        "function(registry) is called (labeller.renderers)",
    )
    frame_ms: int = Field(
        300, ge=20, le=10_000, description="GIF: milliseconds per step, where the renderer sets none"
    )
    last_frame_ms: int = Field(1200, ge=20, le=60_000, description="GIF: pause on the last step")
    gif_memory_items: int = Field(512, ge=0, description="GIFs also kept in memory (most recent first)")
    poll_seconds: float = Field(
        2.0, gt=0, description="page: wait before asking again when nothing is queued"
    )
    prefetch: int = Field(
        16,
        ge=0,
        le=1000,
        description="GIFs built ahead of demand: each server process builds those of the next this many "
        "windows in lease order while it serves no request (0: each is built when first asked for)",
    )
    task: str | None = Field(
        None,
        description="what the agent should do, shown for every run in place of the run's own, which stays "
        'stored as it is (None: each run\'s own; "": none)',
    )
    rubric: str | None = Field(
        None,
        description="how to score a window, shown for every run in place of the run's own "
        '(None: each run\'s own; "": none)',
    )

    workers: int = Field(
        1,
        ge=1,
        le=64,
        description="server processes, each listening on its own socket; they share the GIF cache in the queue",
    )

    @field_validator("task", "rubric")
    @classmethod
    def _stated_without_blanks(cls, value: str | None) -> str | None:
        return None if value is None else value.strip()

    @field_validator("db", mode="before")
    @classmethod
    def _db_is_a_file_or_a_url(cls, value: Any) -> Any:
        value = os.fspath(value) if isinstance(value, os.PathLike) else value
        if isinstance(value, str):
            if not value.strip():
                raise ValueError("db must not be empty: pass the queue file or a database URL")
            try:
                database(value)  # an unknown URL scheme or a missing driver is reported here, before serving
            except QueueFileError as e:
                raise ValueError(str(e)) from e
        return value

    @model_validator(mode="after")
    def _exposure_needs_token(self) -> Settings:
        if self.token is not None and not self.token.get_secret_value():
            raise ValueError("token must not be empty: pass a long random string or leave it unset")
        if not is_loopback(self.host) and self.token is None:
            raise ValueError(
                f"refusing to serve on {self.host!r} without a labeller token: anyone who can reach it could "
                "score windows. Set --token (or WEBUI_TOKEN) to a long random string, or bind 127.0.0.1"
            )
        return self
