"""Security on real loopback sockets: tokens, TLS, mutual TLS, CURVE, ownership, revocation, fair share.

Credentials are made by the test (palm_server.testing.make_test_credentials: `cryptography` for the
certificates, zmq.auth for the CURVE keys). Each refusal gets the right code, and nothing else changes:
the owner's episode keeps stepping afterwards.
"""

import re

import grpc
import numpy as np
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect as ws_connect

from palm_client import PolicyClient, errors
from palm_server.config import ServerConfig
from palm_server.testing import make_test_credentials, running_server
from palm_server.ws_transport import packb, unpackb

TOKEN_A, TOKEN_B = "token-a", "token-b"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return make_test_credentials(tmp_path_factory.mktemp("pki"), (TOKEN_A, TOKEN_B))


@pytest.fixture(scope="module")
def secure_server(policy, pki):
    """Tokens, TLS on gRPC and the websocket, CURVE with an allow-list on ZeroMQ."""
    with running_server(policy, auth_token_file=pki["token_file"], tls_cert=pki["server_cert"],
                        tls_key=pki["server_key"], curve_secret_key=pki["curve_server_secret"],
                        curve_clients_dir=pki["curve_clients_dir"], max_episodes_per_credential=3) as srv:
        yield srv


def _secure(pki, transport, token=TOKEN_A):
    if transport == "grpc":
        return {"token": token, "tls_ca": pki["ca"]}
    return {"token": token, "curve_server_key": pki["curve_server_public"], "curve_client_key": pki["curve_client_secret"]}


def _step(ep, make_obs, seed=0):
    images, state = make_obs(seed)
    r = ep.act(images, state)
    assert np.isfinite(r.actions).all()
    return r


@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_tokens_wrong_missing_and_other_owner(secure_server, pki, make_obs, transport):
    url = secure_server.urls[transport]
    with PolicyClient.connect(url, **_secure(pki, transport)) as owner:
        ep = owner.reset("put the pineapple on the white plate")
        assert re.fullmatch(r".+\.[0-9a-f]{32}", ep.episode_id), ep.episode_id  # 128 random bits
        _step(ep, make_obs)
        for token, code in ((None, "UNAUTHENTICATED"), ("not-a-token", "UNAUTHENTICATED")):
            kw = _secure(pki, transport, token)
            if token is None:
                kw.pop("token")
            client = PolicyClient(url, **kw)
            with pytest.raises(errors.PolicyError) as info:
                client._call("Act", {"episode_id": ep.episode_id, "seq": 1,
                                     "observation": owner.encode_observation(*make_obs(1))})
            assert info.value.code == code, info.value
            assert client.health() == "SERVING"  # the health check stays open
            client.close()
        # another credential: the very answer of an id that does not exist (no oracle)
        with PolicyClient.connect(url, **_secure(pki, transport, TOKEN_B)) as other:
            obs = other.encode_observation(*make_obs(1))
            with pytest.raises(errors.NotFound) as theirs:
                other._call("Act", {"episode_id": ep.episode_id, "seq": 1, "observation": obs})
            with pytest.raises(errors.NotFound) as missing:
                other._call("Act", {"episode_id": ep.episode_id[:-1] + "x", "seq": 1, "observation": obs})
            assert theirs.value.message.replace(ep.episode_id, "ID") == \
                missing.value.message.replace(ep.episode_id[:-1] + "x", "ID")
            with pytest.raises(errors.NotFound):
                other._call("EndEpisode", {"episode_id": ep.episode_id})
        assert _step(ep, make_obs, 2).seq == 1  # nothing changed for the owner
        ep.end()


def test_grpc_tls_is_required_and_reflection_is_off(secure_server, pki):
    url = secure_server.urls["grpc"]
    with pytest.raises(errors.Unavailable):
        PolicyClient.connect(url, token=TOKEN_A, timeout_s=3.0)  # a plain channel to a TLS port
    channel = grpc.secure_channel(url.removeprefix("grpc://"), grpc.ssl_channel_credentials(open(pki["ca"], "rb").read()))
    reflect = channel.stream_stream("/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
                                    request_serializer=lambda b: b, response_deserializer=lambda b: b)
    with pytest.raises(grpc.RpcError) as info:
        list(reflect(iter([b"\x3a\x00"]), timeout=5))  # list_services
    assert info.value.code() == grpc.StatusCode.UNIMPLEMENTED
    channel.close()


