"""The server's one settings object: environment variables (`MAPDREAM_*`), overridden by CLI.

Nothing is built at import time: `get_settings()` reads the environment on first use and
caches the result; the CLI builds its own `ServerSettings` with its options on top. Every
field's description is also its `--help` text and its row in docs/server.md.
"""

from __future__ import annotations

import functools
import json
import os
import socket
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

import mapdream
from mapdream.model.checkpoint import CheckpointLimits
from mapdream.runtime import DEFAULT_RUNTIME

ENV_PREFIX = "MAPDREAM_"


def default_checkpoint_dir() -> Path:
    """The shipped model: `<mapdream package>/checkpoints/default` (the trainer's default)."""
    return Path(mapdream.__file__).resolve().parent / "checkpoints" / "default"


def default_server_id() -> str:
    """`<hostname>-<pid>`: unique per process on a network of named hosts."""
    host = "".join(c if c.isalnum() or c in "._-" else "-" for c in socket.gethostname())
    return f"{host or 'server'}-{os.getpid()}"


def _endpoint_list(value: object) -> object:
    """A list of Zenoh endpoints from a JSON array or a comma-separated string (env, CLI)."""
    if not isinstance(value, str):
        return value
    text = value.strip()
    if text.startswith("["):
        return json.loads(text)
    return [part.strip() for part in text.split(",") if part.strip()]


Endpoints = Annotated[list[str], NoDecode]  # parsed by _endpoint_list, not as JSON only


