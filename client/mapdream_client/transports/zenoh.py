"""The Zenoh transport: a step is a query on `mapdream/<robot_id>/step`.

Key expressions (the server's Zenoh bridge declares the queryables):
- `mapdream/<robot_id>/step`: query payload a serialized `StepRequest`, reply payload a
  serialized `StepReply` (its `response`, or its `error` for a refusal);
- `mapdream/server/info`: no payload, reply a serialized `ServerInfo`.

The session is a peer with explicit endpoints (`tcp/HOST:7447`) and multicast scouting off:
the robot connects to the server (or a router) directly and never floods the network.
Zenoh keeps reconnecting those endpoints in the background; a query that finds no
queryable (the server not up yet, or the link down) answers nothing at once, which the
client treats as `unreachable` and retries with backoff. Written against the zenoh 1.x
Python API (`zenoh.open(Config)`, `Session.get(..., payload=, timeout=)`, `Reply.ok/err`).
"""

from __future__ import annotations

import json
import re
import time
from typing import TypeVar

import zenoh
from google.protobuf.message import DecodeError, Message

from mapdream_client import mapdream_pb2 as pb
from mapdream_client.results import BAD_REPLY, TIMEOUT, UNREACHABLE, MapDreamClientError

INFO_KEY = "mapdream/server/info"
M = TypeVar("M", bound=Message)
ROBOT_ID_PATTERN = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")  # as the server's zenoh_keys.py
RESERVED_CHUNKS = ("server", "admin")


def step_key(robot_id: str) -> str:
    """`mapdream/<robot_id>/step`; ValueError when `robot_id` cannot be its robot chunk."""
    if not ROBOT_ID_PATTERN.match(robot_id) or robot_id in RESERVED_CHUNKS:
        raise ValueError(
            f"robot id {robot_id!r}: expected 1-128 letters, digits and . _ : - "
            f"(not {' or '.join(RESERVED_CHUNKS)})"
        )
    return f"mapdream/{robot_id}/step"


def peer_config(endpoints: list[str], multicast_scouting: bool = False) -> zenoh.Config:
    """A peer-mode config that connects to `endpoints` (e.g. `tcp/127.0.0.1:7447`)."""
    if not endpoints:
        raise ValueError("at least one Zenoh endpoint is needed, e.g. tcp/127.0.0.1:7447")
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("connect/endpoints", json.dumps(list(endpoints)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    return config


class ZenohTransport:
    """A `Transport` over one Zenoh session.

    Args:
        endpoints: where the server (or a router) listens, e.g. `["tcp/127.0.0.1:7447"]`.
        robot_id: this robot's id, the `<robot_id>` of the step key.
        timeout_s: longest wait for a reply, seconds.
        connect_timeout_s: how long to wait at start for the link to a server or router
            (not an error when it does not come: Zenoh keeps trying, steps retry).
        session: an open `zenoh.Session` to use instead of opening one (not closed here).
    """

    def __init__(
        self,
        endpoints: list[str],
        robot_id: str,
        timeout_s: float = 10.0,
        connect_timeout_s: float = 3.0,
        session: zenoh.Session | None = None,
    ) -> None:
        self.endpoints = list(endpoints)
        self.key = step_key(robot_id)
        self.timeout_s = timeout_s
        self._owned = session is None
        self._session = session if session is not None else zenoh.open(peer_config(endpoints))
        self.connected = self._wait_for_link(connect_timeout_s)

    def _wait_for_link(self, timeout_s: float) -> bool:
        """Wait (bounded) until a peer or router is connected; whether one is."""
        deadline = time.monotonic() + timeout_s
        while True:
            info = self._session.info
            if info.peers_zid() or info.routers_zid():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def step(self, request: pb.StepRequest) -> pb.StepResponse:
        """Query the step key; the reply's `StepResponse` (or its `Error`, raised)."""
        reply = self._query(self.key, request.SerializeToString(), pb.StepReply)
        if reply.WhichOneof("result") == "error":
            raise MapDreamClientError.from_proto(reply.error)
        if reply.WhichOneof("result") != "response":
            raise MapDreamClientError(0, BAD_REPLY, f"{self.key}: a StepReply with no result")
        return reply.response

    def info(self) -> pb.ServerInfo:
        """Query `mapdream/server/info`."""
        return self._query(INFO_KEY, None, pb.ServerInfo)

    def close(self) -> None:
        """Close the session (when this transport opened it)."""
        if self._owned:
            self._session.close()

    def _query(self, key: str, payload: bytes | None, kind: type[M]) -> M:
        replies = self._session.get(key, payload=payload, timeout=self.timeout_s)
        for reply in replies:
            if reply.ok is not None:
                return _parse(kind, reply.ok.payload.to_bytes(), key)
            raise _reply_error(key, reply.err.payload.to_bytes())
        where = ", ".join(self.endpoints)
        raise MapDreamClientError(0, UNREACHABLE, f"no MapDream server answers {key} at {where}")


def _parse(kind: type[M], data: bytes, key: str) -> M:
    try:
        return kind.FromString(data)
    except DecodeError:
        name = kind.DESCRIPTOR.full_name
        raise MapDreamClientError(0, BAD_REPLY, f"{key}: the reply is not a {name}") from None


def _reply_error(key: str, data: bytes) -> MapDreamClientError:
    """A Zenoh error reply: the query timed out, or a server sent an `Error`/`StepReply`."""
    if data == b"Timeout":
        return MapDreamClientError(0, TIMEOUT, f"{key}: no reply in time")
    for kind in (pb.StepReply, pb.Error):
        try:
            message = kind.FromString(data)
        except DecodeError:
            continue
        error = message.error if isinstance(message, pb.StepReply) else message
        if error.code:
            return MapDreamClientError.from_proto(error)
    text = data[:200].decode("utf-8", "replace")
    return MapDreamClientError(0, BAD_REPLY, f"{key}: error reply {text!r}")
