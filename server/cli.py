"""`mapdream-server`: serve the MapDream step over HTTP (uvicorn) and Zenoh.

Every option is a `ServerSettings` field (its description is the help text, its metavar
the kind of value it takes: `metavar_of`); an option given on the command line overrides the
`MAPDREAM_*` environment variable, which overrides the default. The resolved settings are
logged at start (the admin token masked).

The HTTP socket and the Zenoh session are opened before the app starts, so a port already
in use ends the start in one line on stderr that names the port and the option that moves
it (exit status 1), not in a traceback from inside uvicorn's lifespan.
"""

from __future__ import annotations

import argparse
import errno
import json
import logging
import socket
import sys
import types
import typing
from pathlib import Path

from pydantic import SecretStr, ValidationError

from mapdream.runtime import RuntimeUnavailableError, check_runtime
from mapdream_server.settings import ENV_PREFIX, Endpoints, ServerSettings

log = logging.getLogger("mapdream_server")
CANNOT_LISTEN = 1  # exit status: a port is taken or an address refused
STARTUP_FAILURE = 3  # exit status: the app did not start (uvicorn's own code)

# The kinds of value an option takes, as its metavar. By type: BOOL, PATH, ENDPOINTS, TOKEN;
# numbers by the unit their name ends in, else N (a count or size); text fields by name.
BY_UNIT = {"_s": "SECONDS", "_ms": "MS", "_bytes": "BYTES", "_px": "PIXELS"}
TEXT_KINDS = {
    "host": "HOST",
    "device": "DEVICE",
    "log_level": "LEVEL",
    "server_id": "ID",
    "runtime": "NAME",
}
VALUE_KINDS = frozenset(
    {"BOOL", "PATH", "ENDPOINTS", "TOKEN", "N", "X", "PORT", "TEXT"}
    | set(BY_UNIT.values())
    | set(TEXT_KINDS.values())
)


class ListenError(Exception):
    """A listening port or address is refused; the message is the one line the user reads."""


def metavar_of(name: str, annotation: object) -> str:
    """The metavar of the option of settings field `name`: the kind of value it takes."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        annotation = args[0]  # X | None: the kind of X
    if annotation is bool:
        return "BOOL"
    if annotation is Path:
        return "PATH"
    if annotation is SecretStr:
        return "TOKEN"
    if annotation == Endpoints or typing.get_origin(annotation) is list:
        return "ENDPOINTS"
    if annotation in (int, float):
        if name == "port":
            return "PORT"
        unit = next((kind for tail, kind in BY_UNIT.items() if name.endswith(tail)), None)
        return unit or ("N" if annotation is int else "X")
    return TEXT_KINDS.get(name, "TEXT")


def build_parser() -> argparse.ArgumentParser:
    """One `--option` per settings field, documented from the field."""
    parser = argparse.ArgumentParser(
        prog="mapdream-server",
        description=(
            "Serve the MapDream step over HTTP: POST /step (JSON or protobuf), /healthz, "
            "/readyz, /v1/info, /metrics, /v1/sessions/{id}, and the admin routes when a "
            "token is set; and over Zenoh (mapdream/<robot_id>/step, .../frames -> .../actions "
            "and .../bev, mapdream/server/info, mapdream/admin/checkpoint) unless "
            "--zenoh-enabled false. Each option can also be set as an environment variable "
            "(shown in brackets); the command line wins. See docs/server.md."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    for name, field in ServerSettings.model_fields.items():
        default = field.get_default(call_default_factory=True)
        env = f"{ENV_PREFIX}{name.upper()}"
        shown = "unset" if default is None else default
        flags = [f"--{name.replace('_', '-')}"]
        if name == "checkpoint_dir":  # `--checkpoint DIR`, as the trainer's commands say it
            flags.append("--checkpoint")
        parser.add_argument(
            *flags,
            dest=name,
            metavar=metavar_of(name, field.annotation),
            help=f"{field.description} [{env}; default: {shown}]",
        )
    return parser


def parse_settings(argv: list[str] | None = None) -> ServerSettings:
    """Settings from the environment with the command-line options on top.

    Raises:
        SystemExit: 2 with a message when an option or variable is invalid.
    """
    parser = build_parser()
    options = vars(parser.parse_args(argv))
    try:
        return ServerSettings(**options)
    except ValidationError as err:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in err.errors()
        )
        parser.error(problems)
        raise  # parser.error exits; this line is never reached


def bind_http(settings: ServerSettings) -> socket.socket:
    """The HTTP listening socket, bound as uvicorn binds it (SO_REUSEADDR, inheritable).

    Raises:
        ListenError: the port is in use, or the address cannot be bound.
    """
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((settings.host, settings.port))
    except OSError as err:
        sock.close()
        if err.errno == errno.EADDRINUSE:
            raise ListenError(
                f"HTTP port {settings.port} on {settings.host} is already in use (another "
                f"mapdream-server?); choose another with --port or {ENV_PREFIX}PORT "
                f"(e.g. --port {settings.port + 1 if settings.port < 65535 else 8000})"
            ) from err
        raise ListenError(
            f"cannot listen for HTTP on {settings.host}:{settings.port}: "
            f"{err.strerror or err}; choose the address with --host/--port "
            f"({ENV_PREFIX}HOST, {ENV_PREFIX}PORT)"
        ) from err
    sock.set_inheritable(True)
    return sock


def _zenoh_port(endpoint: str) -> str:
    """The port of a Zenoh endpoint such as tcp/127.0.0.1:7447#iface=lo ('' if none)."""
    address = endpoint.split("#", 1)[0].split("?", 1)[0]
    port = address.rpartition(":")[2]
    return port if port.isdigit() else ""


