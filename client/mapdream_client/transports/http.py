"""The HTTP transport: `POST /step` and `GET /v1/info` as `application/x-protobuf`.

Status codes and bodies are the server's (docs/server.md): 200 carries a serialized
`StepResponse` (or `ServerInfo`); any other status a serialized `mapdream.v1.Error`, with
`Retry-After` (seconds) on 429 and 503. A body that is not a protobuf `Error` (a proxy's
HTML page, say) still becomes a `MapDreamClientError` with the HTTP status.
"""

from __future__ import annotations

from typing import TypeVar

import httpx
from google.protobuf.message import DecodeError, Message

from mapdream_client import mapdream_pb2 as pb
from mapdream_client.results import BAD_REPLY, TIMEOUT, UNREACHABLE, MapDreamClientError

PROTOBUF = "application/x-protobuf"
_HEADERS = {"content-type": PROTOBUF, "accept": PROTOBUF}
M = TypeVar("M", bound=Message)


class HttpTransport:
    """A `Transport` over one `httpx.Client` (keep-alive connections, reconnects itself).

    Args:
        base_url: the server, e.g. `http://127.0.0.1:8000`.
        timeout_s: longest wait for an answer (read/write), seconds.
        connect_timeout_s: longest wait to open a connection, seconds.
        transport: an httpx transport to use instead of the network (tests).
    """

    def __init__(
        self,
        base_url: str,
        timeout_s: float = 10.0,
        connect_timeout_s: float = 3.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(f"server URL {base_url!r}: expected http://HOST:PORT")
        self.base_url = base_url.rstrip("/")
        timeout = httpx.Timeout(timeout_s, connect=connect_timeout_s)
        self._http = httpx.Client(base_url=self.base_url, timeout=timeout, transport=transport)

    def step(self, request: pb.StepRequest) -> pb.StepResponse:
        """POST the request to /step; the `StepResponse`."""
        body = request.SerializeToString()
        response = self._send("POST", "/step", body)
        return _parse(pb.StepResponse, response)

    def info(self) -> pb.ServerInfo:
        """GET /v1/info as protobuf."""
        return _parse(pb.ServerInfo, self._send("GET", "/v1/info", None))

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def _send(self, method: str, path: str, body: bytes | None) -> httpx.Response:
        try:
            return self._http.request(method, path, content=body, headers=_HEADERS)
        except (httpx.ConnectError, httpx.ConnectTimeout) as err:
            raise MapDreamClientError(
                0, UNREACHABLE, f"cannot reach {self.base_url}: {err or type(err).__name__}"
            ) from None
        except httpx.TimeoutException as err:
            raise MapDreamClientError(
                0, TIMEOUT, f"{method} {self.base_url}{path}: no answer in time ({err})"
            ) from None
        except httpx.TransportError as err:  # reset or broken connection mid-request
            raise MapDreamClientError(
                0, TIMEOUT, f"{method} {self.base_url}{path}: connection lost ({err})"
            ) from None


def _parse(kind: type[M], response: httpx.Response) -> M:
    """The 200 body as `kind`, or the error body as a raised MapDreamClientError."""
    if response.status_code != 200:
        raise _error(response)
    try:
        return kind.FromString(response.content)
    except DecodeError:
        raise MapDreamClientError(
            0, BAD_REPLY, f"the answer is not a {kind.DESCRIPTOR.full_name} protobuf"
        ) from None


def _error(response: httpx.Response) -> MapDreamClientError:
    """A non-200 answer as the client's error (the server's code when it sent an Error)."""
    status = response.status_code
    retry_after = _retry_after_s(response.headers.get("retry-after"))
    if response.headers.get("content-type", "").startswith(PROTOBUF):
        try:
            error = pb.Error.FromString(response.content)
            err = MapDreamClientError.from_proto(error, status)
            err.retry_after_s = max(err.retry_after_s, retry_after)
            return err
        except DecodeError:
            pass
    text = response.text.strip().replace("\n", " ")[:200] or response.reason_phrase
    return MapDreamClientError(status, "http_error", text, retry_after)


def _retry_after_s(header: str | None) -> float:
    """Retry-After in seconds (the delta form; an HTTP date or garbage counts as 0)."""
    try:
        return max(0.0, float(header)) if header else 0.0
    except ValueError:
        return 0.0
