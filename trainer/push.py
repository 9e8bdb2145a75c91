"""Hot-push: announce a written checkpoint to running servers, over HTTP or Zenoh.

Why: RFT improves the model while robots drive; servers should pick each checkpoint up
without a restart and without failing a request (the server verifies, warms up and swaps;
docs/server.md). Training must never wait on, or die of, a server that is down: pushes run
on a background thread, retry with backoff, and a newer checkpoint replaces one that is
still waiting. Both transports end in the server's `StepService.announce`.

Targets: `http://host:port` (POST /v1/admin/checkpoint with the admin bearer token), or
`zenoh` / `zenoh:ENDPOINT` (a `CheckpointAnnouncement` on `mapdream/admin/checkpoint`, then
the server's `CheckpointResult` is awaited; ENDPOINT defaults to the server's default
listener tcp/127.0.0.1:7447). The path is sent as the trainer sees it: servers must see the
same path (a shared volume in docker/compose.yaml).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("mapdream.push")

DEFAULT_ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
ADMIN_TOKEN_ENV = "MAPDREAM_ADMIN_TOKEN"


class PushError(RuntimeError):
    """A push that failed; `retry` says whether trying again may help."""

    def __init__(self, message: str, retry: bool) -> None:
        super().__init__(message)
        self.retry = retry


@dataclass(frozen=True)
class PushTarget:
    """Where to announce: an HTTP base URL, or a Zenoh endpoint."""

    kind: str  # "http" or "zenoh"
    address: str

    @classmethod
    def parse(cls, spec: str) -> PushTarget:
        """`http(s)://host:port`, `zenoh` or `zenoh:tcp/HOST:PORT`; raises ValueError."""
        if spec.startswith(("http://", "https://")):
            return cls("http", spec.rstrip("/"))
        if spec == "zenoh":
            return cls("zenoh", DEFAULT_ZENOH_ENDPOINT)
        if spec.startswith("zenoh:") and spec[6:]:
            return cls("zenoh", spec[6:])
        raise ValueError(
            f"push target {spec!r}: expected http://HOST:PORT, zenoh or zenoh:tcp/HOST:PORT"
        )

    def __str__(self) -> str:
        return self.address if self.kind == "http" else f"zenoh:{self.address}"


def read_admin_token(token: str | None = None, token_file: str | os.PathLike | None = None) -> str:
    """The admin token: given, else read from a file, else $MAPDREAM_ADMIN_TOKEN, else ''."""
    if token:
        return token
    if token_file:
        return Path(token_file).read_text().strip()
    return os.environ.get(ADMIN_TOKEN_ENV, "")


def announce_http(url: str, path: str, version: str, token: str, timeout_s: float = 60.0) -> str:
    """POST the checkpoint to one server; the model version it then serves.

    Raises PushError (retry=True when the server is unreachable, busy or failing; False when
    it refused the checkpoint or the token).
    """
    import httpx

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        r = httpx.post(
            f"{url}/v1/admin/checkpoint",
            json={"path": path, "version": version},
            headers=headers,
            timeout=timeout_s,
        )
    except httpx.HTTPError as err:
        raise PushError(f"{url}: {type(err).__name__}: {err}", retry=True) from None
    if r.status_code == 200:
        return str(r.json().get("model_version", ""))
    retry = r.status_code in (408, 429) or r.status_code >= 500
    hint = " (a server without an admin token has no admin routes)" if r.status_code == 404 else ""
    raise PushError(f"{url}: HTTP {r.status_code}: {r.text[:300]}{hint}", retry=retry)


def announce_zenoh(
    endpoint: str, path: str, version: str, token: str, timeout_s: float = 60.0
) -> str:
    """Publish the announcement and wait for a server's result; the model version it serves.

    Raises PushError: retry=True when no server answered in time, False when one refused.
    """
    import zenoh

    from mapdream_client import mapdream_pb2 as pb
    from mapdream_client.transports.zenoh import peer_config
    from mapdream_server import zenoh_keys as keys

    results: list = []
    got = threading.Event()

    def on_result(sample: zenoh.Sample) -> None:
        results.append(pb.CheckpointResult.FromString(sample.payload.to_bytes()))
        got.set()

    session = zenoh.open(peer_config([endpoint]))
    try:
        sub = session.declare_subscriber(keys.ADMIN_CHECKPOINT_RESULT, on_result)
        deadline = time.monotonic() + min(timeout_s, 10.0)
        while not (session.info.peers_zid() or session.info.routers_zid()):
            if time.monotonic() > deadline:
                raise PushError(f"zenoh:{endpoint}: no server or router reachable", retry=True)
            time.sleep(0.05)
        time.sleep(0.2)  # let the subscription reach the server before announcing
        message = pb.CheckpointAnnouncement(path=path, version=version, token=token)
        session.put(keys.ADMIN_CHECKPOINT, message.SerializeToString())
        if not got.wait(timeout_s):
            raise PushError(
                f"zenoh:{endpoint}: no CheckpointResult within {timeout_s:.0f} s (wrong token?)",
                retry=True,
            )
        result = results[0]
        sub.undeclare()
    finally:
        session.close()
    if result.WhichOneof("result") == "error":
        raise PushError(f"zenoh:{endpoint}: refused: {result.error.message}", retry=False)
    return result.info.model_version


def announce(target: PushTarget, path: str, version: str, token: str, timeout_s: float) -> str:
    """One attempt at one target."""
    fn = announce_http if target.kind == "http" else announce_zenoh
    return fn(target.address, path, version, token, timeout_s)


Report = Callable[[dict], None]  # one record per finished push (ok or given up)


class Pusher:
    """Pushes checkpoints to targets on a background thread; `push` never blocks or raises.

    Each target gets up to `attempts` tries with exponential backoff (1, 2, 4, ... s, at
    most 30 s). When a newer checkpoint arrives while an older one still waits for a
    target, the older one is dropped for that target.
    """

    def __init__(
        self,
        targets: list[PushTarget],
        token: str = "",
        attempts: int = 5,
        timeout_s: float = 60.0,
        report: Report | None = None,
        backoff_s: float = 1.0,
    ) -> None:
        self.targets, self.token, self.attempts = targets, token, attempts
        self.timeout_s, self.backoff_s = timeout_s, backoff_s
        self.report = report or (lambda record: None)
        self._latest: tuple[str, str] | None = None
        self._wake = threading.Condition()
        self._closing = False
        self._busy = False
        self._thread = threading.Thread(target=self._run, name="mapdream-push", daemon=True)
        if targets:
            self._thread.start()

    def push(self, path: str | os.PathLike, version: str) -> None:
        """Queue a checkpoint (absolute path) for every target."""
        if not self.targets:
            return
        with self._wake:
            self._latest = (str(Path(path).resolve()), version)
            self._wake.notify()

    def close(self, timeout_s: float = 120.0) -> None:
        """Finish the queued push (bounded by timeout_s), then stop the thread."""
        if not self.targets:
            return
        deadline = time.monotonic() + timeout_s
        with self._wake:
            while (self._latest is not None or self._busy) and time.monotonic() < deadline:
                self._wake.wait(0.1)
            self._closing = True
            self._wake.notify()
        self._thread.join(max(0.0, deadline - time.monotonic()) + 1.0)

    def _run(self) -> None:
        while True:
            with self._wake:
                while self._latest is None and not self._closing:
                    self._wake.wait()
                if self._closing:
                    return
                path, version = self._latest
                self._latest, self._busy = None, True
            try:
                for target in self.targets:
                    self._push_one(target, path, version)
            finally:
                with self._wake:
                    self._busy = False
                    self._wake.notify_all()

    def _superseded(self) -> bool:
        with self._wake:
            return self._latest is not None or self._closing

    def _push_one(self, target: PushTarget, path: str, version: str) -> None:
        record = {"stage": "push", "target": str(target), "path": path, "version": version}
        for attempt in range(1, self.attempts + 1):
            t0 = time.perf_counter()
            try:
                served = announce(target, path, version, self.token, self.timeout_s)
            except PushError as err:
                log.warning("push %s to %s, attempt %d: %s", version, target, attempt, err)
                if not err.retry or attempt == self.attempts:
                    self.report(record | {"ok": False, "attempts": attempt, "error": str(err)})
                    return
                wait = min(self.backoff_s * 2 ** (attempt - 1), 30.0)
                end = time.monotonic() + wait
                while time.monotonic() < end:
                    if self._superseded():  # a newer checkpoint (or shutdown) replaces this one
                        self.report(record | {"ok": False, "attempts": attempt, "superseded": True})
                        return
                    time.sleep(0.05)
                continue
            except Exception as err:  # never let a push kill the training thread's partner
                log.exception("push %s to %s failed", version, target)
                self.report(record | {"ok": False, "attempts": attempt, "error": repr(err)})
                return
            ms = (time.perf_counter() - t0) * 1e3
            self.report(record | {"ok": True, "attempts": attempt, "served": served, "ms": ms})
            return


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The `push` flags."""
    p.add_argument("checkpoint", type=Path, help="checkpoint directory (the path servers see)")
    p.add_argument(
        "--to", action="append", required=True, metavar="TARGET",
        help="http://HOST:PORT, zenoh or zenoh:tcp/HOST:PORT (repeatable)",
    )  # fmt: skip
    p.add_argument("--version", default="", help="expected model version (default: its own)")
    p.add_argument("--admin-token", default="", help=f"admin token (else ${ADMIN_TOKEN_ENV})")
    p.add_argument("--admin-token-file", help="a file holding the admin token")
    p.add_argument("--attempts", type=int, default=5, help="tries per server (default 5)")
    p.add_argument("--timeout", type=float, default=60.0, help="seconds per try (default 60)")


def run_cli(args: argparse.Namespace) -> int:
    """Entry point of `mapdream-trainer push`: one JSON line per server; exit 1 on a failure."""
    from mapdream.model.checkpoint import CheckpointError, read_manifest

    try:
        targets = [PushTarget.parse(t) for t in args.to]
        version = args.version or read_manifest(args.checkpoint).model_version
        token = read_admin_token(args.admin_token, args.admin_token_file)
    except (ValueError, OSError, CheckpointError) as err:
        raise SystemExit(f"error: {err}") from None
    if args.attempts < 1 or args.timeout <= 0:
        raise SystemExit("error: --attempts must be >= 1 and --timeout > 0")
    records: list[dict] = []
    pusher = Pusher(targets, token, args.attempts, args.timeout, records.append)
    pusher.push(args.checkpoint, version)
    pusher.close(timeout_s=args.attempts * (args.timeout + 30.0))
    for r in records:
        print(json.dumps(r), file=sys.stdout if r["ok"] else sys.stderr)
    return 0 if len(records) == len(targets) and all(r["ok"] for r in records) else 1