def open_zenoh(settings: ServerSettings):  # -> zenoh.Session
    """The Zenoh session on the listen endpoints, opened before the app starts.

    Raises:
        ListenError: a listen endpoint is in use, or the session is refused otherwise.
    """
    from mapdream_server.zenoh_bridge import ZenohOpenError, open_session

    try:
        return open_session(settings)
    except ZenohOpenError as err:
        option = f"--zenoh-listen or {ENV_PREFIX}ZENOH_LISTEN"
        if err.taken is not None:
            port = _zenoh_port(err.taken)
            which = f"Zenoh port {port} ({err.taken})" if port else f"Zenoh endpoint {err.taken}"
            example = err.taken.replace(f":{port}", f":{int(port) + 1}", 1) if port else ""
            raise ListenError(
                f"{which} is already in use (another mapdream-server?); choose another with "
                f"{option}{f' (e.g. --zenoh-listen {example})' if example else ''}, or serve "
                "HTTP only with --zenoh-enabled false"
            ) from err
        detail = " ".join(str(err).split())
        raise ListenError(
            f"{detail}; check {option}, --zenoh-connect and --zenoh-config-file, or serve HTTP "
            "only with --zenoh-enabled false"
        ) from err


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mapdream-server`: 0 after a clean stop, 1 when it cannot listen."""
    settings = parse_settings(argv)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    log.info("settings: %s", json.dumps(settings.summary(), sort_keys=True))
    session = None
    try:
        if settings.ros2_view:
            from mapdream_server.ros2_view import Ros2ViewError, require_ros2

            try:
                require_ros2()  # a missing extra is one line, before any port is taken
            except Ros2ViewError as err:
                raise ListenError(str(err)) from err
        try:
            check_runtime(settings.runtime)  # a missing extra is one line, before any port
        except RuntimeUnavailableError as err:
            raise ListenError(str(err)) from err
        http_socket = bind_http(settings)
        try:
            session = open_zenoh(settings) if settings.zenoh_enabled else None
        except ListenError:
            http_socket.close()
            raise
    except ListenError as err:
        print(f"mapdream-server: {err}", file=sys.stderr)
        return CANNOT_LISTEN

    import torch
    import uvicorn

    from mapdream_server.http_app import create_app

    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    app = create_app(settings, zenoh_session=session)
    server = uvicorn.Server(
        uvicorn.Config(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    )
    host, port = http_socket.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    # uvicorn says where it listens only for the sockets it binds itself
    log.info("HTTP on http://%s:%d (press Ctrl+C to quit)", shown, port)
    try:
        server.run(sockets=[http_socket])
    except KeyboardInterrupt:  # uvicorn re-raises the Ctrl-C it shut down on (as uvicorn.run)
        pass
    finally:
        http_socket.close()
    return 0 if server.started else STARTUP_FAILURE


if __name__ == "__main__":
    sys.exit(main())
