"""Client transports: one call, `call(method, params, timeout_s) -> result dict`, over gRPC or ZeroMQ.

Both speak the transport-neutral dicts of `palm_client.wire`; server errors come back as the typed
errors of `palm_client.errors`. A transport serializes its calls (a lock): use one client per
thread for concurrency.

Security comes as a `ClientSecurity` (palm_client.security): a token is sent with every call (gRPC
metadata `authorization: Bearer T`; ZeroMQ: the message's `token` key); gRPC speaks TLS when
`tls_ca` is set (mutual TLS with `tls_cert`/`tls_key`); ZeroMQ speaks CURVE when
`curve_server_key` is set, and a key the server refuses is UNAUTHENTICATED at once (the socket
monitor reports the failed handshake) instead of a timeout.
"""

from __future__ import annotations

import itertools
import threading
import time
from urllib.parse import urlparse

import grpc
import msgpack
import zmq

from palm_client import errors, wire
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_client.proto.palm.v1 import policy_pb2_grpc as pb_grpc
from palm_client.security import ClientSecurity

_REQUESTS = {"GetMetadata": pb.GetMetadataRequest, "Reset": pb.ResetRequest, "Act": pb.ActRequest,
             "EndEpisode": pb.EndEpisodeRequest, "GetLoad": pb.GetLoadRequest,
             "ExportEpisode": pb.ExportEpisodeRequest, "ImportEpisode": pb.EpisodeExport}
REPLICA_HEADER = "x-palm-replica"  # names the replica that holds an episode: Envoy routes on it
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
MAX_SPIN_US = 100_000  # the longest tight poll a client may ask for (a busy core per call)
_HEALTH_STATUS = {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}


def _grpc_error(exc: grpc.RpcError) -> errors.PolicyError:
    """The typed error for a failed gRPC call. This client never cancels a call itself (a slow call
    ends as DEADLINE_EXCEEDED), so CANCELLED means the server dropped it, as a server that stops does
    with a call that arrived as it shut down: UNAVAILABLE, which the client retries with the same seq."""
    code = exc.code()
    name = code.name if code else "UNKNOWN"
    details = exc.details() or str(code)
    if name == "CANCELLED":
        return errors.Unavailable(f"server cancelled the call (shutting down?): {details}")
    return errors.from_code(name, details)


def parse_url(url: str) -> tuple[str, str, int]:
    """"grpc://host:port" or "zmq://host:port" -> (scheme, host, port)."""
    u = urlparse(url)
    if u.scheme not in ("grpc", "zmq") or not u.hostname or not u.port:
        raise ValueError(f"url: expected grpc://HOST:PORT or zmq://HOST:PORT, got {url!r}")
    return u.scheme, u.hostname, u.port


class GrpcClientTransport:
    def __init__(self, host: str, port: int, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 security: ClientSecurity | None = None):
        security = security or ClientSecurity()
        self.target = f"{host}:{port}"
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes)]
        if security.tls_server_name:
            options.append(("grpc.ssl_target_name_override", security.tls_server_name))
        creds = security.grpc_credentials()
        self.channel = (grpc.secure_channel(self.target, creds, options=options) if creds
                        else grpc.insecure_channel(self.target, options=options))
        self.stub = pb_grpc.PolicyServiceStub(self.channel)
        self.metadata = (("authorization", f"Bearer {security.token}"),) if security.token else None
        self._lock = threading.Lock()

    def call(self, method: str, params: dict, timeout_s: float | None, route: str | None = None) -> dict:
        """`route`: the replica that holds the episode, sent as `x-palm-replica` (a front routes on it)."""
        request = wire.from_dict(params, _REQUESTS[method])
        metadata = self.metadata if not route else (*(self.metadata or ()), (REPLICA_HEADER, route))
        with self._lock:
            try:
                reply = getattr(self.stub, method)(request, timeout=timeout_s, metadata=metadata)
            except grpc.RpcError as exc:
                raise _grpc_error(exc) from None
        return wire.to_dict(reply)

    def health(self, timeout_s: float | None = 2.0) -> str:
        """The standard grpc.health.v1 Check of the whole server ("SERVING", "NOT_SERVING", ...).

        Hand-coded (an empty request; the reply is field 1, a varint enum) so the client needs no
        grpcio-health-checking."""
        check = self.channel.unary_unary("/grpc.health.v1.Health/Check", request_serializer=lambda _: b"",
                                         response_deserializer=bytes)
        try:
            reply = check(None, timeout=timeout_s)
        except grpc.RpcError as exc:
            raise _grpc_error(exc) from None
        status = reply[1] if len(reply) >= 2 and reply[0] == 0x08 else 0
        return _HEALTH_STATUS.get(status, str(status))

    def close(self) -> None:
        self.channel.close()


