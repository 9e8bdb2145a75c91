"""The Zenoh transport: the same `StepService.step` over the key expressions of zenoh_keys.py.

Zenoh runs Python callbacks on its own runtime threads, and a callback that waits stalls
every other message of the session. So a callback never waits: a step query is decoded,
checked and submitted to the model worker right in the callback (`StepService.submit`,
CPU work of about 0.3 ms that saves a thread hop on every step; a refusal is answered at
once), and the query is answered by the thread that finishes its step: the model worker,
in the step's done-callback (`StepService.finish` of a done step: building the answer and
replying, about 0.3 ms). No thread waits for the model, so no thread has to be woken
between the model and the reply (each wake-up after a model-length pause costs 0.1-0.2 ms
here, and on a 2-core machine it competes with torch's threads for a core). Answers that
cost more (a BEV to PNG-encode, step listeners to tell) go to a pool thread of
`zenoh_workers` instead, so that the model worker is not held up; a step the model has not
finished within `request_timeout_s` is answered 503 `timeout` by one deadline thread
(`_StepQueries`). Info and frames messages go to the pool whole, checkpoint announcements
to one admin thread.

Order: the frames a robot publishes are served one at a time in arrival order through one
FIFO lane per robot (drained by at most one pool task at a time), so frames published back
to back are never refused `session_busy`; lanes of different robots run in parallel and
their steps batch together in the model worker. Step queries are request/response and go to
the pool directly (a second query of a busy session gets 429, as over HTTP).

QoS: the actions, BEV and admin-result publishers are RELIABLE with CongestionControl.BLOCK:
on a slow link the publishing worker waits (never a Zenoh thread) and nothing is dropped.
Endpoints are explicit (`zenoh_listen`, `zenoh_connect`), mode peer, multicast scouting off
unless `zenoh_multicast_scouting`.
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import zenoh
from google.protobuf.message import DecodeError

from mapdream_client import mapdream_pb2 as pb
from mapdream_server import errors
from mapdream_server import zenoh_keys as keys
from mapdream_server.errors import StepError
from mapdream_server.service import PendingStep, StepService
from mapdream_server.settings import ServerSettings

log = logging.getLogger(__name__)
_QOS = {
    "congestion_control": zenoh.CongestionControl.BLOCK,
    "reliability": zenoh.Reliability.RELIABLE,
}
_PROTOBUF = zenoh.Encoding(keys.PROTOBUF_ENCODING)  # parsed once, not on every reply


def zenoh_config(settings: ServerSettings) -> zenoh.Config:
    """The session's config: the optional file, then peer mode, endpoints and scouting."""
    if settings.zenoh_config_file is not None:
        config = zenoh.Config.from_file(settings.zenoh_config_file)
    else:
        config = zenoh.Config()
    config.insert_json5("mode", json.dumps("peer"))
    config.insert_json5("listen/endpoints", json.dumps(list(settings.zenoh_listen)))
    config.insert_json5("connect/endpoints", json.dumps(list(settings.zenoh_connect)))
    config.insert_json5("scouting/multicast/enabled", json.dumps(settings.zenoh_multicast_scouting))
    return config


class ZenohOpenError(RuntimeError):
    """The Zenoh session cannot open; `taken` is the listen endpoint already in use, if any."""

    def __init__(self, message: str, taken: str | None = None) -> None:
        super().__init__(message)
        self.taken = taken


def open_session(settings: ServerSettings) -> zenoh.Session:
    """A Zenoh session on the settings' endpoints (`ZenohBridge.start` declares on it).

    Raises:
        ZenohOpenError: the config file or an endpoint is refused; `taken` names the listen
            endpoint already in use when that is why.
    """
    try:
        return zenoh.open(zenoh_config(settings))
    except zenoh.ZError as err:
        text = str(err)
        taken = None
        if "address already in use" in text.lower():
            named = [e for e in settings.zenoh_listen if e.split("#", 1)[0] in text]
            taken = named[0] if named else ", ".join(settings.zenoh_listen)
        raise ZenohOpenError(
            f"cannot open the Zenoh session (listen {settings.zenoh_listen}, connect "
            f"{settings.zenoh_connect}): {text}",
            taken,
        ) from err


