"""The core's parts on their own: SubtaskTracker rule, EpisodeStore TTL/LRU/cap, MicroBatcher."""

import threading
import time

import numpy as np
import pytest

from palm_client.errors import DeadlineExceeded, FailedPrecondition, InvalidArgument, NotFound, ResourceExhausted
from palm_server.batcher import Job, MicroBatcher
from palm_server.episodes import Episode, EpisodeStore, SubtaskTracker


def _p(x):
    return np.array([x, 0.0, 0.0], np.float32)


def test_tracker_threshold_and_instruction_switch():
    t = SubtaskTracker(count=2, threshold=0.9, instructions=["pick", "place"])
    assert t.instruction("task") == "pick"
    assert t.update(_p(0.5)).subtask_done is False
    assert t.update(_p(0.89)).subtask_done is False
    u = t.update(_p(0.9))
    assert (u.subtask_done, u.episode_done, u.new_instruction, t.index) == (True, False, "place", 1)
    u = t.update(_p(0.95))
    assert (u.subtask_done, u.episode_done, u.new_instruction, t.index, t.done) == (True, True, None, 2, True)
    assert t.instruction("task") == ""
    u = t.update(_p(1.0))
    assert (u.subtask_done, u.episode_done) == (False, True)  # done stays done, nothing completes twice


def test_tracker_minimum_dwell_and_single_instruction():
    t = SubtaskTracker(count=3, threshold=0.5, min_steps=3)
    done = [t.update(_p(1.0)).subtask_done for _ in range(7)]
    assert done == [False, False, True, False, False, True, False]
    assert t.instruction("the task") == "the task" and t.index == 2


def test_tracker_needs_consecutive_confident_acts():
    t = SubtaskTracker(count=2, threshold=0.9, confirm_acts=2)
    # one confident Act between unsure ones never switches; two in a row do
    done = [t.update(_p(x)).subtask_done for x in (0.95, 0.3, 0.95, 0.5, 0.92, 0.97, 0.99)]
    assert done == [False, False, False, False, False, True, False]
    assert t.index == 1


def test_tracker_confirms_the_last_subtask_on_its_own_count():
    # the last subtask ends the episode: it needs done_confirm_acts confident Acts, the others confirm_acts
    t = SubtaskTracker(count=2, threshold=0.9, confirm_acts=1, done_confirm_acts=3)
    updates = [t.update(_p(x)) for x in (0.95, 0.95, 0.95, 0.2, 0.95, 0.95, 0.95)]
    assert [u.subtask_done for u in updates] == [True, False, False, False, False, False, True]
    assert [u.episode_done for u in updates] == [False] * 6 + [True]
    # 0 (and an episode of one subtask) takes confirm_acts: the rule before the field existed
    t = SubtaskTracker(count=1, threshold=0.9, confirm_acts=2)
    assert [t.update(_p(0.95)).episode_done for _ in range(2)] == [False, True]
    t = SubtaskTracker(count=1, threshold=0.9, confirm_acts=1, done_confirm_acts=2)
    assert [t.update(_p(0.95)).episode_done for _ in range(2)] == [False, True]


def test_tracker_nan_progress_never_completes():
    t = SubtaskTracker(count=1, threshold=0.9)
    assert [t.update(_p(float("nan"))).subtask_done for _ in range(5)] == [False] * 5
    assert not t.done


def test_tracker_uses_progress_at_the_current_step():
    t = SubtaskTracker(count=1, threshold=0.9)
    assert t.update(np.array([0.1, 0.95, 1.0], np.float32)).subtask_done is False


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def _open(store, episode_id=None):
    eid = store.reserve(episode_id)
    store.add(Episode(eid, None, SubtaskTracker(1), "x", 0, last_used=store.clock()))
    return eid


def test_store_ttl_expiry():
    clock = Clock()
    store = EpisodeStore(max_episodes=4, ttl_s=10, clock=clock)
    a = _open(store)
    clock.now = 9
    store.get(a)  # used: the TTL restarts
    clock.now = 18
    assert store.get(a).episode_id == a
    clock.now = 28.5
    with pytest.raises(NotFound, match="expired after 10 s"):
        store.get(a)
    with pytest.raises(NotFound, match="was never opened"):
        store.get("other")


