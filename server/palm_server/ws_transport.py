"""openpi-compatible websocket endpoint (`--ws-port`), so openpi-client can drive this server.

openpi's protocol: on connect the server sends its metadata; then each client message is an
observation and each reply an action dict, both msgpack with numpy arrays packed as maps
{b"__ndarray__": True, b"data", b"dtype", b"shape"} (scalars: {b"__npgeneric__": True, b"data",
b"dtype"}). A failure is answered with a text frame (openpi's client raises it as RuntimeError).

One connection drives one episode at a time. An observation is
    {"images": {"base": uint8 (H, W, 3), "wrist": ...}, "state": float32 (7,), "prompt": str,
     optional "reset": bool, "seed": int, "subtasks": [str], "num_subtasks": int}
A new prompt, or "reset": True, ends the current episode and opens a new one; so does an episode the
server expired or evicted (openpi clients never reset). The reply is
    {"actions": float32 (3, 7), "progress": float32 (3,), "stage", "subtask_index", "subtask_count",
     "subtask_instruction", "subtask_done", "episode_done", "episode_id", "seq",
     "server_timing": {"infer_ms", "queue_ms", "decode_ms", "encode_ms", "backbone_ms", "sampling_ms"}}

Security: the handshake carries the token (`Authorization: Bearer T`, or openpi-client's
`Api-Key T`; 401 otherwise); TLS (wss) with --tls-cert/--tls-key; at most --max-ws-connections
connections (503 beyond).
"""

from __future__ import annotations

import logging
import ssl
import threading
import time

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from palm_client import codec
from palm_client.errors import Internal, InvalidArgument, NotFound, PolicyError, ResourceExhausted, shown
from palm_server.auth import Authenticator
from palm_server.config import ServerConfig
from palm_server.core import PolicyCore
from palm_server.episodes import ANONYMOUS

log = logging.getLogger("palm_server")


def _pack_default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in "VOc":
            raise TypeError(f"cannot send dtype {obj.dtype}")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot msgpack {type(obj).__name__}")


def _unpack_hook(obj):
    if b"__ndarray__" in obj:
        dtype = np.dtype(obj[b"dtype"])
        if dtype.kind in "VOc":
            raise ValueError(f"array dtype {dtype} is not accepted")
        return np.ndarray(buffer=obj[b"data"], dtype=dtype, shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj) -> bytes:
    """openpi's msgpack-numpy encoding."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes):
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=False)


def server_ssl_context(config: ServerConfig) -> ssl.SSLContext | None:
    """wss: TLS from the config's PEM files (client certificates required with tls_client_ca)."""
    if not config.tls_cert:
        return None
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    ctx.load_cert_chain(config.tls_cert, config.tls_key)
    if config.tls_client_ca:
        ctx.verify_mode = ssl.CERT_REQUIRED
        ctx.load_verify_locations(config.tls_client_ca)
    return ctx


def _optional_int(obs: dict, key: str) -> int | None:
    value = obs.get(key)
    if value is None:
        return None
    if isinstance(value, np.integer):
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise InvalidArgument(f"{key}: expected a non-negative int, got {type(value).__name__} {shown(value)}")
    return value


