"""Helpers for tests and benchmarks that need a real server on loopback.

    with running_server(policy, max_batch=4) as server:
        client = PolicyClient.connect(server.urls["grpc"])

Every transport binds a free port (so suites can run in parallel) unless told otherwise, and the
server is stopped when the block ends.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

from palm_server.config import ServerConfig
from palm_server.server import PolicyServer


@contextlib.contextmanager
def running_server(policy, warmup: bool = True, **overrides) -> Iterator[PolicyServer]:
    """A started PolicyServer on 127.0.0.1 with gRPC, ZeroMQ and websocket on free ports."""
    fields = {"host": "127.0.0.1", "grpc_port": -1, "zmq_port": -1, "ws_port": -1, "log_level": "warning"}
    fields.update(overrides)
    server = PolicyServer(policy, ServerConfig(**fields))
    try:
        server.start(warmup=warmup)
        yield server
    finally:
        server.stop(grace=2.0)


def make_test_credentials(directory, tokens: tuple[str, ...] = ("token-a", "token-b")) -> dict[str, str]:
    """Throwaway credentials for tests and benchmarks on loopback, written under `directory`:

    a CA, a server certificate for 127.0.0.1/localhost and a client certificate (both signed by the
    CA; PEM), CURVE key pairs for the server and one client (zmq.auth files; the client's public key
    in an allow-list directory), and a token file. Returns their paths by name. Needs `cryptography`.
    """
    import datetime
    import ipaddress
    from pathlib import Path

    import zmq.auth
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)

    def name(cn):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def cert(subject, key, issuer, issuer_key, ca=False, san=None, usage=None):
        b = (x509.CertificateBuilder().subject_name(name(subject)).issuer_name(name(issuer))
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=2))
             .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        if san:
            b = b.add_extension(x509.SubjectAlternativeName(san), critical=False)
        if usage:
            b = b.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        return b.sign(issuer_key, hashes.SHA256())

    def write(stem, key, certificate):
        (out / f"{stem}.key").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                             serialization.PrivateFormat.PKCS8,
                                                             serialization.NoEncryption()))
        (out / f"{stem}.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = cert("palm test CA", ca_key, "palm test CA", ca_key, ca=True)
    server_key, client_key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    write("ca", ca_key, ca)
    write("server", server_key, cert("127.0.0.1", server_key, "palm test CA", ca_key,
                                     san=[x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost")],
                                     usage=ExtendedKeyUsageOID.SERVER_AUTH))
    write("client", client_key, cert("palm test client", client_key, "palm test CA", ca_key,
                                     usage=ExtendedKeyUsageOID.CLIENT_AUTH))
    curve = out / "curve"
    clients = out / "curve_clients"
    curve.mkdir(exist_ok=True)
    clients.mkdir(exist_ok=True)
    zmq.auth.create_certificates(str(curve), "server")
    zmq.auth.create_certificates(str(curve), "client")
    (clients / "client.key").write_bytes((curve / "client.key").read_bytes())
    (out / "tokens").write_text("".join(t + "\n" for t in tokens))
    return {"ca": str(out / "ca.pem"), "server_cert": str(out / "server.pem"), "server_key": str(out / "server.key"),
            "client_cert": str(out / "client.pem"), "client_key": str(out / "client.key"),
            "curve_server_secret": str(curve / "server.key_secret"), "curve_server_public": str(curve / "server.key"),
            "curve_client_secret": str(curve / "client.key_secret"), "curve_clients_dir": str(clients),
            "token_file": str(out / "tokens")}


if __name__ == "__main__":  # python -m palm_server.testing DIR: throwaway credentials, their paths as JSON
    import json
    import sys

    print(json.dumps(make_test_credentials(sys.argv[1])))
