"""`mapdream-server`: serve the MapDream step over HTTP (uvicorn) and Zenoh.

Every option is a `ServerSettings` field (its description is the help text); an option
given on the command line overrides the `MAPDREAM_*` environment variable, which overrides
the default. The resolved settings are logged at start (the admin token masked).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from pydantic import ValidationError

from mapdream_server.settings import ENV_PREFIX, ServerSettings

log = logging.getLogger("mapdream_server")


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
        parser.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            metavar=name.split("_")[-1].upper(),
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


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mapdream-server`."""
    settings = parse_settings(argv)
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    log.info("settings: %s", json.dumps(settings.summary(), sort_keys=True))
    import torch
    import uvicorn

    from mapdream_server.http_app import create_app

    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    app = create_app(settings)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level)
    return 0


if __name__ == "__main__":
    sys.exit(main())
