"""What a step gives back (`StepResult`) and the client's one error type.

Every refused or failed request surfaces as `MapDreamClientError`: a server refusal carries
the server's HTTP status and `mapdream.v1.Error` code (docs/server.md, "Error codes"); a
failure on the client's side carries status 0 and one of the `CLIENT_*` codes below.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mapdream_client import mapdream_pb2 as pb

# Client-side error codes (status 0): the request never got a server's answer.
UNREACHABLE = "unreachable"  # connection refused / no Zenoh queryable: nothing was sent
TIMEOUT = "timeout"  # sent, but no answer in time or the connection broke (resent: the
# server answers a resend of a step that did run with that step's answer)
BAD_REPLY = "bad_reply"  # an answer that does not parse as the expected message
NO_INSTRUCTION = "no_instruction"  # the first step of an episode needs an instruction
BAD_FRAME = "bad_frame"  # not a uint8 (H, W, 3) array

ACTION_NAMES: tuple[str, ...] = tuple(pb.Action.Name(i) for i in sorted(pb.Action.values()))


class MapDreamClientError(Exception):
    """A refused or failed request.

    Attributes:
        status: the server's HTTP status (400, 404, 409, 422, 429, 503, ...); 0 when the
            failure is on the client's side (see the `code`).
        code: the machine-readable kind: the server's (`bad_image`, `sequence_gap`,
            `model_changed`, `overloaded`, ...) or a client code (`unreachable`, `timeout`,
            `bad_reply`, `no_instruction`, `bad_frame`).
        message: what a person can act on.
        retry_after_s: for 429/503, when the server asked to be tried again (0: not said).
    """

    def __init__(self, status: int, code: str, message: str, retry_after_s: float = 0.0) -> None:
        super().__init__(f"{code} ({status}): {message}" if status else f"{code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.retry_after_s = retry_after_s

    @classmethod
    def from_proto(cls, error: pb.Error, status: int | None = None) -> MapDreamClientError:
        """The error a server's `mapdream.v1.Error` describes (`status` overrides its own)."""
        code = error.code or "http_error"
        return cls(status or error.status, code, error.message, error.retry_after_s)

    @property
    def retryable(self) -> bool:
        """Whether sending the same request again can succeed (overload, unreachable, no answer)."""
        return self.status in (429, 503) or self.code in (UNREACHABLE, TIMEOUT)


@dataclass(frozen=True)
class StepResult:
    """One answered step: the action chunk to execute in order, then step again.

    Attributes:
        actions: action names (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT), up to 3.
        action_ids: the same actions as habitat ids (0..3).
        valid: the policy's output parsed as a well-formed chunk.
        bev: the generated BEV map, uint8 (S, S, 3) with channels occupancy, distance,
            landmark; None unless asked (`ClientConfig.return_bev`).
        model_version: the checkpoint that answered.
        step_index: the episode's step count on the server, from 0.
        last_sequence: the newest frame number the server has seen in this episode.
        session_id: the session this step belongs to.
        server_timings_ms: the server's per-stage timings (decode, queue, encode, map,
            policy, bev_decode, total), milliseconds.
        round_trip_ms: request sent -> answer parsed, measured by the client.
        reset: this step started a new episode (first step, `reset()`, or an automatic
            reset after `model_changed` / `unknown_session`).
        goal_reach: a gated model's probability that the goal is within reach (the server
            vetoed STOP below its threshold); None when the model has no stop gate.
    """

    actions: tuple[str, ...]
    action_ids: tuple[int, ...]
    valid: bool
    bev: np.ndarray | None
    model_version: str
    step_index: int
    last_sequence: int
    session_id: str
    server_timings_ms: dict[str, float] = field(default_factory=dict)
    round_trip_ms: float = 0.0
    reset: bool = False
    goal_reach: float | None = None

    @property
    def stop(self) -> bool:
        """The chunk asks to stop (its first STOP ends the episode; empty counts as STOP)."""
        return not self.action_ids or 0 in self.action_ids
