"""The ten holes of issue #11, each reproduced on real loopback sockets and shown closed.

1 image bombs, 2 huge state values and non-finite outputs, 3 malformed protobuf over gRPC,
4 echoed client data, 5 ZeroMQ multi-frame messages, 6 tensor shape overflow, 7 the websocket
endpoint, 8 the instruction embedding cache, 9 shutdown, 10 checkpoint paths and sizes.
"""

import json
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import grpc
import msgpack
import numpy as np
import pytest
import zmq
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from palm_client import PolicyClient, codec, errors
from palm_server.testing import running_server
from palm_server.ws_transport import packb, unpackb

INSTRUCTION = "put the pineapple on the white plate"


@pytest.fixture(scope="module")
def srv(policy):
    with running_server(policy, max_message_bytes=8 * 2**20 + 4096) as server:
        yield server


def _act_request(client, ep, seq, make_obs):
    return {"episode_id": ep.episode_id, "seq": seq, "observation": client.encode_observation(*make_obs(seq))}


def _png(height: int, width: int) -> bytes:
    """A valid all-black RGB PNG of any size, streamed (the bomb: small file, huge pixels)."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    z = zlib.compressobj(9)
    row = b"\x00" * (1 + 3 * width)
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


# ------------------------------------------------------------------ 1. decompression bombs
@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_1_image_bomb_is_refused_from_its_header(srv, make_obs, transport):
    with PolicyClient.connect(srv.urls[transport]) as client:
        ep = client.reset(INSTRUCTION)
        bomb = _png(6000, 6000)  # 108 MB of pixels in about 100 KB
        assert len(bomb) < 200_000
        req = _act_request(client, ep, 0, make_obs)
        wrist = next(i for i in req["observation"]["images"] if i["camera"] == "wrist")
        wrist.update(encoding="PNG", data=bomb)  # still declared 128x128
        t0 = time.perf_counter()
        with pytest.raises(errors.InvalidArgument, match=r'images\["wrist"\].data: the PNG header declares 6000x6000'):
            client.transport.call("Act", req, 10.0)
        assert time.perf_counter() - t0 < 1.0  # refused before decoding (decoding takes seconds)
        big_jpeg = codec.encode_image("base", np.zeros((256, 192, 3), np.uint8), "JPEG")["data"]
        base = next(i for i in req["observation"]["images"] if i["camera"] == "base")
        base.update(encoding="JPEG", data=big_jpeg)
        wrist.update(encoding="RAW", data=bytes(128 * 128 * 3))
        with pytest.raises(errors.InvalidArgument, match=r'images\["base"\].data: the JPEG header declares 256x192'):
            client.transport.call("Act", req, 10.0)
        assert ep.act(*make_obs(0)).seq == 0  # the failed Acts consumed no seq


# ------------------------------------------------------------------ 2. huge states, non-finite outputs
def test_2_huge_state_is_refused_and_nan_never_advances(srv, make_obs):
    with PolicyClient.connect(srv.urls["grpc"]) as client:
        lo, hi = client.metadata["state_min"], client.metadata["state_max"]
        assert len(lo) == len(hi) == 7 and all(a < b for a, b in zip(lo, hi))
        ep = client.reset(INSTRUCTION, num_subtasks=6, seed=5)
        images, state = make_obs(0)
        state[2] = 1e30
        with pytest.raises(errors.InvalidArgument, match=r"observation.state\[2\] \(z\): expected a value in"):
            ep.act(images, state)
        # without the bound, the real model turns 1e30 into NaN: INTERNAL, and the tracker does not move
        saved = srv.core.state_max.copy()
        srv.core.state_max[:] = np.inf
        try:
            for _ in range(6):
                with pytest.raises(errors.Internal, match="non-finite"):
                    ep.act(images, state)
        finally:
            srv.core.state_max[:] = saved
        r = ep.act(*make_obs(1))
        fresh = client.reset(INSTRUCTION, num_subtasks=6, seed=5).act(*make_obs(1))
        # the refused steps left no trace: the episode answers exactly as a fresh one
        assert r.seq == 0 and np.array_equal(r.actions, fresh.actions) and r.subtask_index == fresh.subtask_index


def test_2_nan_progress_never_completes_a_subtask():
    from palm_server.episodes import SubtaskTracker

    t = SubtaskTracker(count=2, threshold=0.9)
    for _ in range(5):
        assert not t.update(np.array([np.nan, np.nan, np.nan], np.float32)).subtask_done
    assert t.index == 0


# ------------------------------------------------------------------ 3. malformed protobuf over gRPC
def test_3_malformed_protobuf_is_invalid_argument_and_counted(srv):
    channel = grpc.insecure_channel(srv.urls["grpc"].removeprefix("grpc://"))
    act = channel.unary_unary("/palm.v1.PolicyService/Act", request_serializer=lambda b: b,
                              response_deserializer=lambda b: b)
    before = srv.metrics.errors.labels("INVALID_ARGUMENT", "Act")._value.get()
    for garbage in (b"\xff\xff\xff\xff", b"\x0a\x05ab", b"\x1a\xff\xff\xff\xff\x0f", b"\x0a\x02\xc3\x28"):
        with pytest.raises(grpc.RpcError) as info:
            act(garbage, timeout=5)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
        assert "not a valid ActRequest" in info.value.details()
    assert srv.metrics.errors.labels("INVALID_ARGUMENT", "Act")._value.get() == before + 4
    channel.close()


# ------------------------------------------------------------------ 4. echoed client data
@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_4_long_client_values_are_cut_in_errors(srv, transport, caplog):
    with PolicyClient.connect(srv.urls[transport]) as client:
        huge = "x" * (4 * 2**20)
        for method, params in (("Reset", {"instruction": huge}), ("Reset", {"instruction": "ok", "episode_id": huge}),
                               ("Act", {"episode_id": huge, "seq": 0})):
            with caplog.at_level("WARNING", logger="palm_server"):
                with pytest.raises(errors.PolicyError) as info:
                    client.transport.call(method, params, 10.0)
            assert info.value.code in ("INVALID_ARGUMENT", "NOT_FOUND"), info.value  # not RESOURCE_EXHAUSTED
            assert len(info.value.message) < 1200
        assert max(len(r.getMessage()) for r in caplog.records) < 2000


# ------------------------------------------------------------------ 5. ZeroMQ multi-frame messages
def test_5_zmq_extra_frames_are_refused_not_echoed(srv):
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(srv.urls["zmq"].replace("zmq://", "tcp://"))
    payload = msgpack.packb({"method": "GetMetadata", "request_id": 1, "params": {}})
    sock.send_multipart([b"x" * 2**20, b"y" * 2**20, b"z" * 2**20, payload])
    assert sock.poll(10_000)
    frames = sock.recv_multipart()
    assert len(frames) == 1 and len(frames[0]) < 2000
    assert msgpack.unpackb(frames[0])["error"]["code"] == "INVALID_ARGUMENT"
    sock.send_multipart([b"x" * 1000, payload])  # one big envelope frame
    assert sock.poll(10_000) and msgpack.unpackb(sock.recv_multipart()[-1])["error"]["code"] == "INVALID_ARGUMENT"
    sock.send(payload)
    assert sock.poll(10_000) and "result" in msgpack.unpackb(sock.recv())
    sock.close(0)


# ------------------------------------------------------------------ 6. tensor shape overflow
@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_6_tensor_shape_overflow(srv, make_obs, transport):
    with PolicyClient.connect(srv.urls[transport]) as client:
        ep = client.reset(INSTRUCTION)
        shapes = [[2**40, 2**40], [2**20, 2**20, 2**20], [-1] if transport == "grpc" else [2**64 - 1]]
        for shape in shapes:
            req = _act_request(client, ep, 0, make_obs)
            req["observation"]["state"] = {"dtype": "float32", "shape": shape, "data": b""}
            with pytest.raises(errors.InvalidArgument, match="observation.state"):
                client.transport.call("Act", req, 10.0)
        assert ep.act(*make_obs(0)).seq == 0


# ------------------------------------------------------------------ 7. the websocket endpoint
def _ws(srv, **kw):
    conn = ws_connect(srv.urls["ws"], max_size=None, open_timeout=10, **kw)
    assert unpackb(conn.recv(timeout=10))["protocol_version"] == "palm.v1"
    return conn


def _obs(make_obs, **extra):
    images, state = make_obs(0)
    return {"images": images, "state": state, "prompt": INSTRUCTION, **extra}


def test_7_ws_bad_values_get_error_frames_and_the_connection_lives(srv, make_obs):
    with _ws(srv) as conn:
        bad = [(_obs(make_obs, images={"base": np.zeros(10, np.uint8), "wrist": make_obs(0)[0]["wrist"]}),
                'images["base"]: expected a uint8 (H, W, 3) array'),
               (_obs(make_obs, seed="abc"), "seed: expected a non-negative int"),
               (_obs(make_obs, num_subtasks=[1]), "num_subtasks: expected a non-negative int"),
               (_obs(make_obs, subtasks="abc"), "subtasks: expected a list of strings"),
               (_obs(make_obs, prompt=7), "prompt: expected a string")]
        for obs, text in bad:
            conn.send(packb(obs))
            reply = conn.recv(timeout=30)
            assert isinstance(reply, str) and reply.startswith("INVALID_ARGUMENT") and text in reply, reply
        conn.send(packb(_obs(make_obs, subtasks=["first", "second"])))
        reply = unpackb(conn.recv(timeout=30))
        assert reply["subtask_count"] == 2


def test_7_ws_closed_episode_starts_a_new_one(srv, make_obs):
    with _ws(srv) as conn:
        conn.send(packb(_obs(make_obs)))
        first = unpackb(conn.recv(timeout=30))
        srv.core.end_episode({"episode_id": first["episode_id"]}).result()  # as an eviction would
        conn.send(packb(_obs(make_obs)))
        second = unpackb(conn.recv(timeout=30))
        assert second["episode_id"] != first["episode_id"] and second["seq"] == 0


def test_7_ws_connection_cap(policy, make_obs):
    with running_server(policy, max_ws_connections=3, grpc_port=0, zmq_port=0) as server:
        conns = [_ws(server) for _ in range(3)]
        with pytest.raises(InvalidStatus) as info:
            ws_connect(server.urls["ws"], open_timeout=10)
        assert info.value.response.status_code == 503
        conns.pop().close()
        time.sleep(0.3)
        conns.append(_ws(server))  # a freed slot is usable again
        for c in conns:
            c.close()


# ------------------------------------------------------------------ 8. the embedding cache
def test_8_instruction_embedding_cache_is_bounded(policy):
    from palm.model.text import EMBED_CACHE_SIZE

    enc = policy.text_encoder
    for i in range(EMBED_CACHE_SIZE + 50):
        enc.embed(f"unique instruction {i}")
    assert len(enc._cache) == EMBED_CACHE_SIZE
    a = enc.embed("unique instruction 0")  # evicted long ago: computed again, same value
    assert len(enc._cache) == EMBED_CACHE_SIZE and a.shape == (enc.dim,)


# ------------------------------------------------------------------ 9. shutdown
def test_9_every_request_is_answered_through_shutdown(policy, make_obs):
    server = running_server(policy, ws_port=0)
    srv = server.__enter__()
    answers: dict[str, list[str]] = {"grpc": [], "zmq": []}
    stop, began = threading.Event(), threading.Event()

    def drive(transport):
        with PolicyClient.connect(srv.urls[transport], timeout_s=5.0, retries=0) as client:
            ep = client.reset(INSTRUCTION)
            seq = 0
            while not stop.is_set():
                late = began.is_set()  # sent once the shutdown had begun
                try:
                    ep.act(*make_obs(seq))
                    answers[transport].append("OK")
                    seq += 1
                except errors.PolicyError as err:
                    # ZeroMQ has no connection: a request that reaches the endpoint after its socket
                    # closed has nobody to answer it and times out. Only a request sent once the
                    # shutdown began can be that one; every earlier one must be answered.
                    late_timeout = late and transport == "zmq" and err.code == "DEADLINE_EXCEEDED"
                    answers[transport].append("LATE" if late_timeout else err.code)
                    if err.code != "UNAVAILABLE":
                        return
                    time.sleep(0.01)

    threads = [threading.Thread(target=drive, args=(t,)) for t in answers for _ in range(2)]
    for t in threads:
        t.start()
    time.sleep(1.0)
    began.set()
    server.__exit__(None, None, None)  # stop() while Acts are flowing
    stop.set()
    for t in threads:
        t.join(30)
    for transport, codes in answers.items():
        assert "OK" in codes, transport
        # UNAVAILABLE while stopping, then (server gone) UNAVAILABLE from the transport: never a lost reply
        assert set(codes) <= {"OK", "UNAVAILABLE", "LATE"}, (transport, set(codes))
    assert "LATE" not in answers["grpc"]


# ------------------------------------------------------------------ 10. checkpoint paths and sizes
def _bad_checkpoint(tmp_path, policy_dir, edit):
    import shutil

    ckpt = tmp_path / "ckpt"
    shutil.copytree(policy_dir, ckpt)
    meta = json.loads((ckpt / "config.json").read_text())
    edit(meta)
    (ckpt / "config.json").write_text(json.dumps(meta))
    return ckpt


@pytest.mark.parametrize("edit, text", [
    (lambda m: m["encoders"]["vision"].update(file="../../etc/passwd"), "encoders.vision.file"),
    (lambda m: m["encoders"]["vision"].update(kind="mae", path="/etc/passwd"), "encoders.vision.path"),
    (lambda m: m["config"]["backbone"].update(width=65536), "parameters"),
    (lambda m: m["config"]["dit"].update(depth=100000), "dit.depth"),
    (lambda m: m.update(config="nonsense"), "config.json"),
])
def test_10_bad_checkpoint_is_one_line_exit_2(tmp_path, edit, text):
    # a checkpoint whose frozen encoder is a file beside it (the shipped default trains its CNN: no file)
    frozen_vit = Path(__file__).resolve().parents[2] / "training" / "fruit-tiny-next"
    ckpt = _bad_checkpoint(tmp_path, frozen_vit, edit)
    r = subprocess.run([sys.executable, "-m", "palm_server.cli", "--ckpt", str(ckpt), "--grpc-port", "0",
                        "--zmq-port", "0"], capture_output=True, text=True, timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("palm-serve: "), r.stderr
    assert text in lines[0] and "Traceback" not in r.stderr
