"""openpi-compatible websocket endpoint (`--ws-port`), so openpi-client can drive this server.

openpi's protocol: on connect the server sends its metadata; then each client message is an
observation and each reply an action dict, both msgpack with numpy arrays packed as maps
{b"__ndarray__": True, b"data", b"dtype", b"shape"} (scalars: {b"__npgeneric__": True, b"data",
b"dtype"}). A failure is answered with a text frame (openpi's client raises it as RuntimeError).

One connection drives one episode at a time. An observation is
    {"images": {"base": uint8 (H, W, 3), "wrist": ...}, "state": float32 (7,), "prompt": str,
     optional "reset": bool, "seed": int, "subtasks": [str], "num_subtasks": int}
A new prompt, or "reset": True, ends the current episode and opens a new one. The reply is
    {"actions": float32 (3, 7), "progress": float32 (3,), "stage", "subtask_index", "subtask_count",
     "subtask_instruction", "subtask_done", "episode_done", "episode_id", "seq",
     "server_timing": {"infer_ms", "queue_ms", "decode_ms", "encode_ms", "backbone_ms", "sampling_ms"}}
"""

from __future__ import annotations

import logging
import threading
import time

import msgpack
import numpy as np
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve

from palm_client import codec
from palm_client.errors import InvalidArgument, PolicyError
from palm_server.core import PolicyCore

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


class WsTransport:
    def __init__(self, core: PolicyCore, host: str, port: int, max_message_bytes: int):
        self.core = core
        self.server = serve(self._handle, host, port, max_size=max_message_bytes, compression=None)
        self.port = self.server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self.server.serve_forever, name="palm-ws", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, grace: float) -> None:
        self.server.shutdown()
        self._thread.join(grace + 1)

    def _handle(self, conn) -> None:
        conn.send(packb(self.core.metadata))
        episode = {"id": None, "prompt": None, "seq": 0}
        try:
            for message in conn:
                received = time.perf_counter()  # server total_ms counts from here, as on gRPC and ZeroMQ
                try:
                    reply = self._step(episode, message, received)
                except PolicyError as err:
                    self.core.record_error("ws.infer", err, episode["id"] or "-")
                    conn.send(f"{err.code}: {err.message}")
                    continue
                conn.send(packb(reply))
        except ConnectionClosed:
            pass
        finally:
            if episode["id"] is not None:
                self.core.end_episode({"episode_id": episode["id"]})

    def _step(self, episode: dict, message, received: float) -> dict:
        if isinstance(message, str):
            raise InvalidArgument("message: expected a binary msgpack observation, got a text frame")
        try:
            obs = unpackb(message)
        except Exception as exc:  # noqa: BLE001
            raise InvalidArgument(f"message: not openpi msgpack-numpy ({type(exc).__name__}: {exc})") from None
        if not isinstance(obs, dict) or not isinstance(obs.get("images"), dict):
            raise InvalidArgument('observation: expected a map with "images" {camera: array}, "state" and "prompt"')
        prompt = obs.get("prompt")
        if episode["id"] is None or obs.get("reset") or prompt != episode["prompt"]:
            if episode["id"] is not None:
                self.core.end_episode({"episode_id": episode["id"]}).exception()
                episode["id"] = None
            req = {"instruction": prompt if isinstance(prompt, str) else "", "subtasks": list(obs.get("subtasks") or [])}
            for key in ("seed", "num_subtasks"):
                if obs.get(key) is not None:
                    req[key] = int(obs[key])
            opened = self.core.reset(req).result()
            episode.update(id=opened["episode_id"], prompt=prompt, seq=0)
        images = []
        for cam, img in obs["images"].items():
            if not isinstance(img, np.ndarray):
                raise InvalidArgument(f'images["{cam}"]: expected an array, got {type(img).__name__}')
            images.append(codec.encode_image(str(cam), img))
        state = obs.get("state")
        if not isinstance(state, np.ndarray):
            raise InvalidArgument(f"state: expected a float32 array of shape (7,), got {type(state).__name__}")
        request = {"episode_id": episode["id"], "seq": episode["seq"],
                   "observation": {"images": images, "state": codec.encode_tensor(state)}}
        res = self.core.act(request, received=received).result()
        episode["seq"] += 1
        t = res["timings"]
        return {
            "actions": codec.decode_tensor(res["actions"], "actions"),
            "progress": codec.decode_tensor(res["progress"], "progress"),
            **{k: res[k] for k in ("stage", "subtask_index", "subtask_count", "subtask_instruction", "subtask_done",
                                   "episode_done", "episode_id", "seq")},
            "server_timing": {"infer_ms": t["total_ms"], **{k: v for k, v in t.items() if k != "total_ms"}},
        }
