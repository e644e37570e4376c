"""Typed errors of the PALM policy protocol, shared by the client and the server.

Each error carries a gRPC status code name (`code`) and the server's message, which names the
field at fault and what was expected. Both transports carry the same code names: gRPC as its
status code, ZeroMQ as `{"error": {"code": ..., "message": ...}}`.
"""

from __future__ import annotations

import reprlib

MAX_MESSAGE_CHARS = 1024  # an error message longer than this is cut (it may echo client data)
MAX_SHOWN_CHARS = 64      # a client value quoted inside a message or a log line is cut to this


def clipped(text, limit: int = MAX_SHOWN_CHARS) -> str:
    """`str(text)` cut to `limit` characters (for names a client chose: keys, cameras, ids)."""
    text = str(text)
    return text if len(text) <= limit else f"{text[:limit]}...({len(text)} chars)"


def shown(value, limit: int = MAX_SHOWN_CHARS) -> str:
    """A short repr of a client value, for errors and logs: strings cut, containers elided, bytes as a length."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"<{len(value)} bytes>"
    r = reprlib.Repr()  # python 3.10: no keyword arguments
    r.maxstring = r.maxother = limit
    r.maxlist = r.maxtuple = r.maxdict = r.maxset = 6
    r.maxlevel = 3
    text = r.repr(value)
    if isinstance(value, str) and len(value) > limit:
        text += f"({len(value)} chars)"
    return text if len(text) <= 2 * limit else text[: 2 * limit] + "..."


class PolicyError(Exception):
    """Base class: `code` is the gRPC status code name, `message` the explanation."""

    code = "UNKNOWN"

    def __init__(self, message: str, code: str | None = None):
        if code is not None:
            self.code = code
        if len(message) > MAX_MESSAGE_CHARS:
            message = message[:MAX_MESSAGE_CHARS] + f"...(cut from {len(message)} chars)"
        super().__init__(f"{self.code}: {message}")
        self.message = message


class InvalidArgument(PolicyError):
    """The request is malformed: a missing camera, a wrong shape or dtype, a NaN state..."""

    code = "INVALID_ARGUMENT"


class NotFound(PolicyError):
    """The episode id is unknown, ended, expired (TTL) or evicted (LRU)."""

    code = "NOT_FOUND"


class FailedPrecondition(PolicyError):
    """The request is well formed but out of order: an older seq, an Act already in flight."""

    code = "FAILED_PRECONDITION"


class ResourceExhausted(PolicyError):
    """A cap was hit: message size, open episodes or queue depth."""

    code = "RESOURCE_EXHAUSTED"


class Unauthenticated(PolicyError):
    """No credential, or one the server does not accept (a wrong, revoked or missing token)."""

    code = "UNAUTHENTICATED"


class PermissionDenied(PolicyError):
    """The caller may not do this: importing an episode exported by another credential."""

    code = "PERMISSION_DENIED"


class DeadlineExceeded(PolicyError):
    """The request's deadline passed before the model could serve it (or the client timed out)."""

    code = "DEADLINE_EXCEEDED"


class Unavailable(PolicyError):
    """The server is not reachable, not warmed up yet, or shutting down."""

    code = "UNAVAILABLE"


class Internal(PolicyError):
    """The server failed while serving a valid request (a bug: please report the message)."""

    code = "INTERNAL"


class ProtocolError(PolicyError):
    """The server speaks another protocol version, or sent a reply this client cannot read."""

    code = "PROTOCOL"


_BY_CODE = {cls.code: cls for cls in (InvalidArgument, NotFound, FailedPrecondition, ResourceExhausted,
                                       Unauthenticated, PermissionDenied, DeadlineExceeded, Unavailable, Internal)}


def from_code(code: str, message: str) -> PolicyError:
    """The typed error for a gRPC status code name; unknown names give a plain PolicyError."""
    cls = _BY_CODE.get(code)
    if cls is not None:
        return cls(message)
    return PolicyError(message, code=code)
