"""ZeroMQ transport: one ROUTER socket speaking msgpack maps that mirror the proto.

Request:  {"method": "Act", "request_id": 7, "params": {<ActRequest fields>}, "token": "..."}
Reply:    {"request_id": 7, "result": {<ActResponse fields>}}
      or  {"request_id": 7, "error": {"code": "INVALID_ARGUMENT", "message": "..."}}

Replies carry the request's envelope back (DEALER: one frame; REQ: an empty delimiter frame, then
the payload), so either client socket works. The README ("ZeroMQ wire format") is the full spec.
One I/O thread reads and parses messages. An Act whose images are all RAW is handed to the core
right there (its decode is a bounds check and a view); JPEG/PNG Acts and the other calls go to a
few decode threads (OpenCV releases the GIL). The thread that has an answer (the model worker for
an Act) sends it on the ROUTER itself: no thread is woken to send it. A ZeroMQ socket may move
between threads behind a full memory barrier, so every use of the ROUTER is under one lock, and the
I/O thread waits outside it, on the socket's file descriptor (ZMQ_FD) and a wake-up pipe. ZMQ_FD
is edge-triggered and any use of the socket may consume its edge: after each send the sender asks
ZMQ_EVENTS and, when a request is waiting, wakes the I/O thread through the pipe.

Bounds: at most MAX_FRAMES frames a message, envelope frames of at most MAX_ENVELOPE_FRAME_BYTES
(a message beyond either is answered INVALID_ARGUMENT on the sender's identity alone, nothing
echoed). Security: with tokens on, every call but Health needs the `token` key; with
`--curve-secret-key` the socket is a CURVE server (pyzmq's `zmq.auth` ZAP handler checks client
keys against `--curve-clients-dir`, and each request's key is checked again, so a key revoked by
SIGHUP fails on its next request with UNAUTHENTICATED). While the server drains, requests are still
read and answered (UNAVAILABLE for new Resets and Acts), never left unanswered.
"""

from __future__ import annotations

import logging
import os
import select
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import msgpack
import zmq

from palm_client import wire
from palm_client.errors import (Internal, InvalidArgument, PolicyError, ResourceExhausted, Unauthenticated,
                                clipped, shown)
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_server import handover
from palm_server.auth import Authenticator
from palm_server.core import PolicyCore

log = logging.getLogger("palm_server")

REQUESTS = {"GetMetadata": pb.GetMetadataRequest, "Reset": pb.ResetRequest, "Act": pb.ActRequest,
            "EndEpisode": pb.EndEpisodeRequest, "Health": pb.GetMetadataRequest, "GetLoad": pb.GetLoadRequest,
            "ExportEpisode": pb.ExportEpisodeRequest, "ImportEpisode": pb.EpisodeExport}
_TOP_KEYS = {"method", "request_id", "params", "token"}
MAX_FRAMES = 4                 # identity, an optional REQ delimiter, payload (and one spare)
MAX_ENVELOPE_FRAME_BYTES = 256
IDLE_CHECK_MS = 200  # the I/O thread looks at the socket this often even when nothing woke it


def raw_images_only(params: dict) -> bool:
    """Whether an Act's images are all RAW (or it has none: the core answers it an error at once)."""
    images = (params.get("observation") or {}).get("images") or []
    return all(isinstance(rec, dict) and rec.get("encoding", "RAW") == "RAW" for rec in images)