def test_ws_handshake_needs_the_token_over_tls(secure_server, pki, make_obs):
    import ssl

    ctx = ssl.create_default_context(cafile=pki["ca"])
    url = secure_server.urls["ws"]
    assert url.startswith("wss://")
    with pytest.raises(InvalidStatus) as info:
        ws_connect(url, ssl=ctx, open_timeout=5)
    assert info.value.response.status_code == 401
    with ws_connect(url, ssl=ctx, additional_headers={"Authorization": f"Api-Key {TOKEN_A}"},
                    max_size=None, open_timeout=5) as conn:
        assert unpackb(conn.recv(timeout=10))["protocol_version"] == "palm.v1"
        images, state = make_obs(0)
        conn.send(packb({"images": images, "state": state, "prompt": "put the grape on the white bowl"}))
        reply = unpackb(conn.recv(timeout=30))
        assert reply["actions"].shape == (3, 7)


def test_curve_unknown_key_and_revocation(secure_server, pki, make_obs, tmp_path):
    import os

    import zmq.auth

    url = secure_server.urls["zmq"]
    # a key that is not on the allow-list: refused at the handshake, reported as UNAUTHENTICATED
    zmq.auth.create_certificates(str(tmp_path), "stranger")
    with pytest.raises(errors.Unauthenticated):
        PolicyClient.connect(url, token=TOKEN_A, curve_server_key=pki["curve_server_public"],
                             curve_client_key=str(tmp_path / "stranger.key_secret"), timeout_s=5.0)
    # no CURVE at all: the server never answers a plain socket (no reply, or no peer to send to)
    with pytest.raises((errors.DeadlineExceeded, errors.Unavailable)):
        PolicyClient.connect(url, token=TOKEN_A, timeout_s=1.0)
    # the allowed key works; revoking it (remove the file, SIGHUP = reload_auth) fails its next request
    client = PolicyClient.connect(url, **_secure(pki, "zmq"))
    ep = client.reset("put the orange on the blue bowl")
    _step(ep, make_obs)
    allowed = os.path.join(pki["curve_clients_dir"], "client.key")
    saved = open(allowed, "rb").read()
    os.remove(allowed)
    try:
        secure_server.reload_auth()
        with pytest.raises(errors.Unauthenticated, match="revoked"):
            ep.act(*make_obs(1))
    finally:
        open(allowed, "wb").write(saved)
        secure_server.reload_auth()
    assert _step(ep, make_obs, 1).seq == 1  # re-allowed: the same episode goes on where it was
    client.close()


def test_token_revoked_by_reload(policy, pki, tmp_path, make_obs):
    tokens = tmp_path / "tokens"
    tokens.write_text(f"{TOKEN_A}\n{TOKEN_B}\n")
    with running_server(policy, auth_token_file=str(tokens), zmq_port=0, ws_port=0) as srv:
        a = PolicyClient.connect(srv.urls["grpc"], token=TOKEN_A)
        b = PolicyClient.connect(srv.urls["grpc"], token=TOKEN_B)
        ep_a, ep_b = a.reset("task a"), b.reset("task b")
        tokens.write_text(f"{TOKEN_A}\n")
        srv.reload_auth()
        with pytest.raises(errors.Unauthenticated):
            ep_b.act(*make_obs(0))
        _step(ep_a, make_obs)
        tokens.write_text("")  # an unreadable or empty file keeps the credentials in force
        srv.reload_auth()
        _step(ep_a, make_obs, 1)
        a.close()
        b.close()


