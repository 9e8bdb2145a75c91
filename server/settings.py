"""The server's one settings object: environment variables (`MAPDREAM_*`), overridden by CLI.

Nothing is built at import time: `get_settings()` reads the environment on first use and
caches the result; the CLI builds its own `ServerSettings` with its options on top. Every
field's description is also its `--help` text and its row in docs/server.md.
"""

from __future__ import annotations

import functools
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

import mapdream

ENV_PREFIX = "MAPDREAM_"


def default_checkpoint_dir() -> Path:
    """The shipped model: `<mapdream package>/checkpoints/default` (the trainer's default)."""
    return Path(mapdream.__file__).resolve().parent / "checkpoints" / "default"


class ServerSettings(BaseSettings):
    """Configuration of `mapdream-server` (env prefix `MAPDREAM_`, e.g. `MAPDREAM_PORT`)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True)

    checkpoint_dir: Path = Field(
        default_factory=default_checkpoint_dir,
        description="checkpoint directory loaded at start (default: the shipped model)",
    )
    device: str = Field(
        "cpu", description="torch device the model runs on ('cpu', 'cuda', 'cuda:1')"
    )
    torch_threads: int = Field(
        0, ge=0, description="intra-op threads for torch; 0 keeps torch's default"
    )
    host: str = Field("127.0.0.1", description="address to listen on (0.0.0.0: every interface)")
    port: int = Field(8000, ge=0, le=65535, description="TCP port of the HTTP server")
    log_level: str = Field("info", description="log level: debug, info, warning or error")
    max_sessions: int = Field(
        256, ge=1, description="sessions kept at most; the least recently used idle one goes"
    )
    session_ttl_s: float = Field(
        600.0, gt=0, description="seconds a session may stay idle before it is dropped"
    )
    max_frames_per_request: int = Field(
        8, ge=1, description="frames one step request may carry (more get 422)"
    )
    max_instruction_chars: int = Field(
        2000, ge=1, description="longest instruction accepted, in characters (more get 422)"
    )
    max_body_bytes: int = Field(
        8 * 1024 * 1024, ge=1024, description="largest request body in bytes (more get 413)"
    )
    max_image_side_px: int = Field(
        2048, ge=16, description="largest frame width or height in pixels (more get 422)"
    )
    admin_token: SecretStr | None = Field(
        None,
        description="bearer token of the admin routes (checkpoint, rollback); unset: routes off",
    )
    batch_window_ms: float = Field(
        5.0, ge=0, description="how long the model worker waits for more requests to batch"
    )
    max_batch: int = Field(16, ge=1, description="sessions per forward pass, at most")
    queue_limit: int = Field(
        64, ge=1, description="steps waiting for the model at most; more get 503 + Retry-After"
    )
    request_timeout_s: float = Field(
        60.0, gt=0, description="longest wait for the model before a step gets 503"
    )

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        levels = ("debug", "info", "warning", "error")
        if value.lower() not in levels:
            raise ValueError(f"log_level {value!r} is not one of {', '.join(levels)}")
        return value.lower()

    @field_validator("device")
    @classmethod
    def _known_device(cls, value: str) -> str:
        kind = value.split(":", 1)[0]
        if kind not in ("cpu", "cuda", "mps"):
            raise ValueError(f"device {value!r}: expected cpu, cuda, cuda:<index> or mps")
        return value

    def admin_enabled(self) -> bool:
        """Whether the admin routes exist (a non-empty token is configured)."""
        return self.admin_token is not None and bool(self.admin_token.get_secret_value())

    def summary(self) -> dict[str, object]:
        """The resolved settings, for the start-up log (the admin token masked)."""
        data = self.model_dump(mode="json")
        data["admin_token"] = "(set)" if self.admin_enabled() else None
        return data


@functools.lru_cache(maxsize=1)
def get_settings() -> ServerSettings:
    """The settings from the environment, read once (tests build their own instead)."""
    return ServerSettings()
