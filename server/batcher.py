"""The model worker: one thread that runs every step, batching sessions that arrive together.

Transports never call the model themselves: they `submit` a `StepJob` and wait on its
future, so the event loop (HTTP) and Zenoh callbacks never block on torch. The worker takes
the first waiting job and every job already waiting. It then waits for more only while a
session of its latest batch has not sent its next step yet (a robot in a closed loop asks
again as soon as it has its answer, so a fleet comes back together, spread over a few ms),
each wait at most `batch_window_ms` after the latest arrival; with nothing expected, as
with a single robot, it runs at once instead of paying the window on every step. A session
is expected only if its latest "return gap" (its answer to its next arrival) was short: at
most the window, or half the latest pipeline call, whichever is longer. A fleet in a closed
loop comes back within a fraction of a step and is waited for; robots that take turns, or
think between steps, come back a step or more later and are not. It takes
at most `max_batch` jobs, groups them by model generation and sampling settings, and runs
ONE `pipeline.step` per group. A job's `commit` (its session's bookkeeping) runs on the
worker right after its step, before the waiter wakes. The queue is bounded: a full queue
refuses at once with 503 and Retry-After instead of letting requests time out.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np
import torch

from mapdream import pipeline
from mapdream.model.decoding import SamplingConfig
from mapdream.pipeline import SessionState, StepResult
from mapdream_server import errors
from mapdream_server.errors import StepError
from mapdream_server.registry import LoadedModel, StepFn

log = logging.getLogger(__name__)
OVERLOAD_RETRY_AFTER_S = 1.0
_STOP = object()
_GAPS_KEPT = 4096  # sessions whose return gap is remembered (least recently served go)


@dataclass
class StepJob:
    """One session's step waiting for the model."""

    loaded: LoadedModel
    state: SessionState
    frames: list[np.ndarray]  # uint8 RGB (H, W, 3), oldest first
    sampling: SamplingConfig
    seed: int  # 0: unseeded; a seeded job runs alone so its tokens do not depend on others
    return_bev: bool
    commit: Callable[[StepResult], None]  # session bookkeeping after a successful step
    future: Future = field(default_factory=Future)
    enqueued_s: float = field(default_factory=time.perf_counter)
    queue_ms: float = 0.0  # set by the worker: submit -> its batch started
    session_id: str = ""  # lets the worker expect this session's next step ('': never)
    poses: list | None = None  # the frames' odometry (x, z, heading); None: dead reckoning

    def group_key(self) -> tuple:
        """Jobs with equal keys can share one pipeline call."""
        alone = id(self) if self.seed else None
        return (self.loaded.generation, self.sampling, alone)


