"""How a client reaches a server: one small `Transport` contract, HTTP and Zenoh behind it.

A transport sends one `StepRequest` and returns the server's `StepResponse`, or raises
`MapDreamClientError`: the server's status and code for a refusal, status 0 with
`unreachable` when nothing reached a server or `timeout` when the request left but no
answer came (the server may have run the step; it answers a resend with the same answer).
Retries, sessions and statistics live in `MapDreamClient`, above every transport.
"""

from __future__ import annotations

from typing import Protocol

from mapdream_client import mapdream_pb2 as pb


class Transport(Protocol):
    """One request, one answer; no state beyond the connection."""

    def step(self, request: pb.StepRequest) -> pb.StepResponse:
        """Send one step; the server's answer (raises MapDreamClientError)."""
        ...

    def info(self) -> pb.ServerInfo:
        """The server's `ServerInfo` (raises MapDreamClientError)."""
        ...

    def close(self) -> None:
        """Release the connection."""
        ...


__all__ = ["Transport"]
