"""A gRPC call the server drops (CANCELLED, as a stopping server does with a call that arrived as it
shut down) reaches the caller as UNAVAILABLE, the retryable code; the other codes keep their type."""

from concurrent import futures

import grpc
import pytest

from palm_client import errors
from palm_client.transport import GrpcClientTransport


@pytest.fixture()
def aborting_server():
    """A real gRPC server on loopback whose every call ends with the status code named in `codes[0]`."""
    codes = [grpc.StatusCode.CANCELLED]

    def handler(request, context):
        context.abort(codes[0], "dropped by the test server")

    generic = grpc.method_handlers_generic_handler(
        "palm.v1.PolicyService",
        {"Act": grpc.unary_unary_rpc_method_handler(handler, request_deserializer=bytes, response_serializer=bytes)},
    )
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    server.add_generic_rpc_handlers((generic,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        yield port, codes
    finally:
        server.stop(0).wait()


def test_a_call_the_server_cancels_is_unavailable_and_other_codes_keep_their_type(aborting_server):
    port, codes = aborting_server
    transport = GrpcClientTransport("127.0.0.1", port)
    try:
        with pytest.raises(errors.Unavailable, match="server cancelled the call"):
            transport.call("Act", {"episode_id": "e", "seq": 0}, timeout_s=5.0)
        codes[0] = grpc.StatusCode.INVALID_ARGUMENT
        with pytest.raises(errors.InvalidArgument, match="dropped by the test server"):
            transport.call("Act", {"episode_id": "e", "seq": 0}, timeout_s=5.0)
    finally:
        transport.close()