class ServerSettings(BaseSettings):
    """Configuration of `mapdream-server` (env prefix `MAPDREAM_`, e.g. `MAPDREAM_PORT`)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore", frozen=True)

    checkpoint_dir: Path = Field(
        default_factory=default_checkpoint_dir,
        description="checkpoint directory loaded at start (default: the shipped model)",
    )
    checkpoint_root: Path | None = Field(
        None,
        description="admin loads (HTTP and Zenoh) only from inside this directory, symbolic "
        "links resolved; relative paths are taken from it; unset: any directory the server "
        "can read, relative paths from its working directory",
    )
    device: str = Field(
        "cpu", description="torch device the model runs on ('cpu', 'cuda', 'cuda:1')"
    )
    torch_threads: int = Field(
        0, ge=0, description="intra-op threads for torch; 0 keeps torch's default"
    )
    runtime: Literal["auto", "torch", "ort"] = Field(
        DEFAULT_RUNTIME,
        description="where each generated map and action token's decode step runs: torch "
        "(eager) or ort (ONNX Runtime, 1 thread, a graph built from each loaded checkpoint's "
        "weights; CPU and the compact model only; needs pip install 'mapdream[runtime]'); "
        "auto: ort where it applies, torch elsewhere (docs/runtime.md)",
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
        10.0,  # twice Python's GIL switch interval: a fleet's requests arrive up to 5 ms apart
        ge=0,
        description="how long the model worker waits for the next step of a session it just "
        "served, after the latest arrival, to batch it (nothing expected: no wait)",
    )
    max_batch: int = Field(16, ge=1, description="sessions per forward pass, at most")
    queue_limit: int = Field(
        64, ge=1, description="steps waiting for the model at most; more get 503 + Retry-After"
    )
    max_checkpoint_parameters: int = Field(
        1_000_000_000,
        ge=1,
        description="parameters a loaded checkpoint may have at most, checked on its config and"
        " file headers before any weight is allocated (more get 422 bad_checkpoint)",
    )
    max_checkpoint_bytes: int = Field(
        4 * 2**30,
        ge=1,
        description="bytes a loaded checkpoint's files may hold together at most (more get 422)",
    )
    request_timeout_s: float = Field(
        60.0, gt=0, description="longest wait for the model before a step gets 503"
    )

    zenoh_enabled: bool = Field(
        True, description="serve the step over Zenoh too (false: HTTP only)"
    )
    zenoh_listen: Endpoints = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Zenoh endpoints to listen on, comma-separated (robots connect here)",
    )
    zenoh_connect: Endpoints = Field(
        default_factory=list,
        description="Zenoh endpoints to connect to, comma-separated (a router, other peers)",
    )
    zenoh_multicast_scouting: bool = Field(
        False, description="let Zenoh discover peers by UDP multicast (off: explicit endpoints)"
    )
    zenoh_config_file: Path | None = Field(
        None,
        description="a Zenoh JSON5 config file read first (TLS, access control); the zenoh_* "
        "settings above are applied on top",
    )
    zenoh_workers: int = Field(
        16, ge=1, description="threads serving Zenoh steps (each waits on the model worker)"
    )
    zenoh_max_pending_per_session: int = Field(
        32, ge=1, description="frames messages of one session waiting in order; more get 429"
    )
    ros2_view: bool = Field(
        False,
        description="publish each robot's generated BEV (sensor_msgs/Image rgb8) and chunk "
        "(std_msgs/String) into a ROS 2 graph over rmw_zenoh, under /<robot_id>/mapdream/, for "
        "RViz (needs the ros2 extra: pip install 'mapdream[ros2]')",
    )
    ros2_view_connect: Endpoints = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="the ROS 2 router (rmw_zenohd) the view connects to, comma-separated",
    )
    ros2_view_domain_id: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID of the view")
    ros2_view_distro: str = Field(
        "jazzy", description="the ROS 2 release of the graph: humble, jazzy, kilted or rolling"
    )
    server_id: str = Field(
        default_factory=default_server_id,
        description="this server's id: its Zenoh liveliness token is mapdream/server/<id>",
    )

    @field_validator("zenoh_listen", "zenoh_connect", "ros2_view_connect", mode="before")
    @classmethod
    def _endpoints(cls, value: object) -> object:
        return _endpoint_list(value)

    @field_validator("zenoh_listen", "zenoh_connect", "ros2_view_connect")
    @classmethod
    def _endpoint_form(cls, value: list[str]) -> list[str]:
        for endpoint in value:
            protocol, sep, address = endpoint.partition("/")
            if not sep or not protocol or not address:
                raise ValueError(
                    f"Zenoh endpoint {endpoint!r}: expected <protocol>/<address>, "
                    "e.g. tcp/127.0.0.1:7447 or tcp/[::]:7447"
                )
        return value

    @field_validator("server_id")
    @classmethod
    def _key_chunk(cls, value: str) -> str:
        if not value or any(c in value for c in "/*$#?@ ") or len(value) > 128:
            raise ValueError(
                f"server_id {value[:40]!r} must be 1-128 characters without / * $ # ? @ or "
                "spaces (it is one Zenoh key chunk)"
            )
        return value

    @field_validator("ros2_view_distro")
    @classmethod
    def _known_distro(cls, value: str) -> str:
        distros = ("humble", "jazzy", "kilted", "rolling")
        if value not in distros:
            raise ValueError(f"ros2_view_distro {value!r} is not one of {', '.join(distros)}")
        return value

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

    @model_validator(mode="after")
    def _runtime_on_its_device(self) -> ServerSettings:
        if self.runtime == "ort" and self.device != "cpu":
            raise ValueError(
                f"runtime 'ort' decodes on the CPU; device {self.device!r} needs runtime 'torch'"
            )
        return self

    def admin_enabled(self) -> bool:
        """Whether the admin routes exist (a non-empty token is configured)."""
        return self.admin_token is not None and bool(self.admin_token.get_secret_value())

    def checkpoint_limits(self) -> CheckpointLimits:
        """What a checkpoint this server loads may hold (model/checkpoint.py checks it)."""
        return CheckpointLimits(self.max_checkpoint_parameters, self.max_checkpoint_bytes)

    def summary(self) -> dict[str, object]:
        """The resolved settings, for the start-up log (the admin token masked)."""
        data = self.model_dump(mode="json")
        data["admin_token"] = "(set)" if self.admin_enabled() else None
        return data


@functools.lru_cache(maxsize=1)
def get_settings() -> ServerSettings:
    """The settings from the environment, read once (tests build their own instead)."""
    return ServerSettings()
