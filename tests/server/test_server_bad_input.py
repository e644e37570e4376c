"""Every bad input gets a precise error naming the field, and the server keeps serving.

Each case runs against a fresh victim episode over real loopback sockets; after each, a good Act on
another episode must still succeed.
"""

import copy
import socket
import threading
import time

import cv2
import msgpack
import numpy as np
import pytest

from palm_client import PolicyClient, codec, errors
from palm_server.testing import running_server

TRANSPORTS = ["grpc", "zmq"]
INSTRUCTION = "put the pineapple on the white plate"


def _image(req, camera):
    return next(i for i in req["observation"]["images"] if i["camera"] == camera)


def _set_state(req, array):
    req["observation"]["state"] = codec.encode_tensor(np.asarray(array))


def _bad_image(camera, array, encoding="RAW"):
    return lambda req: req["observation"]["images"].__setitem__(
        [i["camera"] for i in req["observation"]["images"]].index(camera), codec.encode_image(camera, array, encoding))


def _corrupt(encoding):
    def mutate(req):
        rec = _image(req, "wrist")
        rec["encoding"], rec["data"] = encoding, b"\xff\xd8\xff\xe0 this is not an image" * 3
    return mutate


def _nan(req):
    s = np.zeros(7, np.float32)
    s[3] = np.nan
    _set_state(req, s)


def _inf(req):
    s = np.zeros(7, np.float32)
    s[0] = np.inf
    _set_state(req, s)


def _short_bytes(req):
    rec = _image(req, "base")
    rec["data"] = rec["data"][:-10]


def _state_bytes(req):
    req["observation"]["state"]["data"] = req["observation"]["state"]["data"][:20]


ACT_CASES = {
    # name: (mutate the good request, code, text the message must hold)
    "missing camera": (lambda r: r["observation"]["images"].pop(1), "INVALID_ARGUMENT",
                       "observation.images: missing camera 'wrist'"),
    "unknown camera": (lambda r: r["observation"]["images"].append(dict(_image(r, "base"), camera="top")),
                       "INVALID_ARGUMENT", "observation.images[2].camera: unknown camera 'top'"),
    "duplicate camera": (lambda r: r["observation"]["images"].append(dict(_image(r, "base"))),
                         "INVALID_ARGUMENT", "camera 'base' appears twice"),
    "wrong image size": (_bad_image("wrist", np.zeros((64, 96, 3), np.uint8)), "INVALID_ARGUMENT",
                         'observation.images["wrist"]: expected (128, 128, 3) uint8, got (64, 96, 3) uint8'),
    "wrong image dtype": (_bad_image("base", np.zeros((128, 128, 3), np.float32)), "INVALID_ARGUMENT",
                          'observation.images["base"]: expected (128, 128, 3) uint8, got (128, 128, 3) float32'),
    "wrong channel count": (_bad_image("base", np.zeros((128, 128, 4), np.uint8)), "INVALID_ARGUMENT",
                            "got (128, 128, 4) uint8"),
    "grey PNG": (_bad_image("base", np.zeros((128, 128), np.uint8), "PNG"), "INVALID_ARGUMENT",
                 "got (128, 128, 1) uint8"),
    "corrupt JPEG": (_corrupt("JPEG"), "INVALID_ARGUMENT", 'observation.images["wrist"].data: 75 bytes are not a valid JPEG'),
    "corrupt PNG": (_corrupt("PNG"), "INVALID_ARGUMENT", "are not a valid PNG"),
    "byte length": (_short_bytes, "INVALID_ARGUMENT",
                    'observation.images["base"].data: RAW (128, 128, 3) uint8 needs 49152 bytes, got 49142'),
    "state byte length": (_state_bytes, "INVALID_ARGUMENT", "observation.state.data: shape [7] float32 needs 28 bytes, got 20"),
    "state length": (lambda r: _set_state(r, np.zeros(6, np.float32)), "INVALID_ARGUMENT",
                     "observation.state: expected (7,) float32, got (6,) float32"),
    "state dtype": (lambda r: _set_state(r, np.zeros(7, np.int32)), "INVALID_ARGUMENT",
                    "observation.state: expected (7,) float32, got (7,) int32"),
    "state NaN": (_nan, "INVALID_ARGUMENT", "observation.state[3] (roll): expected a finite value, got nan"),
    "state inf": (_inf, "INVALID_ARGUMENT", "observation.state[0] (x): expected a finite value, got inf"),
    "no observation": (lambda r: r.pop("observation"), "INVALID_ARGUMENT", "observation: required"),
    "unknown episode": (lambda r: r.__setitem__("episode_id", "no-such-episode"), "NOT_FOUND",
                        "episode_id: 'no-such-episode' was never opened"),
}


@pytest.fixture(scope="module")
def srv(policy):
    with running_server(policy, max_message_bytes=300_000) as server:
        yield server


