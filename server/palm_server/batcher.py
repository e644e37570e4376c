"""`MicroBatcher`: the single model worker thread and its queue.

Every call into the policy runs on this one thread (the policy is not thread-safe). Act jobs are
batched: once one is queued the worker waits until `max_batch` are queued or `max_wait_ms` have
passed since the first, whichever is sooner, and hands the batch to `run_batch` (one
`step_batch`). It never waits for more jobs than `capacity()` says can exist (the server passes the
number of open episodes: each has at most one Act in flight), so a lone client pays no wait. Jobs whose deadline has passed are failed with DEADLINE_EXCEEDED before they cost
model time. Other work (opening an episode, warm-up) goes through `call` and runs alone, in order.

`after_answers(fn)` (from `run_batch`) keeps bookkeeping such as logs and metrics off the answers'
path: the worker runs it once nothing has been queued for `AFTER_ANSWERS_DELAY_S`, or before the
next batch. A thread holds the GIL until it blocks, so bookkeeping run right after an answer is
set would hold back the transport thread that sends it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable

from palm_client.contract import MAX_BATCH
from palm_client.errors import DeadlineExceeded, Internal, PolicyError, ResourceExhausted, Unavailable

log = logging.getLogger("palm_server")

AFTER_ANSWERS_DELAY_S = 0.002  # how long the worker leaves the GIL to the transports before its bookkeeping


@dataclass
class Job:
    """One queued Act: `payload` is the core's, the batcher reads only the timing fields."""

    payload: Any
    deadline: float | None = None  # time.monotonic() after which the job is dropped
    future: Future = field(default_factory=Future)
    enqueued: float = 0.0
    started: float = 0.0


@dataclass
class _Call:
    fn: Callable[[], Any]
    future: Future = field(default_factory=Future)


class MicroBatcher:
    def __init__(self, run_batch: Callable[[list[Job]], None], max_batch: int = MAX_BATCH, max_wait_ms: float = 2.0,
                 max_queue: int = 256, on_drop: Callable[[Job, PolicyError], None] | None = None,
                 capacity: Callable[[], int] | None = None):
        self.run_batch = run_batch
        self.max_batch = max_batch
        self.max_wait_s = max_wait_ms / 1000.0
        self.max_queue = max_queue
        self.on_drop = on_drop or (lambda job, err: None)
        self.capacity = capacity or (lambda: max_batch)
        self._queue: deque[Job | _Call] = deque()
        self._after_answers: list[Callable[[], None]] = []  # the worker's own: only it appends and runs them
        self._cv = threading.Condition()
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name="palm-model-worker", daemon=True)
        self._thread.start()

    def depth(self) -> int:
        with self._cv:
            return sum(isinstance(item, Job) for item in self._queue)

    def submit(self, job: Job) -> Future:
        with self._cv:
            if self._closing:
                raise Unavailable("server: shutting down, not accepting new requests")
            if self.depth() >= self.max_queue:
                raise ResourceExhausted(f"queue: {self.max_queue} requests are already waiting for the model "
                                        "(--max-queue); retry later")
            job.enqueued = time.monotonic()
            self._queue.append(job)
            self._cv.notify()
        return job.future

    def call(self, fn: Callable[[], Any]) -> Future:
        """Run `fn` on the model worker, after everything queued before it."""
        item = _Call(fn)
        with self._cv:
            if self._closing:
                raise Unavailable("server: shutting down, not accepting new requests")
            self._queue.append(item)
            self._cv.notify()
        return item.future

    def after_answers(self, fn: Callable[[], None]) -> None:
        """On the worker (from `run_batch`): run `fn` once the answers have had time to go out."""
        self._after_answers.append(fn)

    def _run_after_answers(self) -> None:
        if not self._after_answers:
            return
        with self._cv:
            if not self._queue and not self._closing:
                self._cv.wait(AFTER_ANSWERS_DELAY_S)  # a new job ends the wait: its batch goes after these
        fns, self._after_answers = self._after_answers, []
        for fn in fns:
            try:
                fn()
            except Exception:  # noqa: BLE001 - bookkeeping must not stop the worker
                log.exception("bookkeeping after a batch failed")

    def close(self, timeout: float | None = None) -> None:
        """Finish everything queued, then stop the worker."""
        with self._cv:
            self._closing = True
            self._cv.notify()
        self._thread.join(timeout)

    # ------------------------------------------------------------ the worker
    def _next(self) -> list[Job] | _Call | None:
        with self._cv:
            while not self._queue:
                if self._closing:
                    return None
                self._cv.wait()
            head = self._queue[0]
            if isinstance(head, _Call):
                return self._queue.popleft()
            until = head.enqueued + self.max_wait_s
            target = max(1, min(self.max_batch, self.capacity()))
            while True:  # wait for a fuller batch, but no longer than max_wait after the first job
                ready = 0
                for item in self._queue:
                    if not isinstance(item, Job):
                        break
                    ready += 1
                left = until - time.monotonic()
                if ready >= target or left <= 0 or ready < len(self._queue) or self._closing:
                    break
                self._cv.wait(left)
            batch = []
            while self._queue and isinstance(self._queue[0], Job) and len(batch) < self.max_batch:
                batch.append(self._queue.popleft())
            return batch

    def _loop(self) -> None:
        while True:
            item = self._next()
            if item is None:
                return
            if isinstance(item, _Call):
                try:
                    item.future.set_result(item.fn())
                except BaseException as exc:  # noqa: BLE001 - handed to the caller
                    item.future.set_exception(exc)
                continue
            now = time.monotonic()
            live = []
            for job in item:
                if job.deadline is not None and now > job.deadline:
                    late = (now - job.deadline) * 1000
                    err = DeadlineExceeded(f"deadline_ms: the deadline passed {late:.1f} ms before the model "
                                           "could start this request")
                    self.on_drop(job, err)
                    job.future.set_exception(err)
                else:
                    job.started = now
                    live.append(job)
            if not live:
                continue
            try:
                self.run_batch(live)
            except BaseException as exc:  # noqa: BLE001 - every waiting client gets an answer
                log.exception("model step failed for a batch of %d", len(live))
                err = exc if isinstance(exc, PolicyError) else Internal(f"model step failed: {exc!r}")
                for job in live:
                    if not job.future.done():
                        self.on_drop(job, err)
                        job.future.set_exception(err)
            self._run_after_answers()
