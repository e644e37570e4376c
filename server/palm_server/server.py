"""`PolicyServer`: the service core behind its transports, started and stopped as one."""

from __future__ import annotations

import logging
import re
import socket
import threading
import time

from palm_server.auth import Authenticator
from palm_server.config import ServerConfig
from palm_server.core import PolicyCore
from palm_server.metrics import ServerMetrics

log = logging.getLogger("palm_server")


class PolicyServer:
    """Serve `policy` (any object with the `palm.policy` API) on the transports `config` turns on.

    `start()` binds every transport (health NOT_SERVING), warms the model up, then reports SERVING.
    Bound ports are in `grpc_port`, `zmq_port`, `ws_port`, `metrics_port` (useful with port 0).
    `stop()` reports NOT_SERVING, answers new Resets and Acts UNAVAILABLE on every transport while the
    accepted ones finish, then closes the transports and stops the model worker.
    `auth` checks every call's token (README "Security"); `reload_auth()` re-reads tokens and CURVE keys.
    """

    def __init__(self, policy, config: ServerConfig | None = None):
        self.config = config or ServerConfig()
        self.metrics = ServerMetrics()
        self.core = PolicyCore(policy, self.config, self.metrics)
        self.auth = Authenticator(self.config.auth_token_file, self.config.curve_clients_dir)
        self.grpc = self.zmq = self.ws = None
        self.replica_id = ""
        self.grpc_port = self.zmq_port = self.ws_port = self.metrics_port = 0
        self._stopped = threading.Event()

    @property
    def urls(self) -> dict[str, str]:
        host, c = self.config.host, self.config
        out = {}
        if self.grpc:
            out["grpc"] = f"grpc://{host}:{self.grpc_port}"  # TLS or not is the client's tls_ca option
        if self.zmq:
            out["zmq"] = f"zmq://{host}:{self.zmq_port}"
        if self.ws:
            out["ws"] = f"{'wss' if c.tls_cert else 'ws'}://{host}:{self.ws_port}"
        return out

    def start(self, warmup: bool = True) -> "PolicyServer":
        c = self.config
        try:
            if c.grpc_port != 0:
                from palm_server.grpc_transport import GrpcTransport

                self.grpc = self._bind("grpc_port", c.grpc_port, lambda port: GrpcTransport(
                    self.core, c.host, port, c.grpc_workers, c.max_message_bytes, self.auth, c))
                self.grpc.start()
                self.grpc_port = self.grpc.port
            if c.zmq_port != 0:
                from palm_server.zmq_transport import ZmqTransport

                self.zmq = self._bind("zmq_port", c.zmq_port, lambda port: ZmqTransport(
                    self.core, c.host, port, c.max_message_bytes, auth=self.auth, curve_secret_key=c.curve_secret_key))
                self.zmq.start()
                self.zmq_port = self.zmq.port
            if c.ws_port != 0:
                from palm_server.ws_transport import WsTransport

                self.ws = self._bind("ws_port", c.ws_port, lambda port: WsTransport(
                    self.core, c.host, port, c.max_message_bytes, self.auth, c))
                self.ws.start()
                self.ws_port = self.ws.port
            if c.metrics_port != 0:
                self.metrics_port = self._bind("metrics_port", c.metrics_port,
                                               lambda port: self.metrics.serve(c.host, port))
        except BaseException:
            self.stop(grace=0)
            raise
        self.replica_id = c.replica_id or default_replica_id(self.grpc_port or self.zmq_port or self.ws_port)
        self.core.set_replica_id(self.replica_id)
        log.info("event=listening replica=%s %s metrics_port=%s", self.replica_id,
                 " ".join(f"{k}={v}" for k, v in self.urls.items()), self.metrics_port or "off")
        self._log_security()
        if warmup:
            self.warmup()
        return self

    def _bind(self, field: str, port: int, make):
        """Build one transport on `port` (-1: any free port); a bind failure names the option."""
        try:
            return make(0 if port == -1 else port)
        except Exception as exc:  # grpc raises RuntimeError, pyzmq ZMQError, the others OSError
            raise OSError(f"{field}: could not listen on {self.config.host}:{port} ({exc}); "
                          f"pick another --{field.replace('_', '-')} or 0 to turn it off") from exc

    def _log_security(self) -> None:
        c = self.config
        log.info("event=security tokens=%s tls=%s mtls=%s curve=%s curve_clients=%s reflection=%s",
                 "on" if self.auth.enabled else "off", "on" if c.tls_cert else "off",
                 "on" if c.tls_client_ca else "off", "on" if c.curve_secret_key else "off",
                 "allow-list" if c.curve_clients_dir else "any", "on" if c.reflection_on else "off")
        gaps = c.exposure_gaps()
        if gaps:
            log.warning("event=insecure host=%s is not loopback and %s (--insecure)", c.host, "; ".join(gaps))

    def reload_auth(self) -> None:
        """Re-read the token file and the CURVE allow-list (palm-serve does this on SIGHUP)."""
        self.auth.reload()

    def warmup(self) -> None:
        """Warm the model up, then report SERVING (gRPC health and the ZeroMQ Health call)."""
        self.core.warmup()
        if self.grpc:
            self.grpc.set_serving(True)
        if self.zmq:
            self.zmq.serving = True
        log.info("event=serving %s", " ".join(self.urls.values()))

    def drain(self) -> None:
        """Open no new episodes here (routers see NOT_SERVING on the placement health name); serve the
        open ones. `drained()` turns true once they have all ended or expired."""
        self.core.drain()
        if self.grpc:
            self.grpc.set_placement(False)

    def drained(self) -> bool:
        return self.core.drained()

    def stop(self, grace: float = 5.0) -> None:
        """NOT_SERVING, then new Resets and Acts are UNAVAILABLE on every transport while the
        accepted requests finish (up to `grace` s); then close the transports and stop the worker."""
        if self._stopped.is_set():
            return
        self.core.begin_shutdown()
        if self.grpc is not None:
            self.grpc.set_serving(False)
        if self.zmq is not None:
            self.zmq.serving = False
        self._finish_accepted(grace)
        for t in (self.grpc, self.zmq, self.ws):
            if t is not None:
                t.stop(min(grace, 1.0))
        self.core.close(timeout=grace + 5)
        self.metrics.close()
        self._stopped.set()
        log.info("event=stopped")

    def _finish_accepted(self, grace: float, settle_s: float = 0.2) -> None:
        """Wait until nothing is in flight on any transport for `settle_s` (calls that were on the way
        when the shutdown began get their UNAVAILABLE answer from a live server), or `grace` passes."""
        end = time.monotonic() + grace
        quiet_since = None
        while time.monotonic() < end:
            idle = self.core.busy() == 0 and all(t is None or t.idle() for t in (self.grpc, self.zmq))
            now = time.monotonic()
            if not idle:
                quiet_since = None
            elif quiet_since is None:
                quiet_since = now
            elif now - quiet_since >= settle_s:
                return
            time.sleep(0.01)

    def wait(self, timeout: float | None = None) -> bool:
        return self._stopped.wait(timeout)

    def __enter__(self) -> "PolicyServer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop(grace=1.0)


def default_replica_id(port: int) -> str:
    """HOST-PORT, with the host name's characters outside [A-Za-z0-9_-] (its dots) made dashes."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:48] or "palm"
    return f"{host}-{port}"