def test_store_lru_eviction_skips_busy_episodes():
    clock = Clock()
    store = EpisodeStore(max_episodes=2, ttl_s=100, clock=clock)
    a, b = _open(store, "a"), _open(store, "b")
    store.get(a).inflight = object()  # a is busy, b is idle but more recent
    c = _open(store, "c")
    with pytest.raises(NotFound, match="evicted as least recently used"):
        store.get(b)
    store.get(c).inflight = object()
    with pytest.raises(ResourceExhausted, match="all 2 episodes are open and busy"):
        _open(store)
    assert sorted(store.ids()) == ["a", "c"]


def test_store_reject_mode_and_ids():
    store = EpisodeStore(max_episodes=1, ttl_s=100, on_full="reject")
    a = _open(store, "run-1:cam.0")
    with pytest.raises(ResourceExhausted, match="max_episodes: all 1 episodes are open;"):
        _open(store)
    with pytest.raises(FailedPrecondition, match="already open"):
        store.reserve(a)
    with pytest.raises(InvalidArgument, match="episode_id: expected 1-128 characters"):
        store.reserve("a b")
    store.remove(a)
    with pytest.raises(NotFound, match="was ended by EndEpisode"):
        store.get(a)
    _open(store, a)  # an ended id may be opened again
    assert store.get(a).episode_id == a


def test_batcher_batches_up_to_max_and_keeps_order():
    sizes = []
    gate = threading.Event()

    def run(jobs):
        gate.wait(5)
        sizes.append([j.payload for j in jobs])
        for j in jobs:
            j.future.set_result(j.payload * 10)

    b = MicroBatcher(run, max_batch=3, max_wait_ms=50)
    first = b.submit(Job(payload=0))  # the worker takes it alone after 50 ms, then blocks on the gate
    time.sleep(0.2)
    futs = [b.submit(Job(payload=i)) for i in range(1, 8)]
    gate.set()
    assert [f.result(5) for f in [first, *futs]] == [i * 10 for i in range(8)]
    b.close(5)
    assert sizes == [[0], [1, 2, 3], [4, 5, 6], [7]]


def test_batcher_drops_expired_jobs_before_the_model():
    ran = []
    dropped = []

    def run(jobs):
        ran.extend(j.payload for j in jobs)
        for j in jobs:
            j.future.set_result(None)

    b = MicroBatcher(run, max_batch=8, max_wait_ms=100, on_drop=lambda job, err: dropped.append(job.payload))
    late = b.submit(Job(payload="late", deadline=time.monotonic() + 0.01))
    fine = b.submit(Job(payload="fine", deadline=time.monotonic() + 30))
    with pytest.raises(DeadlineExceeded, match="deadline_ms: the deadline passed"):
        late.result(5)
    fine.result(5)
    b.close(5)
    assert ran == ["fine"] and dropped == ["late"]


def test_batcher_queue_cap_calls_and_close():
    gate = threading.Event()
    b = MicroBatcher(lambda jobs: [gate.wait(5), *[j.future.set_result(1) for j in jobs]], max_batch=1,
                     max_wait_ms=0, max_queue=2)
    futs = [b.submit(Job(payload=i)) for i in range(2)]
    time.sleep(0.1)  # the worker holds one; one waits
    futs.append(b.submit(Job(payload=2)))
    with pytest.raises(ResourceExhausted, match="queue: 2 requests are already waiting"):
        b.submit(Job(payload=3))
    order = b.call(lambda: "after the queued jobs")
    gate.set()
    assert order.result(5) == "after the queued jobs" and all(f.done() for f in futs)
    b.close(5)
    from palm_client.errors import Unavailable

    with pytest.raises(Unavailable, match="shutting down"):
        b.submit(Job(payload=9))


def test_batcher_model_failure_answers_every_job():
    def boom(jobs):
        raise RuntimeError("CUDA out of memory")

    b = MicroBatcher(boom, max_batch=4, max_wait_ms=20)
    futs = [b.submit(Job(payload=i)) for i in range(3)]
    for f in futs:
        with pytest.raises(Exception, match="model step failed: RuntimeError"):
            f.result(5)
    b.close(5)


def test_batcher_waits_for_no_more_jobs_than_can_exist():
    """capacity() = 1 (one open episode): a lone job runs at once, not after max_wait_ms (10 s here)."""
    b = MicroBatcher(lambda jobs: [j.future.set_result(len(jobs)) for j in jobs], max_batch=8, max_wait_ms=10_000,
                     capacity=lambda: 1)
    t0 = time.monotonic()
    assert b.submit(Job(payload=0)).result(5) == 1
    assert time.monotonic() - t0 < 5
    b.close(5)
