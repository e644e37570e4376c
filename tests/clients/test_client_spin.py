"""A ZeroMQ client that polls tightly near the expected answer (spin_us) gets the same answers."""

import numpy as np
import pytest
import zmq

from palm_client import PolicyClient, errors
from palm_client.transport import MAX_SPIN_US, ZmqClientTransport


def _observation(client: PolicyClient, k: int):
    rng = np.random.default_rng(k)
    images = {name: rng.integers(0, 256, (*size, 3), dtype=np.uint8) for name, size in client.cameras.items()}
    return images, rng.normal(0, 0.1, 7).astype(np.float32)


def test_spinning_client_answers_equal_the_sleeping_clients(palm_serve):
    answers = {}
    for spin_us in (0, 2000):
        with PolicyClient.connect(palm_serve["zmq"], wait_s=30.0, spin_us=spin_us) as client:
            with client.reset("put the pineapple on the white plate", seed=7) as ep:
                answers[spin_us] = [ep.act(*_observation(client, k)).actions for k in range(5)]
            expected = client.transport._expected_s.get("Act")
            assert (expected is not None and expected > 0) == (spin_us > 0)  # it learned when answers come
    for plain, spun in zip(answers[0], answers[2000]):
        np.testing.assert_array_equal(plain, spun)


def test_spinning_client_still_times_out():
    """An endpoint that never answers: the spin ends and the deadline is kept."""
    ctx = zmq.Context.instance()
    silent = ctx.socket(zmq.ROUTER)
    port = silent.bind_to_random_port("tcp://127.0.0.1")
    transport = ZmqClientTransport("127.0.0.1", port, spin_us=5000)
    try:
        transport._expected_s["Act"] = 0.01
        with pytest.raises(errors.DeadlineExceeded):
            transport.call("Act", {}, 0.2)
    finally:
        transport.close()
        silent.close(0)


@pytest.mark.parametrize(
    ("url", "spin_us", "text"),
    [
        ("grpc://127.0.0.1:1", 100, "zmq:// URLs only"),
        ("zmq://127.0.0.1:1", -1, "spin_us"),
        ("zmq://127.0.0.1:1", MAX_SPIN_US + 1, "spin_us"),
    ],
)
def test_bad_spin_is_named(url, spin_us, text):
    with pytest.raises(ValueError, match=text):
        PolicyClient(url, spin_us=spin_us)
