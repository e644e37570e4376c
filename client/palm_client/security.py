"""The client's side of palm-serve's security: tokens, TLS and CURVE, and the shared CLI options.

URLs stay `grpc://HOST:PORT` and `zmq://HOST:PORT`; security is given explicitly (one style, so a
URL never hides whether a call is encrypted):

    PolicyClient.connect("grpc://robot-server:50051", token=TOKEN, tls_ca="ca.pem")
    PolicyClient.connect("grpc://robot-server:50051", token=TOKEN, tls_ca="ca.pem",
                         tls_cert="client.pem", tls_key="client.key")          # mutual TLS
    PolicyClient.connect("zmq://robot-server:5555", token=TOKEN,
                         curve_server_key="server.key", curve_client_key="client.key_secret")

`tls_ca` turns TLS on for gRPC; `curve_server_key` (the server's public key: a .key file or its
40-character z85 text) turns CURVE on for ZeroMQ; without `curve_client_key` the client makes a
throwaway key pair (enough for a server that allows any key). Harness CLIs share the flags:
`add_connection_args(parser)` adds them, `connect_from_args(args, url)` connects with them.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, field
from pathlib import Path

TOKEN_ENV = "PALM_TOKEN"  # read when no --token-file is given (a token never goes on a command line)


@dataclass
class ClientSecurity:
    token: str | None = field(default=None, repr=False)  # never printed
    tls_ca: str | None = None           # PEM CA bundle that signed the server's certificate
    tls_cert: str | None = None         # PEM client certificate (mutual TLS)
    tls_key: str | None = None          # its PEM private key
    tls_server_name: str | None = None  # the name to check in the server's certificate, if not the URL host
    curve_server_key: str | None = None  # the server's CURVE public key: a .key file or z85 text
    curve_client_key: str | None = None  # this client's zmq.auth .key_secret file

    def __post_init__(self):
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("tls_key: tls_cert and tls_key go together (mutual TLS)")
        if self.tls_cert and not self.tls_ca:
            raise ValueError("tls_ca: mutual TLS needs tls_ca too (the CA of the server's certificate)")
        if self.curve_client_key and not self.curve_server_key:
            raise ValueError("curve_server_key: a CURVE client key needs the server's public key")
        if self.token is not None and (not self.token or any(c in self.token for c in "\r\n")):
            raise ValueError("token: expected one non-empty line")

    def check_for(self, scheme: str) -> None:
        """Only TLS options for a ZeroMQ URL (or only CURVE for gRPC) is a mistake that would leave the
        connection unencrypted: say so. Both kinds together (one security for a pool of both) is fine."""
        if scheme == "zmq" and self.tls_ca and not self.curve_server_key:
            raise ValueError("tls_ca: ZeroMQ is encrypted with CURVE (curve_server_key), not TLS")
        if scheme == "grpc" and self.curve_server_key and not self.tls_ca:
            raise ValueError("curve_server_key: gRPC is encrypted with TLS (tls_ca), not CURVE")

    def grpc_credentials(self):
        """grpc.ChannelCredentials for TLS, or None for a plain channel."""
        if not self.tls_ca:
            return None
        import grpc

        read = lambda p: Path(p).read_bytes() if p else None  # noqa: E731
        return grpc.ssl_channel_credentials(root_certificates=read(self.tls_ca), private_key=read(self.tls_key),
                                            certificate_chain=read(self.tls_cert))

    def curve_keys(self) -> tuple[bytes, bytes, bytes] | None:
        """(server public, client public, client secret) z85 keys, or None without CURVE."""
        if not self.curve_server_key:
            return None
        import zmq
        import zmq.auth

        server = self.curve_server_key
        if Path(server).is_file():
            server_public, _ = zmq.auth.load_certificate(server)
        elif len(server) == 40:
            server_public = server.encode()
        else:
            raise ValueError(f"curve_server_key: expected a .key file or 40 z85 characters, got {server[:60]!r}")
        if self.curve_client_key:
            public, secret = zmq.auth.load_certificate(self.curve_client_key)
            if secret is None:
                raise ValueError(f"curve_client_key: {self.curve_client_key} holds no secret key (.key_secret)")
        else:
            public, secret = zmq.curve_keypair()
        return server_public, public, secret


# ---------------------------------------------------------------- the harness CLIs' shared options

def add_connection_args(parser: argparse.ArgumentParser) -> None:
    """The security flags of every harness CLI (palm-sim, palm-eval, palm-xarm, palm-libero, palm-bench)."""
    g = parser.add_argument_group("server security (README \"Security\")")
    g.add_argument("--token-file", metavar="FILE", help=f"file whose first line is the token (default: ${TOKEN_ENV})")
    g.add_argument("--tls-ca", metavar="PEM", help="gRPC over TLS: the CA that signed the server's certificate")
    g.add_argument("--tls-cert", metavar="PEM", help="mutual TLS: this client's certificate (with --tls-key)")
    g.add_argument("--tls-key", metavar="PEM", help="mutual TLS: this client's private key")
    g.add_argument("--tls-server-name", metavar="NAME", help="the name the server's certificate holds, when the URL "
                   "uses another (e.g. a container reaching itself on 127.0.0.1)")
    g.add_argument("--curve-server-key", metavar="KEY", help="ZeroMQ over CURVE: the server's public key "
                   "(.key file or z85 text)")
    g.add_argument("--curve-client-key", metavar="FILE", help="ZeroMQ over CURVE: this client's .key_secret file "
                   "(default: a throwaway key pair)")
    many = parser.add_argument_group("many replicas (README \"Scaling out\")")
    many.add_argument("--failover", choices=["raise", "recover"], default=None,
                      help="when an episode's replica is lost: raise (the default: stop) or recover (re-open it on "
                           "another replica of a --server list grpc://H1:P1,H2:P2, or through an Envoy front)")


def security_from_args(args: argparse.Namespace) -> ClientSecurity:
    """The ClientSecurity of `add_connection_args`'s flags (a UsageError naming the flag when one is wrong)."""
    from palm_client.usage import UsageError

    token = os.environ.get(TOKEN_ENV) or None
    path = getattr(args, "token_file", None)
    if path:
        try:
            token = Path(path).read_text().split("\n")[0].strip()
        except OSError as exc:
            raise UsageError("--token-file", f"cannot read {path} ({exc.strerror})") from None
        if not token:
            raise UsageError("--token-file", f"{path} is empty; expected the token on its first line")
    for flag in ("tls_ca", "tls_cert", "tls_key", "curve_client_key"):
        value = getattr(args, flag, None)
        if value and not Path(value).is_file():
            raise UsageError("--" + flag.replace("_", "-"), f"no such file: {value}")
    try:
        return ClientSecurity(token=token, tls_ca=getattr(args, "tls_ca", None),
                              tls_cert=getattr(args, "tls_cert", None), tls_key=getattr(args, "tls_key", None),
                              tls_server_name=getattr(args, "tls_server_name", None),
                              curve_server_key=getattr(args, "curve_server_key", None),
                              curve_client_key=getattr(args, "curve_client_key", None))
    except ValueError as exc:
        field, _, message = str(exc).partition(": ")
        raise UsageError("--" + field.replace("_", "-"), message) from None


def connect_from_args(args: argparse.Namespace, url: str, wait_s: float = 0.0, flag: str = "--server",
                      prog: str | None = None, **kwargs):
    """Connect a harness CLI to `url` with the flags of `add_connection_args` (palm_client.usage.connect:
    a bad or silent server is one line naming `flag`)."""
    from palm_client.usage import connect

    if getattr(args, "failover", None):
        kwargs.setdefault("failover", args.failover)
    return connect(url, wait_s, flag=flag, prog=prog, security=security_from_args(args), **kwargs)
