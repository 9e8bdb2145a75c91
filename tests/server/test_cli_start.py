"""`mapdream-server` start-up from the command line: a taken port is one line, not a traceback.

Each test holds a real listening socket on loopback and starts the CLI on that port, as a
user who already runs a server (or anything else on 8000 / 7447) would.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from mapdream_server import cli
from mapdream_server.settings import ServerSettings
from tests.server.conftest import free_port


@contextmanager
def held_port() -> Iterator[int]:
    """A loopback TCP port with a listening socket on it (released at exit)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        yield sock.getsockname()[1]


def run_server(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAPDREAM_")}
    return subprocess.run(
        [sys.executable, "-m", "mapdream_server.cli", *args],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip


def last_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert lines, "nothing on stderr"
    return lines[-1]


def test_a_taken_http_port_ends_in_one_line_naming_it_and_the_option():
    with held_port() as port:
        done = run_server("--port", str(port), "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}")
    assert done.returncode == cli.CANNOT_LISTEN != 0
    assert "Traceback" not in done.stderr, done.stderr
    line = last_line(done.stderr)
    assert line.startswith("mapdream-server: HTTP port ")
    assert re.search(rf"\bport {port}\b", line) and "already in use" in line
    assert "--port" in line and "MAPDREAM_PORT" in line
    assert done.stdout == ""


def test_a_taken_zenoh_port_ends_in_one_line_naming_it_and_the_option():
    with held_port() as port:
        done = run_server("--port", str(free_port()), "--zenoh-listen", f"tcp/127.0.0.1:{port}")
    assert done.returncode == cli.CANNOT_LISTEN != 0
    assert "Traceback" not in done.stderr, done.stderr
    line = last_line(done.stderr)
    assert line.startswith(f"mapdream-server: Zenoh port {port} (tcp/127.0.0.1:{port})")
    assert "already in use" in line
    assert "--zenoh-listen" in line and "MAPDREAM_ZENOH_LISTEN" in line
    assert "--zenoh-enabled false" in line


def test_an_address_that_cannot_be_bound_is_one_plain_message():
    # 192.0.2.1 is TEST-NET-1 (RFC 5737): never an address of this machine
    with pytest.raises(cli.ListenError, match=r"cannot listen for HTTP on 192\.0\.2\.1:") as err:
        cli.bind_http(ServerSettings(host="192.0.2.1", port=free_port()))
    assert "--host" in str(err.value) and "\n" not in str(err.value)


def test_a_refused_zenoh_endpoint_that_is_not_taken_is_one_plain_message():
    settings = ServerSettings(zenoh_listen=[f"tcp/192.0.2.1:{free_port()}"])
    with pytest.raises(cli.ListenError, match="cannot open the Zenoh session") as err:
        cli.open_zenoh(settings)
    text = str(err.value)
    assert "\n" not in text and "--zenoh-listen" in text and "already in use" not in text


def test_the_http_socket_is_free_again_after_a_taken_zenoh_port():
    http = free_port()
    with held_port() as zenoh_port:
        done = run_server("--port", str(http), "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}")
    assert done.returncode == cli.CANNOT_LISTEN
    settings = ServerSettings(port=http)
    cli.bind_http(settings).close()  # bindable: the failed start left nothing behind


# --- metavars ----------------------------------------------------------------------------------


def test_every_metavar_says_what_the_option_takes():
    """The rule: a metavar is one of the value kinds `cli.VALUE_KINDS` (a type such as N, BOOL,
    PATH, ENDPOINTS, or a unit such as SECONDS, MS, BYTES, PIXELS), and it is never the
    upper-cased last word of the option's name unless that word is itself such a kind
    (--port PORT, --host HOST are fine; --max-sessions SESSIONS, --zenoh-enabled ENABLED,
    --max-frames-per-request REQUEST are not)."""
    parser = cli.build_parser()
    seen = {}
    for action in parser._actions:  # argparse keeps no public list of its options
        if action.dest == "help":
            continue
        option = action.option_strings[0]
        tail = option.rsplit("-", 1)[-1].upper()
        assert action.metavar in cli.VALUE_KINDS, f"{option} {action.metavar}"
        assert action.metavar != tail or tail in cli.VALUE_KINDS, f"{option} {action.metavar}"
        seen[action.dest] = action.metavar
    fields = ServerSettings.model_fields
    assert set(seen) == set(fields)
    for name, field in fields.items():
        if field.annotation is bool:
            assert seen[name] == "BOOL", name
        if field.annotation is int and name != "port" and not name.endswith(("_bytes", "_px")):
            assert seen[name] == "N", name
    assert seen["session_ttl_s"] == seen["request_timeout_s"] == "SECONDS"
    assert seen["zenoh_listen"] == seen["zenoh_connect"] == "ENDPOINTS"
    assert seen["checkpoint_dir"] == seen["zenoh_config_file"] == "PATH"


def test_options_still_parse_with_the_new_metavars():
    s = cli.parse_settings(
        ["--zenoh-enabled", "false", "--zenoh-listen", "tcp/127.0.0.1:1,tcp/[::1]:2",
         "--session-ttl-s", "5", "--max-body-bytes", "2048"]
    )  # fmt: skip
    assert not s.zenoh_enabled and s.zenoh_listen == ["tcp/127.0.0.1:1", "tcp/[::1]:2"]
    assert (s.session_ttl_s, s.max_body_bytes) == (5.0, 2048)
