"""Property-based fuzzing of both decoders (gRPC protobuf, ZeroMQ msgpack) against a real palm-serve.

hypothesis builds requests: valid Acts with one or more fields replaced by arbitrary values, byte
strings, flipped bytes of valid messages, and arbitrary msgpack trees. The budget is fixed and
derandomized (the same cases on every run; FUZZ_CASES each). Every reply must be a clean error
(never INTERNAL or UNKNOWN) or an OK with finite actions, within the call's timeout (no hang), and
the server process's memory afterwards must be within FUZZ_RSS_MB of before.
"""

import os

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from palm_client import PolicyClient, errors
from palm_client.serve_process import ServeProcess

FUZZ_CASES = int(os.environ.get("PALM_FUZZ_CASES", "250"))
FUZZ_RSS_MB = 40
CLEAN_CODES = {"INVALID_ARGUMENT", "NOT_FOUND", "FAILED_PRECONDITION", "RESOURCE_EXHAUSTED", "UNAUTHENTICATED",
               "DEADLINE_EXCEEDED"}
FUZZ = settings(max_examples=FUZZ_CASES, derandomize=True, deadline=None, database=None,
                suppress_health_check=list(HealthCheck))


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        line = next(ln for ln in f if ln.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


@pytest.fixture(scope="module")
def served():
    args = ["--preset", "tiny", "--random-init", "--max-message-bytes", "400000", "--max-episodes", "8",
            "--log-level", "error"]
    with ServeProcess(args, env={"OMP_NUM_THREADS": "1"}) as srv:
        grpc_c = PolicyClient.connect(srv.urls["grpc"], timeout_s=15.0, retries=0)
        zmq_c = PolicyClient.connect(srv.urls["zmq"], timeout_s=15.0, retries=0)
        yield srv, grpc_c, zmq_c
        grpc_c.close()
        zmq_c.close()


# ------------------------------------------------------------------ strategies
scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(allow_nan=True),
                    st.text(max_size=40), st.binary(max_size=64))
trees = st.recursive(scalars, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                     st.dictionaries(st.text(max_size=12), kids, max_size=4)),
                     max_leaves=12)
PATHS = [("episode_id",), ("seq",), ("deadline_ms",), ("observation",), ("observation", "state"),
         ("observation", "state", "dtype"), ("observation", "state", "shape"), ("observation", "state", "data"),
         ("observation", "images"), ("observation", "images", 0, "camera"), ("observation", "images", 0, "encoding"),
         ("observation", "images", 0, "height"), ("observation", "images", 0, "width"),
         ("observation", "images", 0, "channels"), ("observation", "images", 0, "dtype"),
         ("observation", "images", 0, "data"), ("observation", "images", 1, "data")]
# values that fit the proto's types (gRPC can only carry those)
typed = {"episode_id": st.text(max_size=200), "seq": st.integers(0, 2**64 - 1), "deadline_ms": st.integers(0, 2**32 - 1),
         "dtype": st.sampled_from(["float32", "float64", "uint8", "int64", "bool", "complex64", "object", ""]),
         "shape": st.lists(st.integers(-2**63, 2**63 - 1), max_size=10), "data": st.binary(max_size=2000),
         "camera": st.text(max_size=20), "encoding": st.sampled_from(["RAW", "JPEG", "PNG", "IMAGE_ENCODING_UNSPECIFIED"]),
         "height": st.integers(0, 2**32 - 1), "width": st.integers(0, 2**32 - 1), "channels": st.integers(0, 2**32 - 1)}
edits = st.lists(st.tuples(st.sampled_from(PATHS), st.data()), min_size=1, max_size=3)


def _valid(client, episode_id, seq, rng):
    images = {name: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for name, (h, w) in client.cameras.items()}
    state = rng.normal(0, 0.1, 7).astype(np.float32)
    return {"episode_id": episode_id, "seq": seq, "observation": client.encode_observation(images, state)}


def _set(req, path, value):
    node = req
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _check_reply(result: dict | None, err: errors.PolicyError | None):
    if err is not None:
        assert err.code in CLEAN_CODES, f"{err.code}: {err.message[:300]}"
        assert len(err.message) <= 1100
        return
    actions = np.frombuffer(result["actions"]["data"], np.float32)
    assert np.isfinite(actions).all()


