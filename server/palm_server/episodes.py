"""Per-episode state on the server: the `SubtaskTracker` and the `EpisodeStore`.

The store is the only place episodes live. It caps their number, expires idle ones after a TTL and
evicts the least recently used idle one when full (or rejects, per `on_full`). An unknown, ended,
expired or evicted id is `NotFound` with the reason; it never reaches another episode's state.

Ownership: every episode belongs to the credential (`owner`) that opened it, and the store is keyed
by (owner, id): another credential asking for the id sees "was never opened", exactly as for an id
that does not exist (no oracle), and two credentials may even choose the same id. Fair share: one
credential holds at most `max_per_owner` open episodes, and a full store evicts the caller's own
least recently used idle episode first, another credential's only while that one holds more.
"""

from __future__ import annotations

import re
import threading
import time
import secrets
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from palm_client.errors import FailedPrecondition, InvalidArgument, NotFound, ResourceExhausted, shown

ANONYMOUS = "anonymous"  # the one credential of a server without --auth-token-file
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
    subtask completes when p >= `threshold` on `confirm_acts` consecutive Acts and the episode has
    spent at least `min_steps` Acts in it (a minimum dwell, so a progress value carried over from
    the previous subtask cannot skip one; the confirmation, so one confident but wrong Act cannot
    switch ahead). The last subtask needs `done_confirm_acts` such Acts (0: `confirm_acts`): its
    completion ends the episode, and a client stops there, so one early high progress costs the
    whole last subtask. A non-finite p never counts. Completing subtask i makes i+1 active and, where
    subtask instructions were given, switches the policy to instruction i+1. Completing the last
    one sets `episode_done`; `index` then equals `count` and the instruction is empty. Acts after
    that are still served (the policy keeps the last instruction) and keep `episode_done` set;
    stopping is the client's decision.
    """

    count: int
    threshold: float = 0.9
    min_steps: int = 1
    instructions: list[str] = field(default_factory=list)  # empty: one instruction for every subtask
    confirm_acts: int = 1
    index: int = 0
    steps_in_subtask: int = 0
    acts_above: int = 0  # consecutive Acts of this subtask with p >= threshold
    done_confirm_acts: int = 0  # the last subtask's confirm_acts (0: confirm_acts)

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
        p = np.float32(progress[0])
        # compared in float32, the dtype of the progress: float32(0.9) < 0.9 in float64; NaN never completes
        self.acts_above = self.acts_above + 1 if np.isfinite(p) and p >= np.float32(self.threshold) else 0
        last = self.index == self.count - 1
        confirm = self.done_confirm_acts if last and self.done_confirm_acts else self.confirm_acts
        if self.steps_in_subtask < self.min_steps or self.acts_above < confirm:
            return TrackerUpdate(False, False, None)
        self.index += 1
        self.steps_in_subtask = 0
        self.acts_above = 0
        switch = self.instructions[self.index] if self.instructions and not self.done else None
        return TrackerUpdate(True, self.done, switch)


# ---------------------------------------------------------------- episodes

def new_episode_id() -> str:
    """A server-chosen id: 128 random bits, so ids cannot be guessed."""
    return secrets.token_hex(16)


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
    owner: str = ANONYMOUS  # the credential that opened it; only it can use the episode


class EpisodeStore:
    """Open episodes by (owner, id), capped, with TTL expiry and LRU eviction. Thread-safe."""

    def __init__(self, max_episodes: int, ttl_s: float, on_full: str = "evict_lru",
                 clock: Callable[[], float] = time.monotonic, on_close: Callable[[str, str, str], None] | None = None,
                 max_per_owner: int | None = None):
        self.max_episodes = max_episodes
        self.max_per_owner = max_per_owner or max_episodes
        self.ttl_s = ttl_s
        self.on_full = on_full
        self.clock = clock
        self.on_close = on_close or (lambda episode_id, kind, reason: None)  # kind: ended, expired, evicted
        self.lock = threading.RLock()
        self._open: OrderedDict[tuple[str, str], Episode] = OrderedDict()  # least recently used first
        self._closed: OrderedDict[tuple[str, str], str] = OrderedDict()    # (owner, id) -> why it is gone
        self._reserved: set[tuple[str, str]] = set()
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

    def owned_count(self, owner: str) -> int:
        with self.lock:
            return sum(o == owner for o, _ in (*self._open, *self._reserved))

    # -- opening: reserve an id (checks the caps), build the state elsewhere, then add
    def reserve(self, episode_id: str | None, owner: str = ANONYMOUS) -> str:
        with self.lock:
            self.sweep()
            if episode_id is None:
                episode_id = self.id_prefix + new_episode_id()
            elif not isinstance(episode_id, str) or not EPISODE_ID_RE.match(episode_id):
                raise InvalidArgument(f"episode_id: expected 1-128 characters of [A-Za-z0-9_.:-], "
                                      f"got {shown(episode_id)}")
            key = (owner, episode_id)
            if key in self._open or key in self._reserved:
                raise FailedPrecondition(f"episode_id: {episode_id!r} is already open; end it with EndEpisode "
                                         "or omit episode_id to get a fresh one")
            while self.max_per_owner < self.max_episodes and self.owned_count(owner) >= self.max_per_owner:
                if self.on_full != "evict_lru" or not self._evict_one(owner, only_owner=True):
                    raise ResourceExhausted(
                        f"max_episodes_per_credential: this credential has all {self.max_per_owner} of its episodes "
                        "open" + (" and busy" if self.on_full == "evict_lru" else "")
                        + "; end one with EndEpisode (the operator sets --max-episodes-per-credential)")
            while len(self._open) + len(self._reserved) >= self.max_episodes:
                if self.on_full != "evict_lru" or not self._evict_one(owner):
                    raise ResourceExhausted(
                        f"max_episodes: all {self.max_episodes} episodes are open"
                        + (" and busy" if self.on_full == "evict_lru" else "")
                        + "; end one with EndEpisode or start the server with a larger --max-episodes")
            self._reserved.add(key)
            return episode_id

    def add(self, episode: Episode) -> None:
        with self.lock:
            key = (episode.owner, episode.episode_id)
            self._reserved.discard(key)
            self._closed.pop(key, None)
            self._open[key] = episode

    def release(self, episode_id: str, owner: str = ANONYMOUS) -> None:
        """Give back a reservation whose episode could not be built."""
        with self.lock:
            self._reserved.discard((owner, episode_id))

    # -- using
    def get(self, episode_id: str, owner: str = ANONYMOUS) -> Episode:
        """The owner's open episode (marked as just used), or NotFound with the reason it is gone."""
        with self.lock:
            self.sweep()
            key = (owner, episode_id)
            ep = self._open.get(key)
            if ep is None:
                why = self._closed.get(key, "was never opened on this server (call Reset first)")
                raise NotFound(f"episode_id: {shown(episode_id)} {why}")
            self._open.move_to_end(key)
            ep.last_used = self.clock()
            return ep

    def remove(self, episode_id: str, reason: str = "was ended by EndEpisode", owner: str = ANONYMOUS) -> Episode:
        with self.lock:
            ep = self.get(episode_id, owner)
            self._close((owner, episode_id), "ended", reason)
            return ep

    def ids(self, owner: str | None = None) -> list[str]:
        """Open episode ids, of one owner or of all."""
        with self.lock:
            return [eid for o, eid in self._open if owner is None or o == owner]

    # -- expiry and eviction
    def sweep(self) -> None:
        """Expire every idle episode older than the TTL (an Act in flight keeps one alive)."""
        with self.lock:
            now = self.clock()
            for key, ep in list(self._open.items()):
                if ep.inflight is None and now - ep.last_used > self.ttl_s:
                    self._close(key, "expired", f"expired after {self.ttl_s:g} s without an Act (--episode-ttl-s)")

    def _evict_one(self, owner: str, only_owner: bool = False) -> bool:
        """Evict `owner`'s least recently used idle episode; failing that (unless `only_owner`), the least
        recently used idle one of a credential that holds more open episodes than `owner` would after."""
        counts: dict[str, int] = {}
        for o, _ in self._open:
            counts[o] = counts.get(o, 0) + 1
        mine = counts.get(owner, 0)
        for key, ep in self._open.items():
            if ep.inflight is None and key[0] == owner:
                return self._evict(key)
        if only_owner:
            return False
        for key, ep in self._open.items():
            if ep.inflight is None and counts[key[0]] > mine + 1:
                return self._evict(key)
        return False

    def _evict(self, key: tuple[str, str]) -> bool:
        self._close(key, "evicted", f"was evicted as least recently used to make room (--max-episodes "
                                    f"{self.max_episodes})")
        return True

    def _close(self, key: tuple[str, str], kind: str, reason: str) -> None:
        self._open.pop(key, None)
        self._closed[key] = reason
        while len(self._closed) > _FORGET_AFTER:
            self._closed.popitem(last=False)
        self.on_close(key[1], kind, reason)
