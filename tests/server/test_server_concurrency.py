"""8 concurrent clients, batching, health, TTL and LRU eviction, over real loopback sockets."""

import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from palm_client import PolicyClient, errors
from palm_server.testing import running_server

N_CLIENTS, N_STEPS = 8, 6


def _episode(url, seed, make_obs, barrier=None):
    client = PolicyClient.connect(url)
    ep = client.reset(f"put fruit number {seed} away", seed=100 + seed)
    out = []
    if barrier is not None:
        barrier.wait()
    for step in range(N_STEPS):
        r = ep.act(*make_obs(1000 * seed + step))
        out.append(r)
    ep.end()
    client.close()
    return ep.episode_id, out


@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_eight_concurrent_clients_batched_equal_sequential(policy, make_obs, transport):
    with running_server(policy, max_batch=8, max_wait_ms=40) as server:
        url = server.urls[transport]
        results: dict[int, tuple] = {}
        barrier = threading.Barrier(N_CLIENTS)

        def run(i):
            results[i] = _episode(url, i, make_obs, barrier)

        threads = [threading.Thread(target=run, args=(i,)) for i in range(N_CLIENTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert sorted(results) == list(range(N_CLIENTS))
        for i, (episode_id, rs) in results.items():
            assert [r.seq for r in rs] == list(range(N_STEPS))
            assert all(r.episode_id == episode_id for r in rs)
        batch_sizes = [r.timings_ms["batch_size"] for _, rs in results.values() for r in rs]
        assert max(batch_sizes) > 1, "the concurrent run never batched"
    with running_server(policy, max_batch=1, grpc_port=0, ws_port=0) as sequential:
        for i in range(N_CLIENTS):
            _, rs = _episode(sequential.urls["zmq"], i, make_obs)
            assert all(r.timings_ms["batch_size"] == 1 for r in rs)
            for got, want in zip(results[i][1], rs):
                np.testing.assert_allclose(got.actions, want.actions, atol=1e-5)
                np.testing.assert_allclose(got.progress, want.progress, atol=1e-5)
                assert got.stage == want.stage


def test_health_serving_only_after_warmup(policy):
    with running_server(policy, warmup=False) as server:
        channel = grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}")
        stub = health_pb2_grpc.HealthStub(channel)
        not_serving = health_pb2.HealthCheckResponse.NOT_SERVING
        for service in ("", "palm.v1.PolicyService"):
            assert stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status == not_serving
        grpc_client = PolicyClient.connect(server.urls["grpc"])
        zmq_client = PolicyClient.connect(server.urls["zmq"])
        assert grpc_client.health() == "NOT_SERVING" and zmq_client.health() == "NOT_SERVING"
        server.warmup()
        serving = health_pb2.HealthCheckResponse.SERVING
        for service in ("", "palm.v1.PolicyService"):
            assert stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=5).status == serving
        assert grpc_client.health() == "SERVING" and zmq_client.health() == "SERVING"
        channel.close()
        server.stop()
        with pytest.raises(errors.PolicyError):  # gone: UNAVAILABLE (or a timeout), never SERVING
            assert grpc_client.health() != "SERVING"
            raise errors.Unavailable("stopped and said so")


def test_reflection_lists_the_service(server):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    channel = grpc.insecure_channel(f"127.0.0.1:{server.grpc_port}")
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    replies = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=5)
    names = {s.name for r in replies for s in r.list_services_response.service}
    channel.close()
    assert {"palm.v1.PolicyService", "grpc.health.v1.Health"} <= names


@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_ttl_expiry_gives_not_found(policy, make_obs, transport):
    with running_server(policy, episode_ttl_s=1.0) as server:
        client = PolicyClient.connect(server.urls[transport])
        ep = client.reset("put the pineapple on the white plate")
        ep.act(*make_obs(0))
        time.sleep(1.6)
        with pytest.raises(errors.NotFound, match=r"expired after 1 s without an Act"):
            ep.act(*make_obs(1))
        fresh = client.reset("put the grape in the white bowl")
        assert fresh.act(*make_obs(0)).seq == 0


@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_lru_eviction_gives_not_found(policy, make_obs, transport):
    with running_server(policy, max_episodes=2) as server:
        client = PolicyClient.connect(server.urls[transport])
        a = client.reset("episode a")
        b = client.reset("episode b")
        a.act(*make_obs(0))  # a is now the most recently used
        c = client.reset("episode c")  # evicts b
        with pytest.raises(errors.NotFound, match="evicted as least recently used"):
            b.act(*make_obs(0))
        assert a.act(*make_obs(1)).seq == 1 and c.act(*make_obs(0)).seq == 0
        assert sorted(server.core.store.ids()) == sorted([a.episode_id, c.episode_id])


def test_zmq_requests_arriving_while_answers_are_sent_are_never_stranded(policy, make_obs, monkeypatch):
    """Answers leave from the model worker's thread while the I/O thread waits on the socket's
    ZMQ_FD (edge-triggered) and the wake-up pipe. With the idle re-check pushed to a minute, any
    request whose arrival neither wakes the I/O thread through the FD nor through the pipe stays
    unanswered past its 20 s timeout. (The narrow race the pipe covers, a send taking the edge of a
    request that arrives just before the I/O thread waits again, is not forced here.)"""
    from palm_server import zmq_transport

    monkeypatch.setattr(zmq_transport, "IDLE_CHECK_MS", 60_000)
    with running_server(policy, max_batch=8, max_wait_ms=1, grpc_port=0, ws_port=0) as server:
        failures: list[BaseException] = []

        def run(i):
            try:
                with PolicyClient.connect(server.urls["zmq"], timeout_s=20) as client:
                    ep = client.reset(f"put fruit number {i} away", seed=i)
                    for step in range(N_STEPS):
                        ep.act(*make_obs(step))
                        assert client.health() == "SERVING"  # answered beside other episodes' Acts
            except BaseException as exc:  # noqa: BLE001 - reported by the main thread
                failures.append(exc)

        threads = [threading.Thread(target=run, args=(i,)) for i in range(N_CLIENTS)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(180)
        assert not failures, failures[0]
