"""Server-side sessions: one episode per session id, bounded by a TTL and a maximum count.

A session holds the pipeline's `SessionState` (instruction, cached frame embeddings, step
count), the newest frame number, the generation of the model that serves the episode and
when it was last used. One step of a session runs at a time: `checkout` marks the session
busy (a second concurrent step gets 429 `session_busy`), so steps of one session can never
be reordered. Sessions idle longer than the TTL are dropped lazily; when the table is full
the least recently used idle session is evicted; busy sessions are never evicted.

Idempotent retries: a session remembers the digest of its step in flight and the answer
of its latest committed step, so a resend of that step (a client that timed out, or lost
its connection, cannot know whether it ran) gets the same answer (`replay`) instead of
429 `session_busy` or 409 `sequence_out_of_order`.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

from mapdream.pipeline import SessionState, StepResult
from mapdream_client import mapdream_pb2 as pb
from mapdream_server import errors
from mapdream_server.errors import StepError


def step_digest(request: pb.StepRequest) -> bytes:
    """What makes two step requests the same step: reset, instruction, frame numbers, images,
    odometry."""
    h = hashlib.sha256()
    instruction = request.instruction.encode()
    h.update(b"%d:%d:" % (request.reset, len(instruction)) + instruction)
    for frame in request.frames:
        h.update(b"%d:%d:" % (frame.sequence, len(frame.image)) + frame.image)
        if frame.HasField("odometry"):
            h.update(frame.odometry.SerializeToString(deterministic=True))
    return h.digest()


@dataclass(frozen=True)
class Committed:
    """A session's latest successful step: enough to answer a resend of it again."""

    digest: bytes
    result: StepResult
    model_version: str
    step_index: int
    last_sequence: int


@dataclass
class Session:
    """One session's server-side record; `state` is None until its first step succeeded."""

    session_id: str
    robot_id: str = ""
    state: SessionState | None = None
    generation: int = -1  # the registry generation of the model serving this episode
    model_version: str = ""
    last_sequence: int = -1  # -1: no frame yet
    last_used_s: float = 0.0
    busy: bool = False
    committed: Committed | None = None  # the latest step's answer (idempotent retries)
    inflight_digest: bytes = b""  # the step in flight (while busy) and its worker future
    inflight: Future | None = None

    def to_proto(self, now_s: float, ttl_s: float) -> pb.SessionInfo:
        """The wire form (`mapdream.v1.SessionInfo`)."""
        assert self.state is not None, "only started sessions are shown"
        return pb.SessionInfo(
            session_id=self.session_id,
            robot_id=self.robot_id,
            instruction=self.state.instruction,
            step_count=self.state.steps,
            last_sequence=self.last_sequence,
            frames_seen=self.state.frames_seen,
            model_version=self.model_version,
            idle_s=max(0.0, now_s - self.last_used_s),
            ttl_s=ttl_s,
        )


class SessionStore:
    """The session table: checkout/release around each step, TTL and LRU eviction.

    Args:
        max_sessions: started sessions kept at most.
        ttl_s: idle seconds after which a session is dropped.
        clock: monotonic seconds (tests pass a fake one).
        on_evict: called with "ttl" or "lru" for each dropped session (metrics).
    """

    def __init__(
        self,
        max_sessions: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
        on_evict: Callable[[str], None] | None = None,
    ) -> None:
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._clock = clock
        self._on_evict = on_evict or (lambda reason: None)
        self._lock = threading.Lock()
        self._sessions: OrderedDict[str, Session] = OrderedDict()  # least recently used first

    def _expired(self, s: Session, now_s: float) -> bool:
        return not s.busy and s.state is not None and now_s - s.last_used_s > self.ttl_s

    def _sweep(self, now_s: float) -> None:
        for sid in [sid for sid, s in self._sessions.items() if self._expired(s, now_s)]:
            del self._sessions[sid]
            self._on_evict("ttl")

    def checkout(self, session_id: str) -> Session:
        """The session to step (a fresh placeholder if unknown), marked busy.

        Raises:
            StepError: 429 `session_busy` while another step of it runs; 503
                `too_many_sessions` when the table is full of busy sessions.
        """
        with self._lock:
            now = self._clock()
            self._sweep(now)
            s = self._sessions.get(session_id)
            if s is not None and s.busy:
                raise StepError(
                    429,
                    errors.SESSION_BUSY,
                    f"session {session_id!r} has a step in progress; send its steps one at a time",
                    retry_after_s=0.1,
                    session_id=session_id,
                )
            if s is None:
                if len(self._sessions) >= self.max_sessions:
                    self._evict_lru(session_id)
                s = Session(session_id, last_used_s=now)
                self._sessions[session_id] = s
            s.busy = True
            self._sessions.move_to_end(session_id)
            return s

    def replay(self, session_id: str, digest: bytes) -> tuple[Session, Future] | None:
        """(session, the answer's future) for a resend of the session's latest step, or None.

        The future is the worker's own while that step is still in flight (the resend waits
        for it), else a done one; either way `session.committed` then holds the answer.
        """
        with self._lock:
            s = self._sessions.get(session_id)
            if s is None:
                return None
            if s.busy:
                same = s.inflight is not None and s.inflight_digest == digest
                return (s, s.inflight) if same else None
            if s.committed is None or s.committed.digest != digest:
                return None
            done: Future = Future()
            done.set_result(s.committed.result)
            return s, done

    def _evict_lru(self, session_id: str) -> None:
        for sid, s in self._sessions.items():
            if not s.busy:
                del self._sessions[sid]
                self._on_evict("lru")
                return
        raise StepError(
            503,
            errors.TOO_MANY_SESSIONS,
            f"all {self.max_sessions} sessions have a step in progress",
            retry_after_s=1.0,
            session_id=session_id,
        )

    def release(self, session: Session) -> None:
        """End a step: the session is idle again (dropped if it never started)."""
        with self._lock:
            session.busy = False
            session.inflight, session.inflight_digest = None, b""
            session.last_used_s = self._clock()
            if session.state is None and self._sessions.get(session.session_id) is session:
                del self._sessions[session.session_id]

    def get(self, session_id: str) -> Session | None:
        """A started, unexpired session, or None."""
        with self._lock:
            self._sweep(self._clock())
            s = self._sessions.get(session_id)
            return s if s is not None and s.state is not None else None

    def info(self, session_id: str) -> pb.SessionInfo | None:
        """The wire form of a started session, or None."""
        with self._lock:
            now = self._clock()
            self._sweep(now)
            s = self._sessions.get(session_id)
            if s is None or s.state is None:
                return None
            return s.to_proto(now, self.ttl_s)

    def delete(self, session_id: str) -> bool:
        """Forget a session (a step in flight still finishes); False if it was unknown."""
        with self._lock:
            s = self._sessions.pop(session_id, None)
            return s is not None and s.state is not None

    def count(self) -> int:
        """Started, unexpired sessions."""
        with self._lock:
            self._sweep(self._clock())
            return sum(1 for s in self._sessions.values() if s.state is not None)
