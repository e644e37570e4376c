"""Per-episode state on the server: the `SubtaskTracker` and the `EpisodeStore`.

The store is the only place episodes live. It caps their number, expires idle ones after a TTL and
evicts the least recently used idle one when full (or rejects, per `on_full`). An unknown, ended,
expired or evicted id is `NotFound` with the reason; it never reaches another episode's state.
"""

from __future__ import annotations

import re
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from palm_client.errors import FailedPrecondition, InvalidArgument, NotFound, ResourceExhausted

EPISODE_ID_RE = re.compile(r"^[A-Za-z0-9_.:\-]{1,128}$")
_FORGET_AFTER = 4096  # closed ids remembered for a precise NOT_FOUND reason


# ---------------------------------------------------------------- subtask tracking

@dataclass
class TrackerUpdate:
    subtask_done: bool
    episode_done: bool
    new_instruction: str | None  # set when the policy should switch to the next subtask instruction


@dataclass
class SubtaskTracker:
    """Advances the subtask index from the policy's progress signal.

    Rule: after each Act, with p = progress[0] (the predicted progress at the current step), the
    subtask completes when p >= `threshold` and the episode has spent at least `min_steps` Acts in
    it (a minimum dwell, so a progress value carried over from the previous subtask cannot skip one).
    Completing subtask i makes i+1 active and, where subtask instructions were given, switches the
    policy to instruction i+1. Completing the last one sets `episode_done`; `index` then equals
    `count` and the instruction is empty. Acts after that are still served (the policy keeps the
    last instruction) and keep `episode_done` set; stopping is the client's decision.
    """

    count: int
    threshold: float = 0.9
    min_steps: int = 1
    instructions: list[str] = field(default_factory=list)  # empty: one instruction for every subtask
    index: int = 0
    steps_in_subtask: int = 0

    @property
    def done(self) -> bool:
        return self.index >= self.count

    def instruction(self, default: str) -> str:
        if self.done:
            return ""
        return self.instructions[self.index] if self.instructions else default

    def update(self, progress: np.ndarray) -> TrackerUpdate:
        if self.done:
            return TrackerUpdate(False, True, None)
        self.steps_in_subtask += 1
        # compared in float32, the dtype of the progress: float32(0.9) < 0.9 in float64
        if self.steps_in_subtask < self.min_steps or np.float32(progress[0]) < np.float32(self.threshold):
            return TrackerUpdate(False, False, None)
        self.index += 1
        self.steps_in_subtask = 0
        switch = self.instructions[self.index] if self.instructions and not self.done else None
        return TrackerUpdate(True, self.done, switch)


# ---------------------------------------------------------------- episodes

@dataclass
class Episode:
    """One open episode: the policy's state plus the server's bookkeeping."""

    episode_id: str
    policy_state: Any  # palm.policy.EpisodeState; touched only by the model worker
    tracker: SubtaskTracker
    instruction: str
    seed: int
    last_used: float
    last_seq: int = -1
    last_response: dict | None = None
    inflight_seq: int | None = None
    inflight: Future | None = None
    steps: int = 0


class EpisodeStore:
    """Open episodes by id, capped, with TTL expiry and LRU eviction. Thread-safe."""

    def __init__(self, max_episodes: int, ttl_s: float, on_full: str = "evict_lru",
                 clock: Callable[[], float] = time.monotonic, on_close: Callable[[str, str, str], None] | None = None):
        self.max_episodes = max_episodes
        self.ttl_s = ttl_s
        self.on_full = on_full
        self.clock = clock
        self.on_close = on_close or (lambda episode_id, kind, reason: None)  # kind: ended, expired, evicted
        self.lock = threading.RLock()
        self._open: OrderedDict[str, Episode] = OrderedDict()  # least recently used first
        self._closed: OrderedDict[str, str] = OrderedDict()    # id -> why it is gone
        self._reserved: set[str] = set()
        self.id_prefix = ""  # "REPLICA." once the server knows its name: ids say where they were opened

    def __len__(self) -> int:
        with self.lock:
            return len(self._open)

    def open_count(self) -> int:
        """Open episodes, read without the lock (for the batcher, which must not wait on it)."""
        return len(self._open)

    def occupied(self) -> int:
        """Open episodes plus those being opened."""
        with self.lock:
            return len(self._open) + len(self._reserved)

    # -- opening: reserve an id (checks the cap), build the state elsewhere, then add
    def reserve(self, episode_id: str | None) -> str:
        with self.lock:
            self.sweep()
            if episode_id is None:
                episode_id = self.id_prefix + uuid.uuid4().hex
            elif not EPISODE_ID_RE.match(episode_id):
                raise InvalidArgument(f"episode_id: expected 1-128 characters of [A-Za-z0-9_.:-], got {episode_id!r}")
            if episode_id in self._open or episode_id in self._reserved:
                raise FailedPrecondition(f"episode_id: {episode_id!r} is already open; end it with EndEpisode "
                                         "or omit episode_id to get a fresh one")
            while len(self._open) + len(self._reserved) >= self.max_episodes:
                if self.on_full != "evict_lru" or not self._evict_one():
                    raise ResourceExhausted(
                        f"max_episodes: all {self.max_episodes} episodes are open"
                        + (" and busy" if self.on_full == "evict_lru" else "")
                        + "; end one with EndEpisode or start the server with a larger --max-episodes")
            self._reserved.add(episode_id)
            return episode_id

    def add(self, episode: Episode) -> None:
        with self.lock:
            self._reserved.discard(episode.episode_id)
            self._closed.pop(episode.episode_id, None)
            self._open[episode.episode_id] = episode

    def release(self, episode_id: str) -> None:
        """Give back a reservation whose episode could not be built."""
        with self.lock:
            self._reserved.discard(episode_id)

    # -- using
    def get(self, episode_id: str) -> Episode:
        """The open episode (marked as just used), or NotFound with the reason it is gone."""
        with self.lock:
            self.sweep()
            ep = self._open.get(episode_id)
            if ep is None:
                why = self._closed.get(episode_id, "was never opened on this server (call Reset first)")
                raise NotFound(f"episode_id: {episode_id!r} {why}")
            self._open.move_to_end(episode_id)
            ep.last_used = self.clock()
            return ep

    def remove(self, episode_id: str, reason: str = "was ended by EndEpisode") -> Episode:
        with self.lock:
            ep = self.get(episode_id)
            self._close(episode_id, "ended", reason)
            return ep

    def ids(self) -> list[str]:
        with self.lock:
            return list(self._open)

    # -- expiry and eviction
    def sweep(self) -> None:
        """Expire every idle episode older than the TTL (an Act in flight keeps one alive)."""
        with self.lock:
            now = self.clock()
            for episode_id, ep in list(self._open.items()):
                if ep.inflight is None and now - ep.last_used > self.ttl_s:
                    self._close(episode_id, "expired", f"expired after {self.ttl_s:g} s without an Act (--episode-ttl-s)")

    def _evict_one(self) -> bool:
        for episode_id, ep in self._open.items():
            if ep.inflight is None:
                self._close(episode_id, "evicted", f"was evicted as least recently used to make room "
                                        f"(--max-episodes {self.max_episodes})")
                return True
        return False

    def _close(self, episode_id: str, kind: str, reason: str) -> None:
        self._open.pop(episode_id, None)
        self._closed[episode_id] = reason
        while len(self._closed) > _FORGET_AFTER:
            self._closed.popitem(last=False)
        self.on_close(episode_id, kind, reason)
