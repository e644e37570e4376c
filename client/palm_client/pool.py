"""`ReplicaPool`: one connection per palm-serve replica, each episode placed once and pinned there.

    client = PolicyClient.connect("grpc://10.0.0.1:50051,10.0.0.2:50051")   # a ReplicaPool
    ep = client.reset("put the pineapple ...")   # on the less loaded of two random healthy replicas
    r = ep.act(images, state)                    # straight to the replica that holds the episode

A URL lists replicas after the scheme, comma-separated (grpc:// or zmq://), or names one host that
resolves to several IPv4 addresses (a Kubernetes headless Service): one member per address.

Placement: power of two choices over the replicas' load reports (GetLoad: open episodes over
capacity, then queue depth). Draining, unreachable and not-ready replicas are skipped; an
unreachable one is tried again after `down_s`. A Reset refused by its replica (draining, full,
gone) is placed again on another. Acts never touch the pool: no per-step cost.

A lost replica (an Act ends UNAVAILABLE or DEADLINE_EXCEEDED after the client's retries, or
NOT_FOUND: the replica restarted): with failover="raise" (the default, right for a real robot:
palm-xarm stops the arm) the error is raised; with failover="recover" the episode is re-opened on
another replica and the Act answered there, its ActResult flagged `recovered`:
- from the last snapshot (ExportEpisode every `snapshot_every` Acts) plus a replay of the Acts
  since: the episode's future is exactly what it would have been;
- else by a Reset with the same seed and a replay of the last `history` observations: the frame
  history is refilled, but the subtask tracker starts again at subtask 0.
"""

from __future__ import annotations

import random
import socket
import time
from collections import deque
from dataclasses import dataclass

from palm_client import errors
from palm_client.client import ActResult, Episode, PolicyClient, reset_params
from palm_client.security import ClientSecurity

FAILOVER = ("raise", "recover")
_LOST = (errors.Unavailable, errors.DeadlineExceeded, errors.NotFound)
_REFUSED_RESET = (errors.Unavailable, errors.DeadlineExceeded, errors.ResourceExhausted)
_SECURITY_FIELDS = ("token", "tls_ca", "tls_cert", "tls_key", "tls_server_name", "curve_server_key", "curve_client_key")


def split_url(url: str) -> list[str]:
    """ "grpc://h1:p1,h2:p2" -> ["grpc://h1:p1", "grpc://h2:p2"]; one host with several IPv4 addresses
    -> one URL per address; anything else -> [url]."""
    scheme, sep, rest = url.partition("://")
    if not sep:
        return [url]
    hosts = [h.strip() for h in rest.split(",") if h.strip()]
    if len(hosts) > 1:
        return [f"{scheme}://{h}" for h in hosts]
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or host.startswith("["):
        return [url]
    try:
        infos = socket.getaddrinfo(host, int(port), socket.AF_INET, socket.SOCK_STREAM)
    except OSError:
        return [url]
    addresses = list(dict.fromkeys(info[4][0] for info in infos))
    return [f"{scheme}://{a}:{port}" for a in addresses] if len(addresses) > 1 else [url]


@dataclass
class _Member:
    url: str
    client: PolicyClient | None = None
    down_until: float = 0.0
    replica_id: str = ""

    def usable(self, now: float) -> bool:
        return now >= self.down_until