class ZmqTransport:
    def __init__(self, core: PolicyCore, host: str, port: int, max_message_bytes: int, decode_threads: int = 4,
                 auth: Authenticator | None = None, curve_secret_key: str | None = None):
        self.core = core
        self.auth = auth or Authenticator()
        self._pool = ThreadPoolExecutor(max_workers=decode_threads, thread_name_prefix="palm-zmq-decode")
        self.max_message_bytes = max_message_bytes
        self.curve = curve_secret_key is not None
        self._zap = None
        # CURVE needs its own context: the ZAP handler serves a whole context
        self.ctx = zmq.Context() if self.curve else zmq.Context.instance()
        self.sock = self.ctx.socket(zmq.ROUTER)
        if self.curve:
            self._start_curve(curve_secret_key)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.ROUTER_HANDOVER, 1)
        # a hard cap well above the polite one: bigger messages drop the peer instead of eating memory
        self.sock.setsockopt(zmq.MAXMSGSIZE, 4 * max_message_bytes)
        if port == 0:
            self.port = self.sock.bind_to_random_port(f"tcp://{host}")
        else:
            self.sock.bind(f"tcp://{host}:{port}")
            self.port = port
        self._sock_lock = threading.Lock()  # every use of self.sock, from any thread, holds it
        self._closed = False                # under _sock_lock: the socket is closed, late answers are dropped
        self._wake_r, self._wake_w = os.pipe()  # a byte on it: look at the socket now (stop(), or a send saw input)
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._pending = 0
        self._pending_lock = threading.Lock()
        self._accepting = True
        self._running = True
        self.serving = False
        self._thread = threading.Thread(target=self._loop, name="palm-zmq", daemon=True)

    def _start_curve(self, secret_key_file: str) -> None:
        import zmq.auth
        from zmq.auth.thread import ThreadAuthenticator

        public, secret = zmq.auth.load_certificate(secret_key_file)
        if secret is None:
            raise ValueError(f"curve_secret_key: {secret_key_file} holds no secret key (pass the .key_secret file)")
        self._zap = ThreadAuthenticator(self.ctx)
        self._zap.start()
        self._configure_zap()
        self.auth.on_reload.append(self._configure_zap)
        self.sock.curve_secretkey = secret
        self.sock.curve_publickey = public
        self.sock.curve_server = True

    def _configure_zap(self) -> None:
        import zmq.auth

        location = self.auth.curve_clients_dir or zmq.auth.CURVE_ALLOW_ANY
        self._zap.configure_curve(domain="*", location=location)

    def start(self) -> None:
        self._thread.start()

    def idle(self) -> bool:
        with self._pending_lock:
            return self._pending == 0

    def stop(self, grace: float) -> None:
        """Stop reading requests, send the answers still owed (up to `grace` s), close the socket."""
        self.serving = False
        self._accepting = False
        end = time.monotonic() + grace
        while time.monotonic() < end:
            with self._pending_lock:
                if self._pending == 0:
                    break
            time.sleep(0.01)
        self._running = False
        with self._sock_lock:
            self._wake()
        self._thread.join(grace + 1)
        self._pool.shutdown(wait=False)
        if not self._thread.is_alive():  # the loop closes them on its way out; this covers one that never started
            self._close_socket()
        if self._zap is not None:
            self.auth.on_reload.remove(self._configure_zap)
            self._zap.stop()
            self.ctx.term()

    # ------------------------------------------------------------ the I/O thread
    def _loop(self) -> None:
        waiter = select.poll()
        with self._sock_lock:
            fd = self.sock.getsockopt(zmq.FD)
        waiter.register(fd, select.POLLIN)
        waiter.register(self._wake_r, select.POLLIN)
        try:
            while self._running:
                waiter.poll(IDLE_CHECK_MS)
                self._drain_wake_pipe()
                while self._running and self._accepting:  # every waiting request (the edge may hide several)
                    with self._sock_lock:
                        if self._closed:
                            return
                        try:
                            frames = self.sock.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                    self._handle(frames)
        finally:
            self._close_socket()

    def _drain_wake_pipe(self) -> None:
        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:  # empty
            pass

    def _wake(self) -> None:
        """Make the I/O thread look at the socket now. The caller holds _sock_lock: the pipe closes with the socket."""
        if self._closed:
            return
        try:
            os.write(self._wake_w, b"w")
        except BlockingIOError:  # full: a wake-up is already pending
            pass

    def _close_socket(self) -> None:
        """Close the ROUTER and the wake-up pipe, once (the loop's last act, or stop() for a loop that never ran)."""
        with self._sock_lock:
            if not self._closed:
                self._closed = True
                self.sock.close(0)
                os.close(self._wake_r)
                os.close(self._wake_w)

    def _send(self, frames: list) -> None:
        """Send one answer on the ROUTER from whichever thread has it."""
        with self._sock_lock:
            if self._closed:  # the transport was closed under a late answer: nobody to send it to
                log.warning("event=zmq_answer_dropped reason=closed")
                return
            try:
                self.sock.send_multipart(frames, zmq.NOBLOCK, copy=False)
            except zmq.ZMQError as exc:  # the peer is gone: nothing to answer
                log.warning("event=zmq_send_failed error=%r", exc)
            if self.sock.getsockopt(zmq.EVENTS) & zmq.POLLIN:  # the send may have taken ZMQ_FD's edge
                self._wake()

    def _reply(self, envelope: list[bytes], request_id, result: dict | None = None,
               error: PolicyError | None = None) -> None:
        body = {"request_id": request_id}
        if error is not None:
            body["error"] = {"code": error.code, "message": error.message}
        else:
            body["result"] = result
        self._send([*envelope, msgpack.packb(body, use_bin_type=True)])

    def _handle(self, frames: list[zmq.Frame]) -> None:
        received = time.perf_counter()
        request_id, method, episode_id = None, "?", "-"
        envelope = [f.bytes for f in frames[:-1]]
        try:
            if len(frames) > MAX_FRAMES or any(len(f) > MAX_ENVELOPE_FRAME_BYTES for f in envelope):
                envelope = envelope[:1]  # the sender's identity only: nothing of the message is echoed
                raise InvalidArgument(f"message: expected at most {MAX_FRAMES} frames with envelope frames of at "
                                      f"most {MAX_ENVELOPE_FRAME_BYTES} bytes, got {len(frames)} frames "
                                      f"({sum(len(f) for f in frames)} bytes); send one msgpack frame")
            payload = frames[-1].bytes
            if len(payload) > self.max_message_bytes:
                raise ResourceExhausted(f"message: {len(payload)} bytes exceeds the cap of {self.max_message_bytes} "
                                        "(--max-message-bytes)")
            try:
                msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
            except Exception as exc:  # noqa: BLE001 - any garbage gets the same precise answer
                raise InvalidArgument(f"message: not a msgpack map ({type(exc).__name__}: {shown(str(exc))}); expected "
                                      '{"method", "request_id", "params"}') from None
            if not isinstance(msg, dict):
                raise InvalidArgument(f'message: expected a msgpack map {{"method", "request_id", "params"}}, '
                                      f"got {type(msg).__name__}")
            request_id = msg.get("request_id")
            if (not isinstance(request_id, (int, str, type(None))) or isinstance(request_id, bool)
                    or (isinstance(request_id, str) and len(request_id) > 128)
                    or (isinstance(request_id, int) and not -2**63 <= request_id < 2**64)):
                request_id = None
                raise InvalidArgument("request_id: expected an int (64-bit) or a string of at most 128 characters")
            extra = set(msg) - _TOP_KEYS
            if extra:
                raise InvalidArgument(f"message.{clipped(sorted(map(str, extra))[0])}: unknown key; expected only "
                                      f"{sorted(_TOP_KEYS)}")
            method = msg.get("method")
            if not isinstance(method, str) or method not in REQUESTS:
                method_shown, method = shown(method), "?"
                raise InvalidArgument(f"method: expected one of {list(REQUESTS)}, got {method_shown}")
            params = wire.normalize(msg.get("params") or {}, REQUESTS[method].DESCRIPTOR, "params")
            episode_id = params.get("episode_id") or "-"
            self.core.metrics.requests.labels(method, "zmq").inc()
            credential = None
            if method != "Health":  # the health check stays open, as on gRPC
                if self.curve and not self.auth.curve_allowed(frames[-1].get("User-Id")):
                    raise Unauthenticated("curve: this client's CURVE key is no longer allowed (revoked)")
                credential = self.auth.credential(msg.get("token"))
        except PolicyError as err:
            self.core.record_error(method, err, episode_id)
            self._reply(envelope, request_id, error=err)
            return
        with self._pending_lock:
            self._pending += 1
        if method == "Act" and raw_images_only(params):  # nothing to decode: no hand-off to a decode thread
            self._serve(envelope, request_id, method, params, received, credential)
        else:
            self._pool.submit(self._serve, envelope, request_id, method, params, received, credential)

    def _serve(self, envelope: list[bytes], request_id, method: str, params: dict, received: float,
               credential: str | None) -> None:
        """On a decode thread: hand the request to the core; the answer is sent when it is ready."""
        try:
            fut = self._dispatch(method, params, received, credential)
        except Exception as exc:  # noqa: BLE001 - every request gets an answer
            fut = Future()
            fut.set_exception(Internal(f"{method}: {exc!r}"))
        fut.add_done_callback(lambda f: self._answer(envelope, request_id, f))

    def _dispatch(self, method: str, params: dict, received: float, credential: str | None) -> Future:
        if method == "Act":
            return self.core.act(params, received=received, credential=credential)
        if method == "Reset":
            return self.core.reset(params, credential)
        if method == "EndEpisode":
            return self.core.end_episode(params, credential)
        if method in handover.METHODS:
            return handover.serve(self.core, method, params, credential)
        if method == "Health":
            fut: Future = Future()
            fut.set_result({"status": "SERVING" if self.serving and self.core.ready else "NOT_SERVING"})
            return fut
        return self.core.get_metadata(params)

    def _answer(self, envelope: list[bytes], request_id, fut: Future) -> None:
        try:
            exc = fut.exception()
            if exc is None:
                self._reply(envelope, request_id, result=fut.result())
            else:
                err = exc if isinstance(exc, PolicyError) else Internal(repr(exc))
                self._reply(envelope, request_id, error=err)
        finally:
            with self._pending_lock:
                self._pending -= 1