class Batcher:
    """The single model worker thread and its bounded queue.

    Args:
        step_fn: the pipeline step (tests wrap it to count or hold calls).
        batch_window_ms: how long to wait for more jobs after the first one.
        max_batch: jobs per pipeline call at most.
        queue_limit: waiting jobs at most; more are refused with 503.
        on_batch: called with each pipeline call's batch size (metrics).
    """

    def __init__(
        self,
        step_fn: StepFn = pipeline.step,
        batch_window_ms: float = 5.0,
        max_batch: int = 16,
        queue_limit: int = 64,
        on_batch: Callable[[int], None] | None = None,
    ) -> None:
        self._step_fn = step_fn
        self._window_s = batch_window_ms / 1e3
        self._max_batch = max_batch
        self._queue: queue.Queue = queue.Queue(maxsize=queue_limit)
        self._on_batch = on_batch or (lambda size: None)
        self._thread: threading.Thread | None = None
        self._last_served: set[str] = set()  # the sessions of the latest pipeline calls
        # per session: when its latest answer was set, and its latest return gap (s)
        self._answered_s: OrderedDict[str, float] = OrderedDict()
        self._gap_s: dict[str, float] = {}
        self._call_s = 0.0  # how long the latest pipeline call took

    def start(self) -> None:
        """Start the worker thread (idempotent)."""
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._run, name="mapdream-model", daemon=True)
            self._thread.start()

    def running(self) -> bool:
        """Whether the worker thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    def close(self, timeout_s: float = 10.0) -> None:
        """Finish the jobs already taken, refuse the rest, stop the worker."""
        if self._thread is None:
            return
        self._queue.put(_STOP)
        self._thread.join(timeout_s)
        self._thread = None
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            if job is not _STOP:
                job.future.set_exception(
                    StepError(503, errors.NOT_READY, "the server is shutting down", 1.0)
                )

    def depth(self) -> int:
        """Jobs waiting for the model."""
        return self._queue.qsize()

    def submit(self, job: StepJob) -> Future:
        """Queue a job; its future gets the `StepResult` or a `StepError`.

        Raises:
            StepError: 503 `overloaded` (with Retry-After) when the queue is full, 503
                `not_ready` when the worker is not running.
        """
        if not self.running():
            raise StepError(503, errors.NOT_READY, "the model worker is not running", 1.0)
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            raise StepError(
                503,
                errors.OVERLOADED,
                f"{self._queue.maxsize} steps are already waiting for the model",
                retry_after_s=OVERLOAD_RETRY_AFTER_S,
            ) from None
        return job.future

    def _run(self) -> None:
        while True:
            first = self._queue.get()
            if first is _STOP:
                return
            batch, stop = self._gather(first)
            self._last_served = set()
            groups: dict[tuple, list[StepJob]] = {}
            for job in batch:
                groups.setdefault(job.group_key(), []).append(job)
            for jobs in groups.values():
                self._run_group(jobs)
            if stop:
                return

    def _gather(self, first: StepJob) -> tuple[list[StepJob], bool]:
        """`first`, the jobs already waiting, and the next steps of the sessions just served.

        The sessions of the latest batch are expected back (a robot asks again as soon as it
        has its answer); while one is missing, the worker waits for the next arrival, up to
        the window after the latest one. Returns (the batch, whether a stop was met).
        """
        now = time.perf_counter()
        self._note_arrival(first)
        short_gap_s = max(self._window_s, self._call_s / 2)
        expected = {
            s
            for s in self._last_served - {first.session_id}
            if self._gap_s.get(s, 0.0) <= short_gap_s  # a first return is expected
        }
        batch, last_arrival_s = [first], now
        while len(batch) < self._max_batch:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                remaining = last_arrival_s + self._window_s - time.perf_counter()
                if not expected or remaining <= 0:
                    break
                try:
                    job = self._queue.get(timeout=remaining)
                except queue.Empty:
                    break
                last_arrival_s = time.perf_counter()
            if job is _STOP:
                return batch, True
            self._note_arrival(job)
            expected.discard(job.session_id)
            batch.append(job)
        log.debug(
            "batch of %d gathered in %.2f ms; %d expected session(s) missing",
            len(batch),
            (time.perf_counter() - now) * 1e3,
            len(expected),
        )
        return batch, False

    def _note_arrival(self, job: StepJob) -> None:
        """Record the job's session's return gap (its answer -> this step's arrival)."""
        answered = self._answered_s.get(job.session_id)
        if answered is not None:
            self._gap_s[job.session_id] = job.enqueued_s - answered

    def _note_answered(self, jobs: list[StepJob]) -> None:
        now = time.perf_counter()
        for job in jobs:
            if job.session_id:
                self._answered_s[job.session_id] = now
                self._answered_s.move_to_end(job.session_id)
        while len(self._answered_s) > _GAPS_KEPT:
            session_id, _ = self._answered_s.popitem(last=False)
            self._gap_s.pop(session_id, None)

    def _run_group(self, jobs: list[StepJob]) -> None:
        start = time.perf_counter()
        for job in jobs:
            job.queue_ms = (start - job.enqueued_s) * 1e3
        first = jobs[0]
        model = first.loaded.model
        try:  # everything that may fail sits here: a job's future must always be set
            generator = None
            if first.seed:
                device = next(model.parameters()).device
                generator = torch.Generator(device=device).manual_seed(first.seed)
            results = self._step_fn(
                model,
                [j.state for j in jobs],
                [j.frames for j in jobs],
                sampling=first.sampling,
                generator=generator,
                return_bev=any(j.return_bev for j in jobs),
                new_poses=[j.poses for j in jobs],
            )
        except Exception:  # a model failure must not kill the worker; the waiters get a 500
            log.exception("pipeline step of %d session(s) failed", len(jobs))
            for job in jobs:
                job.future.set_exception(errors.internal("the model failed on this step (logged)"))
            return
        self._call_s = time.perf_counter() - start
        self._on_batch(len(jobs))
        self._last_served.update(j.session_id for j in jobs if j.session_id)
        self._note_answered(jobs)
        for job, result in zip(jobs, results, strict=True):
            try:
                job.commit(result)
            except Exception:
                log.exception("committing a step failed")
                job.future.set_exception(errors.internal("the session update failed (logged)"))
                continue
            job.future.set_result(result)
