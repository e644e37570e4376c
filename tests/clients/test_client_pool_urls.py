"""How a URL becomes the pool's replicas (no server needed)."""

import socket

import pytest

from palm_client.pool import ReplicaPool, split_url


def test_a_comma_list_is_one_member_per_replica():
    assert split_url("grpc://10.0.0.1:50051,10.0.0.2:50051") == ["grpc://10.0.0.1:50051", "grpc://10.0.0.2:50051"]
    assert split_url("zmq://h1:5555, h2:5556") == ["zmq://h1:5555", "zmq://h2:5556"]


def test_one_address_stays_one_server():
    assert split_url("grpc://127.0.0.1:50051") == ["grpc://127.0.0.1:50051"]
    assert split_url("grpc://localhost:50051") == ["grpc://localhost:50051"]  # 127.0.0.1 (and ::1): one server


def test_a_name_with_several_ipv4_addresses_is_a_pool(monkeypatch):
    # a Kubernetes headless Service answers with every ready pod's address
    def resolve(host, port, family=0, kind=0, *rest):
        assert host == "palm.default.svc" and family == socket.AF_INET
        return [(socket.AF_INET, socket.SOCK_STREAM, 6, "", (ip, port)) for ip in ("10.1.0.7", "10.1.0.9", "10.1.0.7")]

    monkeypatch.setattr(socket, "getaddrinfo", resolve)
    assert split_url("grpc://palm.default.svc:50051") == ["grpc://10.1.0.7:50051", "grpc://10.1.0.9:50051"]


def test_bad_pool_options_say_which():
    with pytest.raises(ValueError, match="failover"):
        ReplicaPool(["grpc://127.0.0.1:1"], failover="retry")
    with pytest.raises(ValueError, match="security"):
        from palm_client.security import ClientSecurity

        ReplicaPool(["grpc://127.0.0.1:1"], token="t", security=ClientSecurity())
