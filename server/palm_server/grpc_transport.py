"""gRPC transport: `palm.v1.PolicyService` plus `grpc.health.v1` and (optionally) server reflection.

Requests arrive as bytes and are parsed inside the handler, so a malformed message is an ordinary
INVALID_ARGUMENT (counted, one log line) rather than grpcio's INTERNAL "Exception deserializing
request!". With tokens on, every PolicyService call needs the metadata `authorization: Bearer T`;
the health service stays open. `--tls-cert/--tls-key` serve TLS, `--tls-client-ca` mutual TLS.
"""

from __future__ import annotations

import threading
import time
from concurrent import futures
from pathlib import Path

import grpc
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from palm_client import wire
from palm_client.errors import DeadlineExceeded, Internal, InvalidArgument, PolicyError
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_server import handover
from palm_server.auth import Authenticator
from palm_server.config import ServerConfig
from palm_server.core import PolicyCore

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
# Health name a router checks before placing a new episode here: NOT_SERVING while draining
PLACEMENT_HEALTH_NAME = "palm.v1.Placement"
_METHODS = {"GetMetadata": (pb.GetMetadataRequest, pb.Metadata), "Reset": (pb.ResetRequest, pb.ResetResponse),
            "Act": (pb.ActRequest, pb.ActResponse), "EndEpisode": (pb.EndEpisodeRequest, pb.EndEpisodeResponse),
            "GetLoad": (pb.GetLoadRequest, pb.LoadReport),
            "ExportEpisode": (pb.ExportEpisodeRequest, pb.EpisodeExport),
            "ImportEpisode": (pb.EpisodeExport, pb.ImportEpisodeResponse)}
REPLICA_HEADER = "x-palm-replica"  # on every reply: the replica that answered (Envoy routes on it)


def _metadata_value(context, key: str) -> str | None:
    for k, v in context.invocation_metadata() or ():
        if k == key:
            return v
    return None


class _Servicer:
    def __init__(self, core: PolicyCore, auth: Authenticator):
        self.core = core
        self.auth = auth
        self.active = 0  # handlers running now (shutdown waits for them)
        self._lock = threading.Lock()

    def handler(self, method: str):
        request_cls, response_cls = _METHODS[method]

        def handle(raw: bytes, context):
            with self._lock:
                self.active += 1
            try:
                return self._serve(method, raw, context, request_cls, response_cls)
            finally:
                with self._lock:
                    self.active -= 1

        return grpc.unary_unary_rpc_method_handler(handle, request_deserializer=None,
                                                   response_serializer=lambda m: m.SerializeToString())

    def _dispatch(self, method: str, request: dict, received: float, credential: str):
        if method == "Act":
            return self.core.act(request, received, None, credential=credential)
        if method == "Reset":
            return self.core.reset(request, credential)
        if method == "EndEpisode":
            return self.core.end_episode(request, credential)
        if method in handover.METHODS:
            return handover.serve(self.core, method, request, credential)
        return self.core.get_metadata(request)

    def _serve(self, method: str, raw: bytes, context, request_cls, response_cls):
        """Parse, authenticate, run on the core; answer its result or its error code."""
        received = time.perf_counter()
        self.core.metrics.requests.labels(method, "grpc").inc()
        remaining = context.time_remaining()
        context.send_initial_metadata(((REPLICA_HEADER, self.core.replica_id),))
        try:
            try:
                request = request_cls.FromString(raw)
            except (DecodeError, ValueError) as exc:
                err = InvalidArgument(f"message: {len(raw)} bytes are not a valid {request_cls.__name__} "
                                      f"({type(exc).__name__})")
                self.core.record_error(method, err)
                raise err from None
            try:
                credential = self.auth.credential_from_header(_metadata_value(context, "authorization"))
            except PolicyError as err:
                self.core.record_error(method, err)
                raise
            # The call's own gRPC timeout only bounds the wait here; it does not drop the request, so
            # a client retry with the same seq collects the answer. ActRequest.deadline_ms drops.
            fut = self._dispatch(method, wire.to_dict(request), received, credential)
            try:
                result = fut.result(timeout=None if remaining is None else max(remaining, 0.0))
            except futures.TimeoutError:
                raise DeadlineExceeded("the client's deadline passed while the request was served; retry with "
                                       "the same seq to collect the answer") from None
            return wire.from_dict(result, response_cls)
        except PolicyError as err:
            context.abort(getattr(grpc.StatusCode, err.code, grpc.StatusCode.UNKNOWN), err.message)
        except Exception as exc:  # noqa: BLE001 - the client gets INTERNAL, never a dropped stream
            err = Internal(f"{method}: {exc!r}")
            self.core.record_error(method, err)
            context.abort(grpc.StatusCode.INTERNAL, err.message)


def server_credentials(config: ServerConfig) -> grpc.ServerCredentials | None:
    """TLS (or mutual TLS with tls_client_ca) from the config's PEM files; None without tls_cert."""
    if not config.tls_cert:
        return None
    read = lambda p: Path(p).read_bytes()  # noqa: E731
    ca = read(config.tls_client_ca) if config.tls_client_ca else None
    return grpc.ssl_server_credentials([(read(config.tls_key), read(config.tls_cert))], root_certificates=ca,
                                       require_client_auth=ca is not None)


class GrpcTransport:
    """A grpc.server bound to host:port (port 0 picks a free one; `port` is the bound one)."""

    def __init__(self, core: PolicyCore, host: str, port: int, workers: int, max_message_bytes: int,
                 auth: Authenticator | None = None, config: ServerConfig | None = None):
        self.core = core
        config = config or core.config
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="palm-grpc"),
            options=[("grpc.max_receive_message_length", max_message_bytes),
                     ("grpc.max_send_message_length", max_message_bytes),
                     ("grpc.so_reuseport", 0)])
        self.servicer = _Servicer(core, auth or Authenticator())
        self.server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
            SERVICE_NAME, {m: self.servicer.handler(m) for m in _METHODS}),))
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        if config.reflection_on:
            reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME),
                                                self.server)
        creds = server_credentials(config)
        address = f"{host}:{port}"
        self.port = self.server.add_secure_port(address, creds) if creds else self.server.add_insecure_port(address)
        if self.port == 0:
            raise OSError(f"grpc_port: could not bind {host}:{port} (in use?)")
        self.set_serving(False)

    def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            self.health.set(name, status)
        self.set_placement(serving and not self.core.draining)

    def set_placement(self, open_to_new: bool) -> None:
        """SERVING on PLACEMENT_HEALTH_NAME while this replica takes new episodes."""
        status = health_pb2.HealthCheckResponse.SERVING if open_to_new else health_pb2.HealthCheckResponse.NOT_SERVING
        self.health.set(PLACEMENT_HEALTH_NAME, status)

    def start(self) -> None:
        self.server.start()

    def idle(self) -> bool:
        return self.servicer.active == 0

    def stop(self, grace: float) -> None:
        """Refuse new calls, let the ones in flight finish (up to `grace` seconds)."""
        self.set_serving(False)
        self.server.stop(grace).wait()
