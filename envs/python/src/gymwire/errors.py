"""gymwire's exceptions, one per gRPC status code the protocol uses, and the mapping both ways.

Servers raise them and the transport turns them into statuses; clients turn statuses back into
them, so ``except gymwire.errors.InvalidArgument`` works the same on both sides.
"""

from __future__ import annotations

import grpc
import gymnasium


class GymwireError(Exception):
    """Base class: a protocol-level failure with a gRPC status code."""

    code: grpc.StatusCode = grpc.StatusCode.UNKNOWN


class InvalidArgument(GymwireError, ValueError):
    """The request is wrong: shape, dtype, NaN/Inf, bounds, a malformed field."""

    code = grpc.StatusCode.INVALID_ARGUMENT


class FailedPrecondition(GymwireError):
    """The session is not in a state for this request."""

    code = grpc.StatusCode.FAILED_PRECONDITION


class ResetNeeded(FailedPrecondition, gymnasium.error.ResetNeeded):
    """Step before reset, or after the episode ended (also a ``gymnasium.error.ResetNeeded``)."""


class NotFound(GymwireError, KeyError):
    """An unknown env id or session id."""

    code = grpc.StatusCode.NOT_FOUND

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class ResourceExhausted(GymwireError):
    """A limit (sessions, instances, message size) was hit."""

    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class Unimplemented(GymwireError, NotImplementedError):
    """The env or server does not support this operation."""

    code = grpc.StatusCode.UNIMPLEMENTED


class EnvFailure(GymwireError):
    """The env itself raised while handling a valid request."""

    code = grpc.StatusCode.INTERNAL


class Unavailable(GymwireError, ConnectionError):
    """The server cannot be reached or is shutting down."""

    code = grpc.StatusCode.UNAVAILABLE


class DeadlineExceeded(GymwireError, TimeoutError):
    """No reply within the deadline."""

    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unauthenticated(GymwireError):
    """The server requires a bearer token and none, or a wrong one, was sent."""

    code = grpc.StatusCode.UNAUTHENTICATED


_BY_CODE: dict[int, type[GymwireError]] = {
    c.code.value[0]: c
    for c in (InvalidArgument, FailedPrecondition, NotFound, ResourceExhausted, Unimplemented, EnvFailure, Unavailable,
              DeadlineExceeded, Unauthenticated)
}


def from_status(code: int | grpc.StatusCode, message: str) -> GymwireError:
    """The exception for a status received from a peer."""
    n = code.value[0] if isinstance(code, grpc.StatusCode) else int(code)
    cls = _BY_CODE.get(n, GymwireError)
    if cls is FailedPrecondition and message.startswith("reset needed"):
        cls = ResetNeeded
    err = cls(message)
    if cls is GymwireError:
        err.code = next((c for c in grpc.StatusCode if c.value[0] == n), grpc.StatusCode.UNKNOWN)
    return err