class ReplicaPool:
    """The `PolicyClient` API over many replicas: `reset`, `health`, `metadata`, `close`."""

    def __init__(
        self,
        urls: list[str],
        failover: str = "raise",
        snapshot_every: int | None = None,
        down_s: float = 2.0,
        **client_kwargs,
    ):
        if failover not in FAILOVER:
            raise ValueError(f"failover: expected one of {FAILOVER}, got {failover!r}")
        if not urls:
            raise ValueError("url: expected at least one replica")
        self.members = [_Member(u) for u in urls]
        self.failover = failover
        self.down_s = down_s
        given = {k: client_kwargs.pop(k) for k in _SECURITY_FIELDS if client_kwargs.get(k) is not None}
        security = client_kwargs.pop("security", None)
        if security is not None and given:
            raise ValueError(f"security: pass it or {sorted(given)}, not both")
        # one ClientSecurity for every replica (the same token, CA and keys)
        self.security = client_kwargs["security"] = security or ClientSecurity(**given)
        self.client_kwargs = client_kwargs
        self.snapshot_every = snapshot_every
        self.metadata: dict = {}
        self.cameras: dict = {}
        self.url = ",".join(urls)

    @classmethod
    def connect(cls, url: str, wait_s: float = 0.0, **kwargs) -> ReplicaPool:
        """Connect to every replica that answers (at least one, waiting up to `wait_s`); all must serve
        the same checkpoint, so an episode can move between them."""
        urls = split_url(url)
        pool = cls(urls, **kwargs)
        if len(urls) > 1 and "," not in url and pool.security.tls_ca and not pool.security.tls_server_name:
            # one name resolved to many addresses: each replica's certificate holds that name
            pool.security.tls_server_name = url.split("://", 1)[1].rpartition(":")[0]
        end = time.monotonic() + wait_s
        while True:
            for m in pool.members:
                pool._connect(m)
            if any(m.client for m in pool.members):
                break
            if time.monotonic() >= end:
                raise errors.Unavailable(f"url: none of the replicas {pool.url} answered within {wait_s:g} s")
            time.sleep(0.2)
        first = next(m.client for m in pool.members if m.client)
        pool.metadata, pool.cameras = first.metadata, first.cameras
        if pool.snapshot_every is None:
            pool.snapshot_every = int(pool.metadata.get("history") or 7) if pool.failover == "recover" else 0
        return pool

    def _connect(self, m: _Member) -> PolicyClient | None:
        if m.client is not None:
            return m.client
        try:
            client = PolicyClient.connect(m.url, **self.client_kwargs)
        except (errors.Unavailable, errors.DeadlineExceeded):
            m.down_until = time.monotonic() + self.down_s
            return None
        mine, theirs = self.metadata.get("checkpoint_hash"), client.metadata.get("checkpoint_hash")
        if mine and theirs != mine:
            client.close()
            raise errors.ProtocolError(
                f"checkpoint_hash: {m.url} serves {theirs!r}, the pool's other replicas "
                f"{mine!r}; a pool's replicas must serve one checkpoint"
            )
        self.metadata = self.metadata or client.metadata
        m.client = client
        return client

    def _mark_down(self, m: _Member) -> None:
        m.down_until = time.monotonic() + self.down_s

    # ------------------------------------------------------------ placement
    def _load(self, m: _Member) -> tuple | None:
        """(fill, queue depth) of a replica that takes new episodes, or None (marked down if gone)."""
        client = self._connect(m)
        if client is None:
            return None
        try:
            load = client._call("GetLoad", {}, timeout_s=min(client.timeout_s, 2.0))
        except (errors.Unavailable, errors.DeadlineExceeded):
            self._mark_down(m)
            return None
        m.replica_id = load.get("replica_id", "")
        if load.get("draining") or not load.get("serving"):
            return None
        return (load["open_episodes"] / max(1, load["max_episodes"]), load["queue_depth"])

    def place(self, exclude: tuple[_Member, ...] = ()) -> _Member:
        """The less loaded of two random usable replicas (power of two choices)."""
        now = time.monotonic()
        candidates = [m for m in self.members if m not in exclude and m.usable(now)]
        if len(self.members) == 1 and not exclude:
            candidates = self.members  # one address (an Envoy front): it places the episode itself
            if self._connect(candidates[0]) is not None:
                return candidates[0]
        while candidates:
            pick = random.sample(candidates, min(2, len(candidates)))
            scored = []
            for m in pick:
                load = self._load(m)
                if load is None:
                    candidates.remove(m)
                else:
                    scored.append((load, random.random(), m))
            if scored:
                return min(scored, key=lambda s: s[:2])[2]
        raise errors.Unavailable(
            f"placement: no replica of {self.url} takes new episodes now (all draining, full or unreachable)"
        )

    def reset(
        self,
        instruction: str,
        subtasks: list[str] | None = None,
        seed: int | None = None,
        episode_id: str | None = None,
        num_subtasks: int | None = None,
    ) -> PooledEpisode:
        """Open an episode on a replica chosen by `place`; one that refuses it gives way to another."""
        params = reset_params(instruction, subtasks, seed, episode_id, num_subtasks)
        tried: list[_Member] = []
        while True:
            m = self.place(tuple(tried))
            try:
                reply = m.client._call("Reset", params)
            except _REFUSED_RESET:
                if len(self.members) == 1:
                    raise
                tried.append(m)
                continue
            return PooledEpisode(self, m, reply, {**params, "seed": int(reply["seed"])})

    # ------------------------------------------------------------ the PolicyClient API
    def encode_observation(self, images, state) -> dict:
        return next(m.client for m in self.members if m.client).encode_observation(images, state)

    def health(self) -> str:
        """ "SERVING" when any replica serves."""
        states = []
        for m in self.members:
            client = self._connect(m)
            try:
                states.append(client.health() if client else "UNAVAILABLE")
            except errors.PolicyError:
                states.append("UNAVAILABLE")
        return "SERVING" if "SERVING" in states else states[0]

    def close(self) -> None:
        for m in self.members:
            if m.client is not None:
                m.client.close()

    def __enter__(self) -> ReplicaPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class PooledEpisode(Episode):
    """An `Episode` pinned to one replica of a pool, with failover="recover" re-opened elsewhere."""

    def __init__(self, pool: ReplicaPool, member: _Member, reply: dict, reset_request: dict):
        super().__init__(member.client, reply)
        self.pool, self.member = pool, member
        self.reset_request = reset_request  # with the seed the server chose: a re-opened episode keeps it
        history = int(pool.metadata.get("history") or 7)
        self.recent: deque[dict] = deque(maxlen=history)  # the last answered Act requests, for a replay
        self.snapshot: dict | None = None
        self.recoveries = 0

    def _send(self, request: dict) -> ActResult:
        if self.pool.failover != "recover":
            return super()._send(request)
        try:
            result = super()._send(request)
        except _LOST as err:
            result = self._recover(request, err)
        self.recent.append(request)
        every = self.pool.snapshot_every
        if every and self.seq % every == 0:
            self._take_snapshot()
        return result

    def _take_snapshot(self) -> None:
        try:
            self.snapshot = self.client._call("ExportEpisode", {"episode_id": self.episode_id}, route=self.replica_id)
        except errors.PolicyError:
            pass  # the replica may be going: the next Act finds out

    def _recover(self, request: dict, err: errors.PolicyError) -> ActResult:
        lost = self.member
        if len(self.pool.members) > 1:
            self.pool._mark_down(lost)
        tried: tuple[_Member, ...] = (lost,) if len(self.pool.members) > 1 else ()
        snap = self.snapshot
        since = [r for r in self.recent if snap is not None and r["seq"] > snap["last_seq"]]
        exact = snap is not None and len(since) == request["seq"] - snap["last_seq"] - 1
        while True:
            try:
                member = self.pool.place(tried)
            except errors.Unavailable:
                raise errors.Unavailable(
                    f"failover: episode {self.episode_id!r} lost its replica ({err.message}) "
                    "and no other replica can take it"
                ) from err
            client = member.client
            try:
                if exact:
                    moved = client._call("ImportEpisode", snap)
                    replay = since
                else:
                    moved = client._call("Reset", self.reset_request)
                    replay = list(self.recent)[1 - self.recent.maxlen :] if len(self.recent) else []
                self.episode_id, self.replica_id = moved["episode_id"], moved.get("replica_id", "")
                for old in replay:
                    client._act({**old, "episode_id": self.episode_id}, route=self.replica_id)
                result = client._act({**request, "episode_id": self.episode_id}, route=self.replica_id)
            except _LOST + (errors.ResourceExhausted,):
                tried = (*tried, member)
                continue
            self.client, self.member = client, member
            self.recoveries += 1
            self.seq += 1
            result.recovered = True
            self.last = result
            return result

    def end(self) -> int:
        if self.pool.failover != "recover":
            return super().end()
        try:
            return super().end()
        except _LOST:
            return self.seq  # the replica is gone and the episode with it
