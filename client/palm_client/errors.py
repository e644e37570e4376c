"""Typed errors of the PALM policy protocol, shared by the client and the server.

Each error carries a gRPC status code name (`code`) and the server's message, which names the
field at fault and what was expected. Both transports carry the same code names: gRPC as its
status code, ZeroMQ as `{"error": {"code": ..., "message": ...}}`.
"""

from __future__ import annotations


class PolicyError(Exception):
    """Base class: `code` is the gRPC status code name, `message` the explanation."""

    code = "UNKNOWN"

    def __init__(self, message: str, code: str | None = None):
        if code is not None:
            self.code = code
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
                                       DeadlineExceeded, Unavailable, Internal)}


def from_code(code: str, message: str) -> PolicyError:
    """The typed error for a gRPC status code name; unknown names give a plain PolicyError."""
    cls = _BY_CODE.get(code)
    if cls is not None:
        return cls(message)
    return PolicyError(message, code=code)
