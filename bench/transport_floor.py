"""The bare transports' round trip on this machine: the floor under what our server adds.

A child process serves a trivial FastAPI route (uvicorn, the server's HTTP stack) and a
trivial Zenoh queryable that answers from its callback; this process sends them a robot's
step-sized payload through httpx and a Zenoh session, the two clients the robots use. Each
round trip is timed twice: back to back, and after a pause as long as one model step (what a
closed-loop robot does: it waits for the model, then sends). On a VM the pause costs: idle
threads must be woken on both sides (the issue's quoted 0.3 ms Zenoh / 1.7 ms FastAPI are
back-to-back figures). Bounded: `rounds` requests per figure, loopback only.

`python -m mapdream_bench.transport_floor serve --http-port P --zenoh-endpoint E` is the child.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable

import httpx
import numpy as np

from mapdream_bench.server_proc import free_port

LOOPBACK = "127.0.0.1"
KEY = "mapdream-bench/floor"
REPLY = b"r" * 256  # about a StepReply without the BEV
PROTOBUF = {"content-type": "application/x-protobuf"}
START_TIMEOUT_S = 60.0


def _listen_config(endpoint: str):
    """The child's peer config: listen on `endpoint`, no scouting (as the server's)."""
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return config


def serve(http_port: int, zenoh_endpoint: str) -> None:
    """The child: the trivial route and queryable, until killed."""
    import uvicorn
    import zenoh
    from fastapi import FastAPI, Request, Response

    app = FastAPI()

    @app.post("/echo")
    async def echo(request: Request) -> Response:
        await request.body()
        return Response(REPLY, media_type=PROTOBUF["content-type"])

    def answer(query: zenoh.Query) -> None:
        with query:
            query.reply(KEY, REPLY)

    session = zenoh.open(_listen_config(zenoh_endpoint))
    queryable = session.declare_queryable(KEY, answer)
    try:
        uvicorn.run(app, host=LOOPBACK, port=http_port, log_level="warning")
    finally:
        queryable.undeclare()
        session.close()


def _timed(call: Callable[[], None], rounds: int, pause_s: float) -> list[float]:
    for _ in range(3):  # connections, first-call costs
        call()
    times = []
    for _ in range(rounds):
        if pause_s:
            time.sleep(pause_s)
        t0 = time.perf_counter()
        call()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _p50(values: list[float]) -> float:
    return round(float(np.median(values)), 3)


def _wait(ready: Callable[[], bool], what: str, child: subprocess.Popen) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        if child.poll() is not None:
            raise RuntimeError(f"the transport-floor server exited ({child.returncode})")
        try:
            if ready():
                return
        except (httpx.HTTPError, OSError):
            pass
        time.sleep(0.1)
    raise RuntimeError(f"the transport-floor server's {what} did not answer within 60 s")


def measure_floors(pause_ms: float, payload_bytes: int, rounds: int = 40) -> list[dict]:
    """Bare HTTP and Zenoh round trips of `payload_bytes`: back to back and after `pause_ms`.

    Returns one record per transport: `p50_ms` (after the pause), `back_to_back_p50_ms`,
    `pause_ms`, `payload_bytes`, `rounds`.
    """
    import zenoh

    from mapdream_client.transports.zenoh import peer_config

    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/{LOOPBACK}:{zenoh_port}"
    command = [sys.executable, "-m", "mapdream_bench.transport_floor", "serve",
               "--http-port", str(http_port), "--zenoh-endpoint", endpoint]  # fmt: skip
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    payload = b"p" * payload_bytes
    try:
        http = httpx.Client(base_url=f"http://{LOOPBACK}:{http_port}", timeout=10.0)
        session = zenoh.open(peer_config([endpoint]))  # the robots' own config
        try:
            post = lambda: http.post("/echo", content=payload, headers=PROTOBUF).read()  # noqa: E731
            _wait(lambda: post() is not None, "HTTP route", child)

            def query() -> None:
                replies = [r for r in session.get(KEY, payload=payload, timeout=5.0) if r.ok]
                if not replies:
                    raise OSError("no reply")

            _wait(lambda: query() is None, "Zenoh queryable", child)
            records = []
            for kind, call in (("http", post), ("zenoh", query)):
                records.append(
                    {
                        "transport": kind,
                        "pause_ms": round(pause_ms, 1),
                        "payload_bytes": payload_bytes,
                        "rounds": rounds,
                        "p50_ms": _p50(_timed(call, rounds, pause_ms / 1e3)),
                        "back_to_back_p50_ms": _p50(_timed(call, rounds, 0.0)),
                    }
                )
            return records
        finally:
            http.close()
            session.close()
    finally:
        child.kill()
        child.wait(10)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="the transport-floor child server")
    sub = parser.add_subparsers(dest="command", required=True)
    child = sub.add_parser("serve", help="serve the trivial route and queryable until killed")
    child.add_argument("--http-port", type=int, required=True)
    child.add_argument("--zenoh-endpoint", required=True)
    args = parser.parse_args(argv)
    serve(args.http_port, args.zenoh_endpoint)


if __name__ == "__main__":
    main()