class WsTransport:
    def __init__(self, core: PolicyCore, host: str, port: int, max_message_bytes: int,
                 auth: Authenticator | None = None, config: ServerConfig | None = None):
        self.core = core
        self.auth = auth or Authenticator()
        config = config or core.config
        self.max_connections = config.max_ws_connections
        self._open = 0
        self._lock = threading.Lock()
        self.server = serve(self._handle, host, port, max_size=max_message_bytes, compression=None,
                            ssl=server_ssl_context(config), process_request=self._admit)
        self.port = self.server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self.server.serve_forever, name="palm-ws", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, grace: float) -> None:
        self.server.shutdown()
        self._thread.join(grace + 1)

    def _admit(self, conn, request):
        """The handshake: the connection cap, then the token (Authorization: Bearer T, or openpi's Api-Key T)."""
        with self._lock:
            if self._open >= self.max_connections:
                self.core.record_error("ws.connect", ResourceExhausted("max_ws_connections"))
                return conn.respond(503, f"RESOURCE_EXHAUSTED: max_ws_connections: all {self.max_connections} "
                                         "websocket connections are open; retry later\n")
        try:
            credential = self.auth.credential_from_header(request.headers.get("Authorization"))
        except PolicyError as err:
            self.core.record_error("ws.connect", err)
            return conn.respond(401, f"{err.code}: {err.message}\n")
        conn.palm_credential = credential  # read by _handle; dies with the connection
        return None

    def _handle(self, conn) -> None:
        with self._lock:
            self._open += 1
            credential = getattr(conn, "palm_credential", ANONYMOUS)
        episode = {"id": None, "prompt": None, "seq": 0, "credential": credential}
        try:
            conn.send(packb(self.core.metadata))
            for message in conn:
                received = time.perf_counter()  # server total_ms counts from here, as on gRPC and ZeroMQ
                try:
                    reply = self._step(episode, message, received)
                except PolicyError as err:
                    self.core.record_error("ws.infer", err, episode["id"] or "-")
                    conn.send(f"{err.code}: {err.message}")
                    continue
                except Exception as exc:  # noqa: BLE001 - an error frame, never a 1011 close
                    log.exception("ws step failed episode=%s", episode["id"])
                    err = Internal(f"ws: {exc!r}")
                    self.core.record_error("ws.infer", err, episode["id"] or "-")
                    conn.send(f"{err.code}: {err.message}")
                    continue
                conn.send(packb(reply))
        except ConnectionClosed:
            pass
        finally:
            with self._lock:
                self._open -= 1
            if episode["id"] is not None:
                self.core.end_episode({"episode_id": episode["id"]}, credential)

    def _open_episode(self, episode: dict, obs: dict, prompt: str) -> None:
        if episode["id"] is not None:
            self.core.end_episode({"episode_id": episode["id"]}, episode["credential"]).exception()
            episode["id"] = None
        subtasks = obs.get("subtasks")
        if subtasks is None:
            subtasks = []
        if not isinstance(subtasks, (list, tuple)) or not all(isinstance(t, str) for t in subtasks):
            raise InvalidArgument(f"subtasks: expected a list of strings, got {type(subtasks).__name__} "
                                  f"{shown(subtasks)}")
        req = {"instruction": prompt, "subtasks": list(subtasks)}
        for key in ("seed", "num_subtasks"):
            value = _optional_int(obs, key)
            if value is not None:
                req[key] = value
        opened = self.core.reset(req, episode["credential"]).result()
        episode.update(id=opened["episode_id"], prompt=prompt, seq=0)

    def _observation(self, obs: dict) -> dict:
        images = []
        for cam, img in obs["images"].items():
            name = str(cam)[:64]
            if not isinstance(img, np.ndarray) or img.ndim != 3 or img.dtype != np.uint8:
                got = f"{img.dtype.name} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
                raise InvalidArgument(f'images["{name}"]: expected a uint8 (H, W, 3) array, got {got}')
            images.append(codec.encode_image(str(cam), img))
        state = obs.get("state")
        if not isinstance(state, np.ndarray):
            raise InvalidArgument(f"state: expected a float32 array of shape (7,), got {type(state).__name__}")
        return {"images": images, "state": codec.encode_tensor(state)}

    def _step(self, episode: dict, message, received: float) -> dict:
        if isinstance(message, str):
            raise InvalidArgument("message: expected a binary msgpack observation, got a text frame")
        try:
            obs = unpackb(message)
        except Exception as exc:  # noqa: BLE001
            raise InvalidArgument(f"message: not openpi msgpack-numpy ({type(exc).__name__}: "
                                  f"{shown(str(exc))})") from None
        if not isinstance(obs, dict) or not isinstance(obs.get("images"), dict):
            raise InvalidArgument('observation: expected a map with "images" {camera: array}, "state" and "prompt"')
        prompt = obs.get("prompt")
        if not isinstance(prompt, str):
            raise InvalidArgument(f"prompt: expected a string, got {type(prompt).__name__}")
        observation = self._observation(obs)
        if episode["id"] is None or obs.get("reset") or prompt != episode["prompt"]:
            self._open_episode(episode, obs, prompt)
        try:
            res = self._act(episode, observation, received)
        except NotFound:
            # expired or evicted: openpi clients never send reset, so this connection starts a new episode
            log.info("event=ws_episode_restarted episode=%s (it was closed on the server)", episode["id"])
            episode["id"] = None
            self._open_episode(episode, obs, prompt)
            res = self._act(episode, observation, received)
        t = res["timings"]
        return {
            "actions": codec.decode_tensor(res["actions"], "actions"),
            "progress": codec.decode_tensor(res["progress"], "progress"),
            **{k: res[k] for k in ("stage", "subtask_index", "subtask_count", "subtask_instruction", "subtask_done",
                                   "episode_done", "episode_id", "seq")},
            "server_timing": {"infer_ms": t["total_ms"], **{k: v for k, v in t.items() if k != "total_ms"}},
        }

    def _act(self, episode: dict, observation: dict, received: float) -> dict:
        request = {"episode_id": episode["id"], "seq": episode["seq"], "observation": observation}
        res = self.core.act(request, received=received, credential=episode["credential"]).result()
        episode["seq"] += 1
        return res