class ZmqClientTransport:
    """A DEALER socket; replies are matched by request_id, so a late answer to a timed-out call is skipped."""

    def __init__(self, host: str, port: int, security: ClientSecurity | None = None, spin_us: int = 0):
        """`spin_us` > 0: wait for an answer by polling tightly from `spin_us` before the expected answer
        time (a running mean of this method's last round trips) until `spin_us` after it, instead of
        sleeping in the kernel the whole time: the wake-up after a long sleep is saved, at the cost of
        a busy core for up to 2 x `spin_us` per call. 0 (the default): always sleep."""
        if not 0 <= spin_us <= MAX_SPIN_US:
            raise ValueError(f"spin_us: expected 0 to {MAX_SPIN_US} microseconds, got {spin_us}")
        self.endpoint = f"tcp://{host}:{port}"
        self.spin_s = spin_us / 1e6
        self._expected_s: dict[str, float] = {}  # method -> running mean of its round trips
        self.security = security or ClientSecurity()
        self.ctx = zmq.Context.instance()
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._monitor = None
        self._connect()

    def _connect(self) -> None:
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        keys = self.security.curve_keys()
        if keys is not None:
            server_public, public, secret = keys
            self.sock.curve_serverkey, self.sock.curve_publickey, self.sock.curve_secretkey = server_public, public, secret
            self._monitor = self.sock.get_monitor_socket(
                zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
                | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)
        self.sock.connect(self.endpoint)
        self._poller = zmq.Poller()  # built once: the answer's wait is on every call's path
        self._poller.register(self.sock, zmq.POLLIN)
        if self._monitor is not None:
            self._poller.register(self._monitor, zmq.POLLIN)

    def _check_handshake(self) -> None:
        """Raise Unauthenticated if the CURVE handshake was refused (the server does not allow this key)."""
        from zmq.utils.monitor import recv_monitor_message

        while self._monitor is not None and self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)
            if event["event"] == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                raise errors.Unauthenticated(f"curve: {self.endpoint} refused this client's CURVE key "
                                             "(not on its allow-list, or revoked)")
            raise errors.Unavailable(f"curve: the CURVE handshake with {self.endpoint} failed (wrong server key?)")

    def send_raw(self, payload: bytes, timeout_s: float | None) -> dict:
        """Send one frame as it is and return the decoded reply map (tests, other tools)."""
        with self._lock:
            self.sock.send(payload)
            return self._recv(None, timeout_s)

    def _spin_until_ready(self, sent: float, expected_s: float, end: float | None) -> None:
        """Sleep until `spin_s` before the expected answer, then poll without sleeping until `spin_s` after it."""
        sleep_s = expected_s - self.spin_s - (time.monotonic() - sent)
        if sleep_s > 0 and self.sock.poll(int(sleep_s * 1000)):
            return
        stop = sent + expected_s + self.spin_s
        if end is not None:
            stop = min(stop, end)
        while time.monotonic() < stop:
            if self.sock.poll(0):
                return

    def _recv(self, request_id, timeout_s: float | None, method: str | None = None, sent: float | None = None) -> dict:
        end = None if timeout_s is None else time.monotonic() + timeout_s
        expected = self._expected_s.get(method) if self.spin_s and method else None
        if expected is not None and self._monitor is None:
            self._spin_until_ready(sent, expected, end)
        while True:
            left = None if end is None else max(0.0, end - time.monotonic())
            ready = dict(self._poller.poll(None if left is None else int(left * 1000)))
            if self._monitor is not None and self._monitor in ready:
                self._check_handshake()
                continue
            if self.sock not in ready:
                raise errors.DeadlineExceeded(f"no reply from {self.endpoint} within {timeout_s} s")
            reply = msgpack.unpackb(self.sock.recv(), raw=False)
            # request_id None: the server could not read the request far enough to see its id
            if request_id is None or reply.get("request_id") in (request_id, None):
                return reply

    def call(self, method: str, params: dict, timeout_s: float | None, route: str | None = None) -> dict:
        """`route` is for an L7 front; ZeroMQ has none (its clients use the pool), so it is not sent."""
        request_id = next(self._ids)
        message = {"method": method, "request_id": request_id, "params": params}
        if self.security.token and method != "Health":
            message["token"] = self.security.token
        payload = msgpack.packb(message, use_bin_type=True)
        with self._lock:
            sent = time.monotonic()
            try:
                self.sock.send(payload, zmq.NOBLOCK)
            except zmq.Again:
                # no peer to queue for: with CURVE that is often a refused handshake, which the monitor says
                if self._monitor is not None and self._monitor.poll(min(1000, int(1000 * (timeout_s or 1)))):
                    self._check_handshake()
                raise errors.Unavailable(f"{self.endpoint}: the send queue is full (server unreachable?)") from None
            reply = self._recv(request_id, timeout_s, method, sent)
            if self.spin_s:
                took = time.monotonic() - sent
                last = self._expected_s.get(method)
                self._expected_s[method] = took if last is None else 0.8 * last + 0.2 * took
        if "error" in reply:
            err = reply["error"]
            raise errors.from_code(err.get("code", "UNKNOWN"), err.get("message", ""))
        if "result" not in reply:
            raise errors.ProtocolError(f"{self.endpoint}: reply has neither result nor error: {list(reply)}")
        return reply["result"]

    def health(self, timeout_s: float | None = 2.0) -> str:
        return self.call("Health", {}, timeout_s)["status"]

    def close(self) -> None:
        if self._monitor is not None:
            self.sock.disable_monitor()
            self._monitor.close(0)
        self.sock.close(0)


def connect_transport(url: str, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                      security: ClientSecurity | None = None, spin_us: int = 0):
    """`spin_us`: ZeroMQ only, see ZmqClientTransport (a gRPC URL with spin_us > 0 is a ValueError)."""
    scheme, host, port = parse_url(url)
    security = security or ClientSecurity()
    security.check_for(scheme)
    if scheme == "grpc":
        if spin_us:
            raise ValueError("spin_us: polling tightly for the answer is for zmq:// URLs only")
        return GrpcClientTransport(host, port, max_message_bytes, security)
    return ZmqClientTransport(host, port, security, spin_us)