@pytest.fixture(params=TRANSPORTS)
def client(request, srv):
    c = PolicyClient.connect(srv.urls[request.param])
    yield c
    c.close()


def _good(client, ep, seq, make_obs):
    return {"episode_id": ep.episode_id, "seq": seq, "observation": client.encode_observation(*make_obs(seq))}


def _still_serving(client, make_obs):
    other = client.reset("put the grape in the white bowl", seed=1)
    assert other.act(*make_obs(0)).actions.shape == (3, 7)
    other.end()


def _expect(client, method, params, code, text):
    with pytest.raises(errors.PolicyError) as info:
        client.transport.call(method, params, 10.0)
    assert info.value.code == code, info.value
    assert text in info.value.message, info.value.message
    return info.value


@pytest.mark.parametrize("case", list(ACT_CASES))
def test_bad_act_is_answered_precisely(client, make_obs, case):
    mutate, code, text = ACT_CASES[case]
    victim = client.reset(INSTRUCTION, seed=2)
    victim.act(*make_obs(0))
    req = _good(client, victim, 1, make_obs)
    mutate(req)
    _expect(client, "Act", req, code, text)
    # the bad request consumed nothing: the victim goes on with the same seq
    assert client.transport.call("Act", _good(client, victim, 1, make_obs), 10.0)["seq"] == 1
    _still_serving(client, make_obs)
    victim.end()


@pytest.mark.parametrize("params, text", [
    ({"instruction": ""}, "instruction: expected a non-empty instruction"),
    ({"instruction": "   "}, "instruction: expected a non-empty instruction"),
    ({"instruction": "x" * 513}, "instruction: expected at most 512 characters (--max-instruction-chars), got 513"),
    ({"instruction": "ok", "subtasks": ["pick", ""]}, "subtasks[1]: expected a non-empty instruction"),
    ({"instruction": "ok", "episode_id": "bad id!"}, "episode_id: expected 1-128 characters"),
    ({"instruction": "ok", "subtasks": ["a", "b"], "num_subtasks": 3}, "num_subtasks: 3 contradicts the 2 subtasks"),
])
def test_bad_reset(client, make_obs, params, text):
    _expect(client, "Reset", params, "INVALID_ARGUMENT", text)
    _still_serving(client, make_obs)


def test_seq_going_backwards_and_duplicate_id(client, make_obs):
    ep = client.reset(INSTRUCTION, seed=0, episode_id=f"fixed-{client.url[:4]}")
    for seq in range(3):
        client.transport.call("Act", _good(client, ep, seq, make_obs), 10.0)
    _expect(client, "Act", _good(client, ep, 1, make_obs), "FAILED_PRECONDITION",
            "seq: expected > 2 (the last answered seq of episode")
    _expect(client, "Reset", {"instruction": "again", "episode_id": ep.episode_id}, "FAILED_PRECONDITION",
            "is already open")
    assert client.transport.call("Act", _good(client, ep, 7, make_obs), 10.0)["seq"] == 7  # gaps are fine
    _still_serving(client, make_obs)
    ep.end()


def test_message_over_size_cap(client, make_obs):
    ep = client.reset(INSTRUCTION)
    req = _good(client, ep, 0, make_obs)
    _image(req, "base")["data"] = b"\x00" * 400_000
    err = _expect(client, "Act", req, "RESOURCE_EXHAUSTED", "")
    assert "300000" in err.message or "larger than max" in err.message
    _still_serving(client, make_obs)


def test_second_act_while_one_is_in_flight(policy, make_obs):
    with running_server(policy, max_wait_ms=400, max_batch=8) as server:
        for transport in TRANSPORTS:
            first_client = PolicyClient.connect(server.urls[transport])
            second_client = PolicyClient.connect(server.urls[transport])
            ep = first_client.reset(INSTRUCTION)
            idle = first_client.reset(INSTRUCTION)  # a second open episode: the batcher now waits max_wait_ms
            box = {}
            t = threading.Thread(target=lambda: box.update(r=first_client.transport.call(
                "Act", _good(first_client, ep, 0, make_obs), 10.0)))
            t.start()
            while server.core.store.get(ep.episode_id).inflight is None:
                time.sleep(0.005)
            _expect(second_client, "Act", _good(second_client, ep, 1, make_obs), "FAILED_PRECONDITION",
                    "already has Act seq=0 in flight")
            # the same seq joins the one in flight and gets its answer
            joined = second_client.transport.call("Act", _good(second_client, ep, 0, make_obs), 10.0)
            t.join()
            assert joined == box["r"]
            idle.end()
            first_client.close()
            second_client.close()


