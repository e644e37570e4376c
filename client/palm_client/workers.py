"""`WorkerPool`: jobs in spawned worker processes, for palm-collect, palm-eval, palm-libero and the training
arrays (stdlib only, so the torch-free harnesses can use it).

    with WorkerPool(2, initializer=_init_worker, initargs=(job,)) as pool:
        for result in pool.map(_run_episode, seeds, ordered=False):   # as each job finishes
            ...

A process pool from concurrent.futures, not multiprocessing.Pool: `Pool.terminate()` after a failed job
could hang for good, joining its task thread while that waited on the queue of workers that had exited
(seen in CI, palm-libero's test_workers_that_cannot_start_end_the_evaluation). Here an error in a job, in
a worker's initializer, or in the caller's loop (Ctrl-C included) cancels the jobs not started and ends the
running workers at once, then raises. A worker whose initializer raises keeps the error and fails each of
its jobs with it (a WorkerStartError naming it): an initializer error would otherwise break the pool with a
BrokenProcessPool that does not say why (and multiprocessing.Pool respawned such a worker forever).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import Any


class WorkerPool:
    """`workers` spawned processes, each set up once by `initializer(*initargs)`; a context manager."""

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None, initargs: tuple = ()):
        if workers < 1:
            raise ValueError(f"workers: expected at least 1, got {workers}")
        self._executor = ProcessPoolExecutor(
            workers, mp_context=mp.get_context("spawn"), initializer=_start_worker, initargs=(initializer, initargs)
        )

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.stop()
        self.close()

    def close(self) -> None:
        """Wait for the workers to finish their jobs (none, after `stop`) and end them."""
        self._executor.shutdown(wait=True)

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], ordered: bool = True) -> Iterator[Any]:
        """`fn(item)` for every item, all queued at once: the results in the items' order, or as they finish
        (`ordered=False`). An error raises here; leaving the loop early cancels the jobs not started."""
        futures: list[Future] = [self._executor.submit(_run_job, fn, item) for item in items]
        try:
            for future in futures if ordered else as_completed(futures):
                yield future.result()
        finally:
            for future in futures:
                future.cancel()

    def stop(self) -> None:
        """Cancel the queued jobs and end the running workers now (an error or Ctrl-C: an episode in flight is
        not worth waiting for)."""
        self._executor.shutdown(wait=False, cancel_futures=True)
        # the executor has no public way to end its workers before Python 3.14 (terminate_workers)
        for process in list((getattr(self._executor, "_processes", None) or {}).values()):
            if process.is_alive():
                process.terminate()


class WorkerStartError(RuntimeError):
    """A worker's initializer raised (the message names its error): the CLIs print it as one line."""


_START_ERROR: str | None = None  # in a worker: why its initializer failed


def _start_worker(initializer: Callable[..., None] | None, initargs: tuple) -> None:
    global _START_ERROR
    try:
        if initializer is not None:
            initializer(*initargs)
    except BaseException as e:  # noqa: BLE001 - raised from each of this worker's jobs
        _START_ERROR = f"{type(e).__name__}: {e}"[:2000]


def _run_job(fn: Callable[[Any], Any], item: Any) -> Any:
    if _START_ERROR is not None:
        raise WorkerStartError(f"a worker process could not start: {_START_ERROR}")
    return fn(item)
