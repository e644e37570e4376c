"""Who is calling: tokens (every transport) and the ZeroMQ CURVE allow-list, in one place.

A credential is a short stable name for one accepted token (`token-<sha256 prefix>`), or
`anonymous` when the server runs without `--auth-token-file`. Transports pass the caller's token
(gRPC metadata `authorization: Bearer T`, the ZeroMQ message's `token` key, the websocket
handshake's `Authorization: Bearer T` or openpi's `Api-Key T`) to `Authenticator.credential`, and
hand the credential to the core, which makes it the owner of the episodes it opens.

Tokens are compared in constant time against every accepted token. `reload()` (palm-serve runs it
on SIGHUP) re-reads the token file and the CURVE directory, so a credential can be revoked without
a restart: its next call is UNAUTHENTICATED. A file that cannot be read on reload keeps the old set.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import threading
from pathlib import Path

from palm_client.errors import Unauthenticated
from palm_server.episodes import ANONYMOUS

log = logging.getLogger("palm_server")
MAX_TOKEN_CHARS = 4096
_SCHEMES = ("bearer ", "api-key ")  # openpi-client sends "Api-Key T"


def credential_name(token: str) -> str:
    return "token-" + hashlib.sha256(token.encode()).hexdigest()[:12]


def read_tokens(path: str | Path) -> dict[str, str]:
    """token -> credential name, from a file of one token a line (blank lines and # comments skipped)."""
    tokens = {}
    for line in Path(path).read_text().splitlines():
        token = line.strip()
        if token and not token.startswith("#"):
            tokens[token] = credential_name(token)
    if not tokens:
        raise ValueError(f"auth_token_file: {path} holds no token (one token a line)")
    return tokens


def read_curve_clients(directory: str | Path) -> set[bytes]:
    """The z85 public keys of the allowed ZeroMQ clients (the .key files of `zmq.auth`)."""
    import zmq.auth

    path = Path(directory)
    if not path.is_dir():
        raise ValueError(f"curve_clients_dir: {path} is not a directory of client .key files")
    return set(zmq.auth.load_certificates(str(path)))


class Authenticator:
    def __init__(self, token_file: str | None = None, curve_clients_dir: str | None = None):
        self.token_file = token_file
        self.curve_clients_dir = curve_clients_dir
        self._lock = threading.Lock()
        self._tokens: list[tuple[bytes, str]] = []
        self.curve_clients: set[bytes] = set()
        self.on_reload: list = []  # callables run after each reload (the ZeroMQ authenticator)
        self.reload(strict=True)

    @property
    def enabled(self) -> bool:
        return self.token_file is not None

    def reload(self, strict: bool = False) -> None:
        """Re-read the token file and the CURVE directory (SIGHUP). `strict`: raise instead of keeping the old set."""
        try:
            tokens = read_tokens(self.token_file) if self.token_file else {}
            clients = read_curve_clients(self.curve_clients_dir) if self.curve_clients_dir else set()
        except (OSError, ValueError) as exc:
            if strict:
                raise ValueError(str(exc)) from None
            log.error("event=auth_reload_failed error=%r (the previous credentials stay in force)", str(exc))
            return
        with self._lock:
            self._tokens = [(t.encode(), name) for t, name in tokens.items()]
            self.curve_clients = clients
        for hook in self.on_reload:
            hook()
        log.info("event=auth_loaded tokens=%d curve_clients=%d", len(tokens), len(clients))

    def credential(self, token: str | None) -> str:
        """The credential of `token`, or Unauthenticated. Without a token file every caller is anonymous."""
        if not self.enabled:
            return ANONYMOUS
        if not token:
            raise Unauthenticated("token: this server requires a token (gRPC metadata \"authorization: Bearer "
                                  "TOKEN\", the ZeroMQ message's \"token\" key, or the websocket "
                                  "Authorization header)")
        given = str(token)[:MAX_TOKEN_CHARS].encode()
        with self._lock:
            tokens = self._tokens
        found = None
        for accepted, name in tokens:  # every token compared, in constant time each
            if hmac.compare_digest(given, accepted):
                found = name
        if found is None:
            raise Unauthenticated("token: not accepted by this server (wrong or revoked)")
        return found

    def credential_from_header(self, header: str | None) -> str:
        """The credential of an `Authorization` header value: "Bearer TOKEN" or openpi's "Api-Key TOKEN"."""
        token = None
        if header:
            for scheme in _SCHEMES:
                if header[: len(scheme)].lower() == scheme:
                    token = header[len(scheme):].strip()
        return self.credential(token)

    def curve_allowed(self, public_key_z85: bytes | str | None) -> bool:
        """Is this ZeroMQ peer's CURVE key still on the allow-list (a revoked key fails on its next request)?"""
        if not self.curve_clients_dir:
            return True
        if isinstance(public_key_z85, str):
            public_key_z85 = public_key_z85.encode()
        with self._lock:
            return public_key_z85 in self.curve_clients