def test_fair_share_one_credential_cannot_evict_the_others(policy, pki, tmp_path, make_obs):
    with running_server(policy, auth_token_file=pki["token_file"], max_episodes=4, max_episodes_per_credential=3,
                        zmq_port=0, ws_port=0) as srv:
        a = PolicyClient.connect(srv.urls["grpc"], token=TOKEN_A)
        b = PolicyClient.connect(srv.urls["grpc"], token=TOKEN_B)
        ep_b = b.reset("robot b")
        opened = [a.reset(f"robot a {i}") for i in range(10)]  # A evicts only its own
        assert len(srv.core.store.ids()) == 4
        _step(ep_b, make_obs)
        with pytest.raises(errors.NotFound, match="evicted"):
            opened[0].act(*make_obs(0))
        # A's in-flight cap: a second credential still gets through while A is at its limit
        srv.core.max_inflight_per_credential = 0
        with pytest.raises(errors.ResourceExhausted, match="max_inflight_per_credential"):
            opened[-1].act(*make_obs(0))
        srv.core.max_inflight_per_credential = 1
        _step(ep_b, make_obs, 1)
        a.close()
        b.close()


def test_per_credential_episode_cap_in_reject_mode(policy, pki):
    with running_server(policy, auth_token_file=pki["token_file"], max_episodes_per_credential=2, on_full="reject",
                        zmq_port=0, ws_port=0) as srv:
        a = PolicyClient.connect(srv.urls["grpc"], token=TOKEN_A)
        a.reset("one"), a.reset("two")
        with pytest.raises(errors.ResourceExhausted, match="max_episodes_per_credential"):
            a.reset("three")
        PolicyClient.connect(srv.urls["grpc"], token=TOKEN_B).reset("b is not affected")


def test_mutual_tls(policy, pki, make_obs):
    with running_server(policy, tls_cert=pki["server_cert"], tls_key=pki["server_key"],
                        tls_client_ca=pki["ca"], zmq_port=0, ws_port=0) as srv:
        url = srv.urls["grpc"]
        with pytest.raises(errors.Unavailable):
            PolicyClient.connect(url, tls_ca=pki["ca"], timeout_s=3.0)  # no client certificate
        with PolicyClient.connect(url, tls_ca=pki["ca"], tls_cert=pki["client_cert"], tls_key=pki["client_key"]) as c:
            _step(c.reset("mutual tls"), make_obs)


def test_non_loopback_needs_protection_or_insecure(pki):
    with pytest.raises(ValueError, match="not loopback.*--insecure"):
        ServerConfig(host="0.0.0.0")
    with pytest.raises(ValueError, match="ZeroMQ without CURVE"):
        ServerConfig(host="10.1.2.3", auth_token_file=pki["token_file"], tls_cert=pki["server_cert"],
                     tls_key=pki["server_key"])
    assert ServerConfig(host="0.0.0.0", insecure=True).exposure_gaps()
    assert not ServerConfig(host="10.1.2.3", auth_token_file=pki["token_file"], tls_cert=pki["server_cert"],
                            tls_key=pki["server_key"], curve_secret_key=pki["curve_server_secret"]).exposure_gaps()
    assert ServerConfig().loopback and ServerConfig(host="::1").loopback


def test_palm_serve_sighup_revokes_a_token(tmp_path, make_obs):
    """The real command: SIGHUP re-reads --auth-token-file; the removed token is refused, the other works."""
    import signal
    import time

    from palm_client.serve_process import ServeProcess

    tokens = tmp_path / "tokens"
    tokens.write_text(f"{TOKEN_A}\n{TOKEN_B}\n")
    with ServeProcess(["--preset", "tiny", "--random-init", "--auth-token-file", str(tokens), "--zmq-port", "0"],
                      env={"OMP_NUM_THREADS": "1"}) as srv:
        a = PolicyClient.connect(srv.url, token=TOKEN_A)
        b = PolicyClient.connect(srv.url, token=TOKEN_B)
        ep_b = b.reset("robot b")
        tokens.write_text(f"{TOKEN_A}\n")
        srv.proc.send_signal(signal.SIGHUP)
        deadline = time.monotonic() + 10
        while True:
            try:
                ep_b.act(*make_obs(0))
            except errors.Unauthenticated:
                break
            assert time.monotonic() < deadline, "the token was not revoked by SIGHUP"
            time.sleep(0.2)
        _step(a.reset("robot a"), make_obs)
        a.close()
        b.close()
