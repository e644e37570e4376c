"""gRPC transport: `palm.v1.PolicyService` plus `grpc.health.v1` and server reflection."""

from __future__ import annotations

import time
from concurrent import futures

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from palm_client import wire
from palm_client.errors import DeadlineExceeded, Internal, PolicyError
from palm_client.proto.palm.v1 import policy_pb2 as pb
from palm_client.proto.palm.v1 import policy_pb2_grpc as pb_grpc
from palm_server.core import PolicyCore

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
# Health name a router checks before placing a new episode here: NOT_SERVING while draining
PLACEMENT_HEALTH_NAME = "palm.v1.Placement"


class _Servicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, core: PolicyCore):
        self.core = core

    def _serve(self, method: str, request, context, call, response_cls):
        """Run `call(request_dict, received, deadline)` and answer its result or its error code."""
        received = time.perf_counter()
        self.core.metrics.requests.labels(method, "grpc").inc()
        remaining = context.time_remaining()
        try:
            # The call's own gRPC timeout only bounds the wait here; it does not drop the request, so
            # a client retry with the same seq collects the answer. ActRequest.deadline_ms drops.
            fut = call(wire.to_dict(request), received, None)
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

    def GetMetadata(self, request, context):
        return self._serve("GetMetadata", request, context, lambda r, *_: self.core.get_metadata(r), pb.Metadata)

    def Reset(self, request, context):
        return self._serve("Reset", request, context, lambda r, *_: self.core.reset(r), pb.ResetResponse)

    def Act(self, request, context):
        return self._serve("Act", request, context, self.core.act, pb.ActResponse)

    def EndEpisode(self, request, context):
        return self._serve("EndEpisode", request, context, lambda r, *_: self.core.end_episode(r),
                           pb.EndEpisodeResponse)


class GrpcTransport:
    """A grpc.server bound to host:port (port 0 picks a free one; `port` is the bound one)."""

    def __init__(self, core: PolicyCore, host: str, port: int, workers: int, max_message_bytes: int):
        self.core = core
        self.server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="palm-grpc"),
            options=[("grpc.max_receive_message_length", max_message_bytes),
                     ("grpc.max_send_message_length", max_message_bytes),
                     ("grpc.so_reuseport", 0)])
        pb_grpc.add_PolicyServiceServicer_to_server(_Servicer(core), self.server)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), self.server)
        self.port = self.server.add_insecure_port(f"{host}:{port}")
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

    def stop(self, grace: float) -> None:
        """Refuse new calls, let the ones in flight finish (up to `grace` seconds)."""
        self.set_serving(False)
        self.server.stop(grace).wait()
