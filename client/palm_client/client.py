"""`PolicyClient`, `Episode`, `ActResult`: the robot side of the PALM policy protocol (no torch).

    client = PolicyClient.connect("grpc://127.0.0.1:50051")   # or "zmq://127.0.0.1:5555"
    # a protected server (README "Security"): token=..., tls_ca=... (gRPC), curve_server_key=... (ZeroMQ)
    ep = client.reset("put the pineapple on the white plate ...")
    r = ep.act({"base": base_rgb, "wrist": wrist_rgb}, state)   # r.actions (3, 7)
    ep.end(); client.close()

The client resizes each image to the size the server advertised, encodes it (raw, JPEG or PNG),
numbers the steps (`seq`), times out, and retries a timed-out step with the same `seq` (the server
answers a repeated seq from its store, so a retry never steps the model twice).

Many replicas (README "Scaling out"): a URL that lists several ("grpc://h1:p1,h2:p2") or a
`failover="recover"` gives a `palm_client.pool.ReplicaPool` with this same API. Every call of an
episode names its replica (`x-palm-replica`), so one Envoy front can route it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from palm_client import codec, errors
from palm_client.security import ClientSecurity
from palm_client.transport import DEFAULT_MAX_MESSAGE_BYTES, connect_transport

PROTOCOL_VERSION = "palm.v1"
_RETRYABLE = (errors.DeadlineExceeded, errors.Unavailable)


@dataclass
class ActResult:
    """One Act's answer. `timings_ms` has the server's stages: queue, decode, encode, backbone,
    sampling, total (and batch_size); `rtt_ms` is the client's round trip, encoding included."""

    actions: np.ndarray          # float32 (chunk, action_dim)
    progress: np.ndarray         # float32 (chunk,)
    stage: int
    subtask_index: int
    subtask_count: int
    subtask_instruction: str
    subtask_done: bool
    episode_done: bool
    timings_ms: dict = field(default_factory=dict)
    rtt_ms: float = 0.0
    seq: int = 0
    episode_id: str = ""
    recovered: bool = False      # answered on another replica after the episode's own was lost (pool)

    @classmethod
    def from_wire(cls, r: dict, rtt_ms: float) -> "ActResult":
        t = r.get("timings", {})
        timings = {k[:-3]: float(v) for k, v in t.items() if k.endswith("_ms")}
        timings["batch_size"] = int(t.get("batch_size", 0))
        return cls(codec.decode_tensor(r["actions"], "actions"), codec.decode_tensor(r["progress"], "progress"),
                   int(r["stage"]), int(r["subtask_index"]), int(r["subtask_count"]), r["subtask_instruction"],
                   bool(r["subtask_done"]), bool(r["episode_done"]), timings, rtt_ms, int(r["seq"]), r["episode_id"])


class Episode:
    """One server-side episode. `act` sends the newest observation; `seq` counts answered steps."""

    def __init__(self, client: "PolicyClient", reply: dict):
        self.client = client
        self.episode_id: str = reply["episode_id"]
        self.seed: int = int(reply["seed"])
        self.subtask_count: int = int(reply["subtask_count"])
        self.subtask_instruction: str = reply["subtask_instruction"]
        self.replica_id: str = reply.get("replica_id", "")  # where the episode lives; its calls say so
        self.seq = 0
        self.last: ActResult | None = None

    def act(self, images: dict[str, np.ndarray], state, deadline_ms: int | None = None) -> ActResult:
        """Send the newest observation (RGB uint8 HWC per camera, state (7,)); get the next chunk."""
        request = {"episode_id": self.episode_id, "seq": self.seq,
                   "observation": self.client.encode_observation(images, state)}
        if deadline_ms is not None:
            request["deadline_ms"] = int(deadline_ms)
        return self._send(request)

    def _send(self, request: dict) -> ActResult:
        result = self.client._act(request, route=self.replica_id)
        self.seq += 1
        self.last = result
        return result

    def end(self) -> int:
        """Free the server's state for this episode; returns the steps it served."""
        return int(self.client._call("EndEpisode", {"episode_id": self.episode_id}, route=self.replica_id)["steps"])

    def __enter__(self) -> "Episode":
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.end()
        except errors.PolicyError:
            pass


def reset_params(instruction: str, subtasks: list[str] | None = None, seed: int | None = None,
                 episode_id: str | None = None, num_subtasks: int | None = None) -> dict:
    """The ResetRequest of `PolicyClient.reset`'s arguments (unset ones left out)."""
    params: dict = {"instruction": instruction, "subtasks": list(subtasks or [])}
    for key, value in (("seed", seed), ("episode_id", episode_id), ("num_subtasks", num_subtasks)):
        if value is not None:
            params[key] = value
    return params