def test_deadline_passes_in_queue(policy, make_obs):
    with running_server(policy, max_wait_ms=300) as server:
        for transport in TRANSPORTS:
            client = PolicyClient.connect(server.urls[transport])
            ep = client.reset(INSTRUCTION)
            idle = client.reset(INSTRUCTION)  # a second open episode: the lone Act waits max_wait_ms for it
            _expect(client, "Act", dict(_good(client, ep, 0, make_obs), deadline_ms=5), "DEADLINE_EXCEEDED",
                    "deadline_ms: the deadline passed")
            assert ep.act(*make_obs(0)).seq == 0  # the dropped seq is free again
            idle.end()
            client.close()


def test_more_episodes_than_the_cap(policy, make_obs):
    with running_server(policy, max_episodes=2, on_full="reject") as server:
        for transport in TRANSPORTS:
            client = PolicyClient.connect(server.urls[transport])
            a, b = client.reset(INSTRUCTION), client.reset(INSTRUCTION)
            _expect(client, "Reset", {"instruction": INSTRUCTION}, "RESOURCE_EXHAUSTED",
                    "max_episodes: all 2 episodes are open")
            assert a.act(*make_obs(0)).seq == 0 and b.act(*make_obs(0)).seq == 0
            a.end()
            b.end()
            client.close()


# ---------------------------------------------------------------- ZeroMQ-only: bytes and map shapes

@pytest.fixture
def zmq_client(srv):
    c = PolicyClient.connect(srv.urls["zmq"])
    yield c
    c.close()


@pytest.mark.parametrize("payload, text", [
    (b"\xc1\xc1 garbage \x00\xff", "message: not a msgpack map"),
    (msgpack.packb([1, 2, 3]), "message: expected a msgpack map"),
    (msgpack.packb({"method": "Fly", "params": {}}), "method: expected one of ['GetMetadata', 'Reset', 'Act'"),
    (msgpack.packb({"method": "Act", "params": {"episode_id": "x", "seq": "one"}}),
     "params.seq: expected non-negative int, got str"),
    (msgpack.packb({"method": "Act", "params": {"episode_id": "x", "seq": -1}}), "params.seq: expected non-negative int"),
    (msgpack.packb({"method": "Act", "params": {"episode_id": "x", "observation": {"images": {"base": 1}}}}),
     "params.observation.images: expected a list of map"),
    (msgpack.packb({"method": "Act", "params": {"episode_id": "x", "observation": {"images": [{"pixels": b""}]}}}),
     "params.observation.images[0].pixels: unknown field of Image"),
    (msgpack.packb({"method": "Act", "params": {"observation": {"state": {"shape": [7], "data": "text"}}}}),
     "params.observation.state.data: expected bytes, got str"),
    (msgpack.packb({"method": "Act", "params": {"observation": {"images": [{"encoding": "GIF"}]}}}),
     "params.observation.images[0].encoding: expected one of"),
    (msgpack.packb({"method": "Reset", "params": "put it there"}), "params: expected a map (message ResetRequest)"),
    (msgpack.packb({"method": "Reset", "params": {}, "extra": 1}), "message.extra: unknown key"),
])
def test_zmq_garbage_and_wrong_shapes(zmq_client, make_obs, payload, text):
    reply = zmq_client.transport.send_raw(payload, 10.0)
    assert reply["error"]["code"] == "INVALID_ARGUMENT", reply
    assert text in reply["error"]["message"], reply["error"]["message"]
    _still_serving(zmq_client, make_obs)


def test_zmq_request_id_echoed_and_req_socket_envelope(srv):
    import zmq

    sock = zmq.Context.instance().socket(zmq.REQ)  # REQ adds an empty delimiter frame: still answered
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(f"tcp://127.0.0.1:{srv.zmq_port}")
    sock.send(msgpack.packb({"method": "GetMetadata", "request_id": "abc"}))
    assert sock.poll(10_000)
    reply = msgpack.unpackb(sock.recv())
    sock.close()
    assert reply["request_id"] == "abc" and reply["result"]["protocol_version"] == "palm.v1"


def test_raw_tcp_garbage_does_not_hurt_the_zmq_server(zmq_client, srv, make_obs):
    with socket.create_connection(("127.0.0.1", srv.zmq_port), timeout=5) as s:
        s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n" + bytes(range(256)) * 8)
        time.sleep(0.1)
    _still_serving(zmq_client, make_obs)


def test_zmq_message_over_size_cap(zmq_client, make_obs):
    reply = zmq_client.transport.send_raw(b"\x00" * 300_001, 10.0)
    assert reply["error"]["code"] == "RESOURCE_EXHAUSTED"
    assert "300001 bytes exceeds the cap of 300000" in reply["error"]["message"]
    _still_serving(zmq_client, make_obs)


def test_jpeg_round_trip_is_close(make_obs):
    images, _ = make_obs(0)
    smooth = cv2.GaussianBlur(images["base"], (9, 9), 3)
    rec = codec.encode_image("base", smooth, "JPEG", 95)
    out = codec.decode_image(copy.deepcopy(rec), 128, 128, "x")
    assert np.abs(out.astype(int) - smooth.astype(int)).mean() < 4
