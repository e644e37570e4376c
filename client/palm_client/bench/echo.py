"""Bare loopback echo floors: what moving one Act's bytes costs with no server logic at all.

`python -m palm_client.bench.echo` serves four echoes on free loopback ports and prints
`echo: zmq=P grpc=P grpc_aio=P ws=P` once they listen; it exits when its stdin closes (palm-bench starts it as
a subprocess, so the echo has its own interpreter, as palm-serve does):

- ZeroMQ ROUTER that sends every message back to its DEALER;
- gRPC unary `/palm.bench.Echo/Echo`, bytes in, the same bytes out (no protobuf parsing);

Both may be asked to "think" before answering (ZeroMQ: a leading frame with the microseconds;
gRPC: the `think-us` metadata), the way a model step keeps the server busy: on a VM, a client and
a server thread woken after tens of milliseconds of idling pay wake-up latency a tight echo loop
never shows, so `floor + think` is the honest floor for an Act's transport overhead;
- the same gRPC echo served by grpc.aio (an asyncio server): with `hop: 1` metadata either gRPC echo
  thinks on a separate worker thread and answers when that thread is done, as palm-serve's model
  worker does, so `grpc+think+hop` against `grpc-aio+think+hop` compares the sync server (a
  handler thread blocked on the worker's future) with grpc.aio (the event loop awaiting it);
- websocket that greets with an empty msgpack map (openpi's metadata frame) and echoes each frame,
  so openpi's own client can talk to it.

`zmq_echo` and `grpc_echo` time round trips of a prebuilt payload from this process.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from concurrent import futures

import grpc
import msgpack
import zmq

ECHO_METHOD = "/palm.bench.Echo/Echo"


def _identity(b: bytes) -> bytes:
    return b


# ---------------------------------------------------------------- servers (in the subprocess)

def think(us: int) -> None:
    """Be busy for `us` microseconds, ending on time (sleep most of it, spin the rest)."""
    end = time.perf_counter() + us / 1e6
    if us > 2000:
        time.sleep(us / 1e6 - 0.001)
    while time.perf_counter() < end:
        pass


def _serve_zmq(sock) -> None:
    while True:
        try:
            frames = sock.recv_multipart(copy=False)
            if len(frames) == 3:  # [peer, think_us, payload]
                think(int(frames[1].bytes))
                frames = [frames[0], frames[2]]
            sock.send_multipart(frames, copy=False)
        except zmq.ZMQError:
            return


_WORKER = futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="echo-worker")  # the model worker's stand-in
_GRPC_OPTIONS = [("grpc.max_receive_message_length", 64 * 2**20), ("grpc.max_send_message_length", 64 * 2**20)]


def _think_request(context) -> tuple[int, bool]:
    """(microseconds to think, think on the worker thread?) from a gRPC call's metadata."""
    meta = dict(context.invocation_metadata())
    return int(meta.get("think-us") or 0), meta.get("hop") == "1"


def _grpc_echo(request: bytes, context) -> bytes:
    us, hop = _think_request(context)
    if us and hop:
        _WORKER.submit(think, us).result()
    elif us:
        think(us)
    return request


def _serve_grpc_aio(ports: queue.Queue) -> None:
    """The echo on grpc.aio, in this thread's own event loop; puts its port on `ports` once it listens."""
    import asyncio

    async def echo(request: bytes, context) -> bytes:
        us, hop = _think_request(context)
        if us and hop:
            await asyncio.get_running_loop().run_in_executor(_WORKER, think, us)
        elif us:
            think(us)
        return request

    async def main() -> None:
        server = grpc.aio.server(options=_GRPC_OPTIONS)
        handler = grpc.unary_unary_rpc_method_handler(echo, request_deserializer=_identity,
                                                      response_serializer=_identity)
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("palm.bench.Echo", {"Echo": handler}),))
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        ports.put(port)
        await server.wait_for_termination()

    asyncio.run(main())


def serve() -> None:
    from websockets.sync.server import serve as ws_serve

    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.ROUTER)
    sock.setsockopt(zmq.LINGER, 0)
    zmq_port = sock.bind_to_random_port("tcp://127.0.0.1")
    threading.Thread(target=_serve_zmq, args=(sock,), daemon=True).start()

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=16), options=_GRPC_OPTIONS)
    handler = grpc.unary_unary_rpc_method_handler(_grpc_echo, request_deserializer=_identity,
                                                  response_serializer=_identity)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("palm.bench.Echo", {"Echo": handler}),))
    grpc_port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    aio_port: queue.Queue = queue.Queue()
    threading.Thread(target=_serve_grpc_aio, args=(aio_port,), daemon=True).start()
    grpc_aio_port = aio_port.get(timeout=30)

    def ws_echo(conn) -> None:
        conn.send(msgpack.packb({}))
        for message in conn:
            conn.send(message)

    ws = ws_serve(ws_echo, "127.0.0.1", 0, max_size=None, compression=None)
    ws_port = ws.socket.getsockname()[1]
    threading.Thread(target=ws.serve_forever, daemon=True).start()
    print(f"echo: zmq={zmq_port} grpc={grpc_port} grpc_aio={grpc_aio_port} ws={ws_port}", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    ws.shutdown()
    server.stop(0)
    sock.close(0)


# ---------------------------------------------------------------- clients (in palm-bench)

def zmq_echo(port: int, payload: bytes, steps: int, warmup: int, think_ms: float = 0.0) -> list[float]:
    """Round trips (ms) of `payload` through the ROUTER echo with a DEALER, as PolicyClient sends,
    less `think_ms` (the time the echo was asked to think)."""
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(f"tcp://127.0.0.1:{port}")
    out = []
    try:
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            if think_ms:
                sock.send_multipart([str(int(think_ms * 1000)).encode(), payload])
            else:
                sock.send(payload)
            sock.recv()
            if i >= warmup:
                out.append((time.perf_counter() - t0) * 1e3 - think_ms)
    finally:
        sock.close(0)
    return out


def grpc_echo(port: int, payload: bytes, steps: int, warmup: int, think_ms: float = 0.0,
              hop: bool = False) -> list[float]:
    """Round trips (ms) of `payload` through the unary gRPC echo (sync or grpc.aio: the port says),
    less `think_ms`; `hop`: the echo thinks on its worker thread, not in the handler."""
    channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=_GRPC_OPTIONS)
    call = channel.unary_unary(ECHO_METHOD, request_serializer=_identity, response_deserializer=_identity)
    metadata = (("think-us", str(int(think_ms * 1000))),) if think_ms else ()
    metadata = (*metadata, ("hop", "1")) if hop else metadata or None
    out = []
    try:
        for i in range(warmup + steps):
            t0 = time.perf_counter()
            reply = call(payload, timeout=10, metadata=metadata)
            if i >= warmup:
                out.append((time.perf_counter() - t0) * 1e3 - think_ms)
            if reply != payload:
                raise RuntimeError(f"gRPC echo on port {port}: the reply is not the request ({len(reply)} bytes)")
    finally:
        channel.close()
    return out


if __name__ == "__main__":
    serve()