class PolicyClient:
    """A connection to a PALM policy server, checked against its metadata.

    Security (palm_client.security): `token` is sent with every call; `tls_ca` (with `tls_cert` and
    `tls_key` for mutual TLS) makes a gRPC URL speak TLS; `curve_server_key` (with
    `curve_client_key`) makes a ZeroMQ URL speak CURVE. Or pass them together as `security`.

    `spin_us` (ZeroMQ): poll tightly for the answer from that long before its expected time
    (palm_client.transport.ZmqClientTransport): the thread's wake-up is saved, a core is busy."""

    def __init__(self, url: str, timeout_s: float = 10.0, retries: int = 2, encoding: str = "raw",
                 jpeg_quality: int = 90, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, resize: str = "crop",
                 token: str | None = None, tls_ca: str | None = None, tls_cert: str | None = None,
                 tls_key: str | None = None, tls_server_name: str | None = None, curve_server_key: str | None = None,
                 curve_client_key: str | None = None, security: ClientSecurity | None = None, spin_us: int = 0):
        if encoding.upper() not in codec.IMAGE_ENCODINGS:
            raise ValueError(f"encoding: expected raw, jpeg or png, got {encoding!r}")
        given = {k: v for k, v in dict(token=token, tls_ca=tls_ca, tls_cert=tls_cert, tls_key=tls_key,
                                       tls_server_name=tls_server_name, curve_server_key=curve_server_key,
                                       curve_client_key=curve_client_key).items() if v is not None}
        if security is not None and given:
            raise ValueError(f"security: pass it or {sorted(given)}, not both")
        self.security = security or ClientSecurity(**given)
        self.url = url
        self.timeout_s = timeout_s
        self.retries = retries
        self.encoding = encoding.upper()
        self.jpeg_quality = jpeg_quality
        if resize not in codec.RESIZE_MODES:
            raise ValueError(f"resize: expected one of {', '.join(codec.RESIZE_MODES)}, got {resize!r}")
        self.resize = resize  # how a camera image of another shape meets the advertised size (codec.fit_image)
        self.transport = connect_transport(url, max_message_bytes, self.security, spin_us)
        self.metadata: dict = {}
        self.retried = 0  # steps re-sent after a timeout, over this client's life

    @classmethod
    def connect(cls, url: str, wait_s: float = 0.0, failover: str | None = None, **kwargs):
        """Connect and fetch the metadata, retrying for up to `wait_s` while the server starts.

        A URL of several replicas ("grpc://h1:p1,h2:p2", or one host name with several addresses),
        or `failover` ("raise" or "recover"), gives a `ReplicaPool` (palm_client.pool) instead."""
        from palm_client.pool import ReplicaPool, split_url  # the pool is built on this class

        if failover is not None or len(split_url(url)) > 1:
            return ReplicaPool.connect(url, wait_s, failover=failover or "raise", **kwargs)
        client = cls(url, **kwargs)
        end = time.monotonic() + wait_s
        while True:
            # While waiting, no call outlives the wait: wait_s is honoured to the call.
            left = end - time.monotonic()
            try:
                client.metadata = client._call("GetMetadata", {}, None if wait_s <= 0 else max(0.1, min(client.timeout_s, left)))
                break
            except _RETRYABLE:
                if time.monotonic() >= end:
                    client.close()
                    raise
                time.sleep(0.2)
        client._check_metadata()
        return client

    def _check_metadata(self) -> None:
        m = self.metadata
        if m.get("protocol_version") != PROTOCOL_VERSION:
            raise errors.ProtocolError(f"protocol_version: this client speaks {PROTOCOL_VERSION!r}, the server at "
                                       f"{self.url} speaks {m.get('protocol_version')!r}")
        if not m.get("cameras") or not m.get("chunk") or not m.get("action_dim"):
            raise errors.ProtocolError(f"metadata: cameras, chunk and action_dim are required, got {m}")
        self.cameras = {c["name"]: (int(c["height"]), int(c["width"])) for c in m["cameras"]}
        if self.encoding not in m.get("image_encodings", []):
            raise errors.ProtocolError(f"encoding: the server accepts {m.get('image_encodings')}, not {self.encoding}")

    # ------------------------------------------------------------ calls
    def _call(self, method: str, params: dict, timeout_s: float | None = None, route: str | None = None) -> dict:
        """`route`: the replica that holds the episode (the `x-palm-replica` header a front routes on)."""
        return self.transport.call(method, params, self.timeout_s if timeout_s is None else timeout_s, route=route)

    def _act(self, request: dict, route: str | None = None) -> ActResult:
        for attempt in range(self.retries + 1):
            t0 = time.perf_counter()
            try:
                reply = self._call("Act", request, route=route)
            except _RETRYABLE as err:
                if attempt == self.retries:
                    raise
                self.retried += 1
                if isinstance(err, errors.Unavailable):
                    time.sleep(min(0.05 * (attempt + 1), 0.5))  # the server is away: back off a little
                continue
            return ActResult.from_wire(reply, (time.perf_counter() - t0) * 1000)
        raise AssertionError("unreachable")

    def encode_observation(self, images: dict[str, np.ndarray], state) -> dict:
        """Fit each advertised camera's image to its size (`self.resize`: centre-crop by default) and
        encode it; state as float32."""
        recs = []
        for cam, img in images.items():
            img = np.asarray(img)
            if cam in self.cameras and img.ndim == 3:
                img = codec.fit_image(img, *self.cameras[cam], self.resize)
            recs.append(codec.encode_image(cam, img, self.encoding, self.jpeg_quality))
        return {"images": recs, "state": codec.encode_tensor(np.asarray(state, dtype=np.float32))}

    def reset(self, instruction: str, subtasks: list[str] | None = None, seed: int | None = None,
              episode_id: str | None = None, num_subtasks: int | None = None) -> Episode:
        """Open an episode. `subtasks`: one instruction per subtask, switched as progress crosses the
        threshold; `num_subtasks`: how many subtasks one instruction covers (the server's default is 1)."""
        return Episode(self, self._call("Reset", reset_params(instruction, subtasks, seed, episode_id, num_subtasks)))

    def health(self) -> str:
        """"SERVING" once the server has warmed up, "NOT_SERVING" before (and while stopping)."""
        return self.transport.health()

    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
