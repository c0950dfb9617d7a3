"""gymwire's exceptions, one per gRPC status code the protocol uses, and the mapping both ways.

Servers raise them and the transport turns them into statuses; clients turn statuses back into
them, so ``except gymwire.errors.InvalidArgument`` works the same on both sides.
"""

from __future__ import annotations

import enum
from typing import Any

import gymnasium


class StatusCode(enum.IntEnum):
    """The gRPC status codes, by their numbers on the wire (named as ``grpc.StatusCode`` names
    them; the package does not need grpcio)."""

    OK = 0
    CANCELLED = 1
    UNKNOWN = 2
    INVALID_ARGUMENT = 3
    DEADLINE_EXCEEDED = 4
    NOT_FOUND = 5
    ALREADY_EXISTS = 6
    PERMISSION_DENIED = 7
    RESOURCE_EXHAUSTED = 8
    FAILED_PRECONDITION = 9
    ABORTED = 10
    OUT_OF_RANGE = 11
    UNIMPLEMENTED = 12
    INTERNAL = 13
    UNAVAILABLE = 14
    DATA_LOSS = 15
    UNAUTHENTICATED = 16


class GymwireError(Exception):
    """Base class: a protocol-level failure with a gRPC status code."""

    code: StatusCode = StatusCode.UNKNOWN


class InvalidArgument(GymwireError, ValueError):
    """The request is wrong: shape, dtype, NaN/Inf, bounds, a malformed field."""

    code = StatusCode.INVALID_ARGUMENT


class FailedPrecondition(GymwireError):
    """The session is not in a state for this request."""

    code = StatusCode.FAILED_PRECONDITION


class ResetNeeded(FailedPrecondition, gymnasium.error.ResetNeeded):
    """Step before reset, or after the episode ended (also a ``gymnasium.error.ResetNeeded``)."""


class NotFound(GymwireError, KeyError):
    """An unknown env id or session id."""

    code = StatusCode.NOT_FOUND

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class ResourceExhausted(GymwireError):
    """A limit (sessions, instances, message size) was hit."""

    code = StatusCode.RESOURCE_EXHAUSTED


class Unimplemented(GymwireError, NotImplementedError):
    """The env or server does not support this operation."""

    code = StatusCode.UNIMPLEMENTED


class EnvFailure(GymwireError):
    """The env itself raised while handling a valid request."""

    code = StatusCode.INTERNAL


class Unavailable(GymwireError, ConnectionError):
    """The server cannot be reached or is shutting down."""

    code = StatusCode.UNAVAILABLE


class DeadlineExceeded(GymwireError, TimeoutError):
    """No reply within the deadline."""

    code = StatusCode.DEADLINE_EXCEEDED


class Unauthenticated(GymwireError):
    """The server requires a bearer token and none, or a wrong one, was sent."""

    code = StatusCode.UNAUTHENTICATED


_BY_CODE: dict[int, type[GymwireError]] = {
    int(c.code): c
    for c in (InvalidArgument, FailedPrecondition, NotFound, ResourceExhausted, Unimplemented, EnvFailure, Unavailable,
              DeadlineExceeded, Unauthenticated)
}


def from_status(code: int | Any, message: str) -> GymwireError:
    """The exception for a status received from a peer; ``code`` is its number (or a
    ``grpc.StatusCode``, whose value is ``(number, name)``)."""
    n = int(code.value[0]) if isinstance(getattr(code, "value", None), tuple) else int(code)
    cls = _BY_CODE.get(n, GymwireError)
    if cls is FailedPrecondition and message.startswith("reset needed"):
        cls = ResetNeeded
    err = cls(message)
    if cls is GymwireError:
        err.code = StatusCode(n) if n in StatusCode._value2member_map_ else StatusCode.UNKNOWN
    return err