def _call(client, method, params):
    try:
        return client.transport.call(method, params, 15.0), None
    except errors.PolicyError as exc:
        if exc.code == "DEADLINE_EXCEEDED" and not exc.message.startswith("deadline_ms:"):
            raise AssertionError(f"the server hung on a fuzzed {method}: {exc}") from exc
        return None, exc  # the request's own deadline_ms (0 is a fair fuzz value) is a clean answer


def _run(served, transport, draw_edits, typed_only):
    _, grpc_c, zmq_c = served
    client = grpc_c if transport == "grpc" else zmq_c
    ep = client.reset("fuzz the decoder")
    rng = np.random.default_rng(0)
    req = _valid(client, ep.episode_id, 0, rng)
    for path, data in draw_edits:
        leaf = path[-1] if isinstance(path[-1], str) else "data"
        strategy = typed.get(leaf) if typed_only else st.one_of(trees, typed.get(leaf, trees))
        if strategy is None:  # a message-valued field: only ZeroMQ can carry a wrong type
            continue
        try:
            _set(req, path, data.draw(strategy))
        except (KeyError, IndexError, TypeError):
            pass
    if typed_only:
        from palm_client import wire
        from palm_client.proto.palm.v1 import policy_pb2 as pb
        try:
            wire.from_dict(req, pb.ActRequest)
        except (ValueError, TypeError, KeyError, OverflowError):
            ep.end()
            return  # not representable in protobuf: the raw-bytes cases cover malformed messages
    _check_reply(*_call(client, "Act", req))
    ep.end()


def test_fuzz_both_decoders(served):
    srv, grpc_c, zmq_c = served
    for _ in range(3):  # steady state first: warm caches and pools
        for c in (grpc_c, zmq_c):
            e = c.reset("warm up the fuzz server")
            e.act(*(lambda r: ({n: r.integers(0, 256, (h, w, 3), dtype=np.uint8) for n, (h, w) in c.cameras.items()},
                               np.zeros(7, np.float32)))(np.random.default_rng(1)))
            e.end()
    before = rss_mb(srv.pid)

    @FUZZ
    @given(edits)
    def grpc_fields(draw_edits):
        _run(served, "grpc", draw_edits, typed_only=True)

    @FUZZ
    @given(edits)
    def zmq_fields(draw_edits):
        _run(served, "zmq", draw_edits, typed_only=False)

    ctx = zmq.Context.instance()
    raw = ctx.socket(zmq.DEALER)
    raw.setsockopt(zmq.LINGER, 0)
    raw.connect(srv.urls["zmq"].replace("zmq://", "tcp://"))

    @FUZZ
    @given(st.one_of(st.binary(max_size=512), trees.map(lambda t: msgpack.packb(t, use_bin_type=True)),
                     st.builds(lambda m, p: msgpack.packb({"method": m, "request_id": 1, "params": p}),
                               st.sampled_from(["Act", "Reset", "EndEpisode", "GetMetadata", "Health", "x"]), trees)))
    def zmq_bytes(payload):
        raw.send(payload)
        assert raw.poll(15_000), "the server hung on a raw ZeroMQ message"
        reply = msgpack.unpackb(raw.recv(), raw=False)
        if "error" in reply:
            assert reply["error"]["code"] in CLEAN_CODES, reply["error"]

    import grpc

    channel = grpc.insecure_channel(srv.urls["grpc"].removeprefix("grpc://"))
    raw_grpc = {m: channel.unary_unary(f"/palm.v1.PolicyService/{m}", request_serializer=lambda b: b,
                                       response_deserializer=lambda b: b) for m in ("Act", "Reset", "EndEpisode")}

    @FUZZ
    @given(st.sampled_from(sorted(raw_grpc)), st.binary(max_size=512))
    def grpc_bytes(method, payload):
        try:
            raw_grpc[method](payload, timeout=15)
        except grpc.RpcError as exc:
            assert exc.code().name in CLEAN_CODES, (exc.code(), exc.details())

    for case in (grpc_fields, zmq_fields, zmq_bytes, grpc_bytes):
        case()
    raw.close(0)
    channel.close()
    after = rss_mb(srv.pid)
    print(f"fuzz: {4 * FUZZ_CASES} cases, server memory {before:.1f} -> {after:.1f} MB ({after - before:+.1f} MB)")
    assert after - before < FUZZ_RSS_MB, f"server memory grew {after - before:.1f} MB over the fuzz run"
    assert grpc_c.health() == "SERVING"
