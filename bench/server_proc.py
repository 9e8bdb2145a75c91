"""A `mapdream-server` child process for the bench: loopback ports, ready wait, clean stop.

The server is started as its real command line (`python -m mapdream_server.cli`, what the
`mapdream-server` script runs), with HTTP on 127.0.0.1 and Zenoh listening on loopback,
so what is measured is what a deployment runs. Its log goes to a file whose tail is shown
when it fails to start. It is always stopped (SIGTERM, then SIGKILL) when the `with` block
ends, whatever happened inside.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType

import httpx

LOOPBACK = "127.0.0.1"


class ServerStartError(RuntimeError):
    """The server did not become ready (it exited, or readiness timed out)."""


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port on `host` that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def server_command(
    checkpoint: Path,
    port: int,
    zenoh_port: int,
    threads: int,
    extra_args: list[str] | None = None,
) -> list[str]:
    """The `mapdream-server` command line of a bench server (its real options)."""
    return [
        sys.executable,
        "-m",
        "mapdream_server.cli",
        "--checkpoint-dir",
        str(checkpoint),
        "--host",
        LOOPBACK,
        "--port",
        str(port),
        "--zenoh-listen",
        f"tcp/{LOOPBACK}:{zenoh_port}",
        "--torch-threads",
        str(threads),
        "--log-level",
        "warning",
        "--server-id",
        f"bench-{port}",
        *(extra_args or []),
    ]


def _checkpoint_refused(http: httpx.Client) -> bool:
    """Whether the server's start-up load failed (it then stays up, never ready)."""
    from prometheus_client.parser import text_string_to_metric_families

    for family in text_string_to_metric_families(http.get("/metrics").text):
        if family.name == "mapdream_model_loads":
            for sample in family.samples:
                if sample.labels.get("result") == "refused" and sample.value > 0:
                    return True
    return False


class ServerProcess:
    """Run a bench server for the duration of a `with` block.

    Args:
        checkpoint: the checkpoint directory it serves.
        log_path: where its stdout and stderr go.
        threads: torch intra-op threads (`--torch-threads`).
        extra_args: more `mapdream-server` options (e.g. `--batch-window-ms 2`).
        start_timeout_s: longest wait for /readyz to answer 200.
    """

    def __init__(
        self,
        checkpoint: Path,
        log_path: Path,
        threads: int = 2,
        extra_args: list[str] | None = None,
        start_timeout_s: float = 180.0,
    ) -> None:
        self.port, self.zenoh_port = free_port(), free_port()
        self.command = server_command(checkpoint, self.port, self.zenoh_port, threads, extra_args)
        self.log_path = log_path
        self.start_timeout_s = start_timeout_s
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        """Its HTTP base URL."""
        return f"http://{LOOPBACK}:{self.port}"

    @property
    def zenoh_endpoint(self) -> str:
        """Its Zenoh listen endpoint."""
        return f"tcp/{LOOPBACK}:{self.zenoh_port}"

    @property
    def pid(self) -> int:
        """The server's process id."""
        assert self.process is not None, "the server is not running"
        return self.process.pid

    def __enter__(self) -> ServerProcess:
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(
                self.command, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
            )
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        with httpx.Client(base_url=self.url, timeout=2.0) as http:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise ServerStartError(
                        f"the server exited with status {self.process.returncode}:\n"
                        f"{self.log_tail()}"
                    )
                try:
                    if http.get("/readyz").status_code == 200:
                        return
                    if _checkpoint_refused(http):
                        raise ServerStartError(
                            f"the server refused its checkpoint:\n{self.log_tail()}"
                        )
                except httpx.TransportError:
                    pass  # not listening yet
                time.sleep(0.2)
        raise ServerStartError(
            f"the server was not ready after {self.start_timeout_s:.0f} s:\n{self.log_tail()}"
        )

    def log_tail(self, lines: int = 20) -> str:
        """The last lines of the server's log."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return "(no log)"
        return "\n".join(text.splitlines()[-lines:])

    def stop(self, timeout_s: float = 15.0) -> None:
        """SIGTERM, wait, then SIGKILL; idempotent."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout_s)