class _Lanes:
    """One FIFO of pending work per lane (robot); at most one task drains a lane at a time.

    The item being served stays at the head of its deque, so "the lane exists" means "a
    drain task is scheduled or running"; the last item served removes the lane.
    """

    def __init__(
        self,
        submit: Callable[..., bool],
        serve: Callable[[str, bytes], None],
        max_pending: int,
    ) -> None:
        self._submit = submit
        self._serve = serve
        self._max_pending = max_pending
        self._lock = threading.Lock()
        self._queues: dict[str, deque[bytes]] = {}

    def push(self, lane: str, item: bytes) -> bool:
        """Queue `item` on `lane` (never blocks); False when the lane is full."""
        with self._lock:
            queue = self._queues.get(lane)
            if queue is not None:
                if len(queue) >= self._max_pending:
                    return False
                queue.append(item)
                return True
            self._queues[lane] = deque([item])
        if not self._submit(self._drain, lane):
            self._drop(lane)
        return True

    def _drain(self, lane: str) -> None:
        with self._lock:
            item = self._queues[lane][0]
        try:
            self._serve(lane, item)
        finally:
            with self._lock:
                queue = self._queues[lane]
                queue.popleft()
                more = bool(queue)
                if not more:
                    del self._queues[lane]
            # back of the pool's queue: a busy robot does not starve the others
            if more and not self._submit(self._drain, lane):
                self._drop(lane)

    def _drop(self, lane: str) -> None:
        with self._lock:
            dropped = self._queues.pop(lane, ())
        log.warning("zenoh: closing; %d frames messages of %r not served", len(dropped), lane)


@dataclass(eq=False)
class _WaitingQuery:
    """A step query whose step is with the model worker."""

    query: zenoh.Query
    key: str
    robot: str
    pending: PendingStep
    t0: float  # perf_counter: the query arrived (the request-latency metric)
    deadline_s: float  # monotonic: answered 503 `timeout` from then on


class _StepQueries:
    """Step queries waiting for the model; each is answered once, by `answer`.

    On time, `answer` runs on the thread that finishes the step (its future's done-callback:
    the model worker), so no thread sits waiting on the future and none is woken between
    the model and the reply. A query whose step is not done by its deadline is answered by
    one deadline thread instead (the step's `finish` then answers 503 `timeout`). That
    thread sleeps until the oldest waiting deadline and is never woken for a new query:
    every deadline is its query's arrival plus the same timeout, so none is earlier than the
    thread's next wake-up.

    Args:
        answer: sends the answer of a query; called exactly once per query, never raises.
        timeout_s: how long a query waits for its step (`request_timeout_s`).
    """

    def __init__(self, answer: Callable[[_WaitingQuery], None], timeout_s: float) -> None:
        self._answer = answer
        self.timeout_s = timeout_s
        self._cond = threading.Condition()
        self._waiting: dict[int, _WaitingQuery] = {}
        self._deadlines: deque[tuple[float, int]] = deque()  # in arrival order, so sorted
        self._ids = itertools.count()
        self._thread: threading.Thread | None = None
        self._stopped = False

    def start(self) -> None:
        """Start the deadline thread."""
        self._thread = threading.Thread(
            target=self._expire, name="mapdream-zenoh-deadlines", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop the deadline thread (queries still waiting are answered by their step only)."""
        with self._cond:
            self._stopped = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def add(self, query: zenoh.Query, key: str, robot: str, pending: PendingStep, t0: float):
        """Answer `query` when `pending` is done (at once, from here, if it already is)."""
        token = next(self._ids)
        with self._cond:  # deadlines taken under the lock stay in order
            waiting = _WaitingQuery(
                query, key, robot, pending, t0, time.monotonic() + self.timeout_s
            )
            self._waiting[token] = waiting
            self._deadlines.append((waiting.deadline_s, token))
        pending.future.add_done_callback(lambda _future: self._claim(token))

    def _claim(self, token: int) -> None:
        with self._cond:
            waiting = self._waiting.pop(token, None)
        if waiting is not None:  # None: the deadline thread answered it already
            self._answer(waiting)

    def _expire(self) -> None:
        with self._cond:
            while not self._stopped:
                while self._deadlines and self._deadlines[0][1] not in self._waiting:
                    self._deadlines.popleft()  # answered on time
                if not self._deadlines:
                    self._cond.wait(self.timeout_s)
                    continue
                deadline_s, token = self._deadlines[0]
                left_s = deadline_s - time.monotonic()
                if left_s > 0:
                    self._cond.wait(left_s)
                    continue
                self._deadlines.popleft()
                waiting = self._waiting.pop(token)
                self._cond.release()
                try:
                    self._answer(waiting)
                finally:
                    self._cond.acquire()


class ZenohBridge:
    """Serves one `StepService` over Zenoh (keys in zenoh_keys.py, docs/server.md "Zenoh").

    Args:
        service: the step service (its settings give the endpoints and limits).
        settings: overrides `service.settings` (tests pass other endpoints).
    """

    def __init__(self, service: StepService, settings: ServerSettings | None = None) -> None:
        self.service = service
        self.settings = settings or service.settings
        self.session: zenoh.Session | None = None
        self._pool = ThreadPoolExecutor(self.settings.zenoh_workers, "mapdream-zenoh")
        self._admin_pool = ThreadPoolExecutor(1, "mapdream-zenoh-admin")
        self._lanes = _Lanes(
            self._submit, self._serve_frames, self.settings.zenoh_max_pending_per_session
        )
        self._queries = _StepQueries(self._answer_query, self.settings.request_timeout_s)
        self._entities: list[zenoh.Queryable | zenoh.Subscriber | zenoh.LivelinessToken] = []
        self._publishers: OrderedDict[str, tuple[zenoh.Publisher, zenoh.Publisher]] = OrderedDict()
        self._publishers_lock = threading.Lock()
        self._result_publisher: zenoh.Publisher | None = None
        self._closing = False
        self._active = 0
        self._idle = threading.Condition()

    # --- life --------------------------------------------------------------------------------

    def start(self, session: zenoh.Session | None = None) -> None:
        """Open the session, declare the queryables, subscribers and the liveliness token.

        Args:
            session: one already opened by `open_session` (the CLI opens it before uvicorn
                starts, to report a taken port in one line); the bridge closes it.

        Raises:
            ZenohOpenError: the session cannot open (e.g. a listen endpoint is taken).
        """
        s = self.settings
        session = session if session is not None else open_session(s)
        self.session = session
        self._queries.start()
        self._result_publisher = session.declare_publisher(
            keys.ADMIN_CHECKPOINT_RESULT, encoding=keys.PROTOBUF_ENCODING, **_QOS
        )
        step = session.declare_queryable(keys.STEP_ALL, self._on_step_query)
        info = session.declare_queryable(keys.INFO, self._on_info_query)
        frames = session.declare_subscriber(keys.FRAMES_ALL, self._on_frames)
        admin = session.declare_subscriber(keys.ADMIN_CHECKPOINT, self._on_announcement)
        token = session.liveliness().declare_token(keys.server_token_key(s.server_id))
        self._entities = [token, step, frames, info, admin]  # the undeclaring order
        log.info(
            "zenoh: peer %s listening on %s, connecting to %s, multicast scouting %s, token %s",
            session.zid(),
            s.zenoh_listen,
            s.zenoh_connect,
            "on" if s.zenoh_multicast_scouting else "off",
            keys.server_token_key(s.server_id),
        )

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop taking work, let running steps finish (up to `timeout_s`), close the session.

        Safe to call twice, and after a failed `start`.
        """
        self._closing = True
        for entity in self._entities:
            entity.undeclare()  # the token goes first; no new queries or frames from here on
        self._entities = []
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._admin_pool.shutdown(wait=False, cancel_futures=True)
        with self._idle:
            if not self._idle.wait_for(lambda: self._active == 0, timeout_s):
                log.warning("zenoh: %d tasks still running at close", self._active)
        self._queries.stop()
        with self._publishers_lock:
            for actions, bev in self._publishers.values():
                actions.undeclare()
                bev.undeclare()
            self._publishers.clear()
        if self.session is not None:
            self.session.close()  # also undeclares the admin-result publisher
            self.session = None

    def __enter__(self) -> ZenohBridge:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _submit(
        self, fn: Callable[..., None], *args: object, pool: ThreadPoolExecutor | None = None
    ) -> bool:
        """Run `fn(*args)` on a pool thread; False when closing (the work is dropped)."""
        if not self._begin():
            return False
        try:
            future = (pool or self._pool).submit(self._guarded, fn, *args)
        except RuntimeError:  # the pool shut down between the check and the submit
            self._done(None)
            return False
        future.add_done_callback(self._done)
        return True

    def _begin(self) -> bool:
        """Count one more task that `close` waits for; False when closing."""
        if self._closing:
            return False
        with self._idle:
            self._active += 1
        return True

    def _done(self, _future: Future | None) -> None:
        with self._idle:
            self._active -= 1
            self._idle.notify_all()

    @staticmethod
    def _guarded(fn: Callable[..., None], *args: object) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("zenoh: %s failed", getattr(fn, "__name__", fn))

    # --- callbacks (Zenoh threads: copy and hand over, never wait) ----------------------------

    def _on_step_query(self, query: zenoh.Query) -> None:
        t0 = time.perf_counter()
        key = str(query.key_expr)
        if any(c in key for c in "*$"):
            error = StepError(
                422,
                errors.INVALID_REQUEST,
                f"query key {key!r} has wildcards; ask mapdream/<robot_id>/step",
            )
            with query:
                query.reply_err(pb.StepReply(error=error.to_proto()).SerializeToString())
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        robot = keys.robot_chunk(key)
        try:
            pending = self.service.submit(self._decode(robot, payload))
        except Exception as err:  # refused before the model: answer now, from this thread
            self._reply(query, key, self._error_reply(err, robot, t0))
            return
        if not self._begin():
            self._submit_failed(pending)
            return
        self._queries.add(query, key, robot, pending, t0)  # answered by _answer_query

    def _on_info_query(self, query: zenoh.Query) -> None:
        self._submit(self._serve_info, query)

    def _on_frames(self, sample: zenoh.Sample) -> None:
        robot = keys.robot_chunk(str(sample.key_expr))
        if not self._lanes.push(robot, sample.payload.to_bytes()):
            busy = StepError(
                429,
                errors.SESSION_BUSY,
                f"{self.settings.zenoh_max_pending_per_session} frames messages of robot "
                f"{robot!r} already wait; publish the next step after an answer",
                retry_after_s=0.5,
            )
            self._submit(self._publish_reply, robot, pb.StepReply(error=busy.to_proto()))

    def _on_announcement(self, sample: zenoh.Sample) -> None:
        self._submit(self._serve_announcement, sample.payload.to_bytes(), pool=self._admin_pool)

    # --- work (pool threads) -------------------------------------------------------------------

    def _answer_query(self, waiting: _WaitingQuery) -> None:
        """Answer a step query: its step is done (model worker) or its time is up (deadline
        thread). A done step whose answer costs more (a BEV PNG, step listeners) goes to a
        pool thread, so that the model worker can start its next batch."""
        try:
            if not (self._costly(waiting) and self._submit(self._finish_query, waiting)):
                self._guarded(self._finish_query, waiting)
        finally:
            self._done(None)

    def _costly(self, waiting: _WaitingQuery) -> bool:
        """Whether the answer of a done step encodes a BEV or tells step listeners."""
        future = waiting.pending.future
        if not future.done() or future.cancelled() or future.exception() is not None:
            return False
        return waiting.pending.request.options.return_bev or bool(self.service.step_listeners)

    def _finish_query(self, waiting: _WaitingQuery) -> None:
        """Reply to a step query whose step is done (its answer) or late (503 `timeout`)."""
        w = waiting
        try:
            response = self.service.finish(w.pending, timeout_s=0.0)  # done, or it is late
        except Exception as err:
            self._reply(w.query, w.key, self._error_reply(err, w.robot, w.t0))
            return
        reply = pb.StepReply(response=response)
        self._reply(w.query, w.key, reply)
        self._counted(reply, "zenoh/step", w.t0)  # after the reply: off the robot's wait

    def _submit_failed(self, pending: PendingStep) -> None:
        """Closing: nobody will finish this step; let the session go once the worker is done."""
        pending.future.add_done_callback(lambda _: self.service.sessions.release(pending.session))

    @staticmethod
    def _reply(query: zenoh.Query, key: str, reply: pb.StepReply) -> None:
        with query:  # leaving it sends the query's final message
            query.reply(key, reply.SerializeToString(), encoding=_PROTOBUF)

    def _serve_info(self, query: zenoh.Query) -> None:
        with query:
            info = self.service.info()
            query.reply(keys.INFO, info.SerializeToString(), encoding=keys.PROTOBUF_ENCODING)

    def _serve_frames(self, robot: str, payload: bytes) -> None:
        self._publish_reply(robot, self._step(robot, payload, "zenoh/frames"))

    def _publish_reply(self, robot: str, reply: pb.StepReply) -> None:
        actions, bev = self._publishers_of(robot)
        actions.put(reply.SerializeToString(), encoding=keys.PROTOBUF_ENCODING)
        if reply.WhichOneof("result") == "response" and reply.response.bev_png:
            bev.put(reply.response.bev_png, encoding=keys.PNG_ENCODING)

    def _serve_announcement(self, payload: bytes) -> None:
        try:
            announcement = pb.CheckpointAnnouncement.FromString(payload)
        except DecodeError:
            log.warning("zenoh: ignored a payload on %s: not a CheckpointAnnouncement",
                        keys.ADMIN_CHECKPOINT)  # fmt: skip
            return
        try:
            self.service.authorize(announcement.token or None)
        except StepError as err:
            log.warning("zenoh: ignored a checkpoint announcement: %s", err.message)
            return
        result = pb.CheckpointResult(server_id=self.settings.server_id)
        try:
            result.info.CopyFrom(self.service.announce(announcement))
        except StepError as err:
            result.error.CopyFrom(err.to_proto())
        except Exception:
            log.exception("zenoh: checkpoint announcement failed")
            result.error.CopyFrom(errors.internal().to_proto())
        assert self._result_publisher is not None  # declared in start()
        self._result_publisher.put(result.SerializeToString(), encoding=keys.PROTOBUF_ENCODING)

    def _step(self, robot: str, payload: bytes, route: str) -> pb.StepReply:
        """Decode, step and encode; every failure becomes the reply's `error`."""
        t0 = time.perf_counter()
        try:
            response = self.service.step(self._decode(robot, payload))
        except Exception as err:
            return self._error_reply(err, robot, t0, route)
        return self._counted(pb.StepReply(response=response), route, t0)

    def _error_reply(
        self, err: Exception, robot: str, t0: float, route: str = "zenoh/step"
    ) -> pb.StepReply:
        if not isinstance(err, StepError):
            log.error("zenoh: unhandled error serving %s of robot %r", route, robot, exc_info=err)
            err = errors.internal()
        return self._counted(pb.StepReply(error=err.to_proto()), route, t0)

    def _counted(self, reply: pb.StepReply, route: str, t0: float) -> pb.StepReply:
        status = reply.error.status if reply.WhichOneof("result") == "error" else 200
        metrics = self.service.metrics
        metrics.requests.labels(route=route, status=str(status)).inc()
        metrics.request_latency.labels(route=route).observe(time.perf_counter() - t0)
        return reply

    def _decode(self, robot: str, payload: bytes) -> pb.StepRequest:
        """The `StepRequest` of a payload, its robot id checked against the key's."""
        limit = self.settings.max_body_bytes
        if not payload:
            raise StepError(
                400, errors.MALFORMED_BODY, "empty payload: expected a mapdream.v1.StepRequest"
            )
        if len(payload) > limit:
            raise StepError(
                413, errors.BODY_TOO_LARGE, f"the payload is {len(payload)} bytes; at most {limit}"
            )
        if not keys.valid_robot_id(robot):
            raise StepError(
                422,
                errors.INVALID_REQUEST,
                f"robot {robot[:40]!r} in the key: expected {keys.ROBOT_ID_RULE}",
            )
        try:
            request = pb.StepRequest.FromString(payload)
        except DecodeError as err:
            raise StepError(
                400, errors.MALFORMED_BODY, f"the payload is not a mapdream.v1.StepRequest: {err}"
            ) from None
        if not request.robot_id:
            request.robot_id = robot
        elif request.robot_id != robot:
            raise StepError(
                422,
                errors.INVALID_REQUEST,
                f"robot_id {request.robot_id[:40]!r} differs from the key's robot {robot!r}",
                session_id=request.session_id,
            )
        return request

    def _publishers_of(self, robot: str) -> tuple[zenoh.Publisher, zenoh.Publisher]:
        """The (actions, BEV) publishers of a robot, declared once (LRU, max_sessions kept)."""
        assert self.session is not None  # started
        with self._publishers_lock:
            pair = self._publishers.get(robot)
            if pair is not None:
                self._publishers.move_to_end(robot)
                return pair
            pair = (
                self.session.declare_publisher(
                    keys.actions_key(robot), encoding=keys.PROTOBUF_ENCODING, **_QOS
                ),
                self.session.declare_publisher(
                    keys.bev_key(robot), encoding=keys.PNG_ENCODING, **_QOS
                ),
            )
            self._publishers[robot] = pair
            while len(self._publishers) > self.settings.max_sessions:
                _, (actions, bev) = self._publishers.popitem(last=False)
                actions.undeclare()
                bev.undeclare()
            return pair
