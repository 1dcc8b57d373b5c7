"""Typed domain errors with a code; services map codes to HTTP status (STYLE.md, Contracts).

Domain code raises these and never builds HTTP responses. ``shared.service`` turns them into
RFC 9457 problem details; ``shared.clients.base`` turns problem details back into these.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from enum import StrEnum
from typing import Any


class ErrorCode(StrEnum):
    INVALID_INPUT = "invalid_input"          # 422: malformed, out of range, NaN
    NOT_FOUND = "not_found"                  # 404
    CONFLICT = "conflict"                    # 409: idempotence violations, wrong step
    GONE = "gone"                            # 410: a soft-deleted resource
    UNAUTHORIZED = "unauthorized"            # 401
    FORBIDDEN = "forbidden"                  # 403: a token without the scope needed
    PAYLOAD_TOO_LARGE = "payload_too_large"  # 413
    UNSUPPORTED_MEDIA_TYPE = "unsupported_media_type"  # 415: a body that is not JSON
    METHOD_NOT_ALLOWED = "method_not_allowed"  # 405: a method the path does not have
    EMPTY_SELECTION = "empty_selection"      # 422: a training selection with no rows
    CORRUPT_ARTIFACT = "corrupt_artifact"    # 422: a model artifact failed its checks
    UNAVAILABLE = "unavailable"              # 503: a dependency is unreachable
    INTERNAL = "internal"                    # 500


ERROR_CODE_TO_HTTP_STATUS: dict[ErrorCode, int] = {
    ErrorCode.INVALID_INPUT: 422,
    ErrorCode.NOT_FOUND: 404,
    ErrorCode.CONFLICT: 409,
    ErrorCode.GONE: 410,
    ErrorCode.UNAUTHORIZED: 401,
    ErrorCode.FORBIDDEN: 403,
    ErrorCode.PAYLOAD_TOO_LARGE: 413,
    ErrorCode.UNSUPPORTED_MEDIA_TYPE: 415,
    ErrorCode.METHOD_NOT_ALLOWED: 405,
    ErrorCode.EMPTY_SELECTION: 422,
    ErrorCode.CORRUPT_ARTIFACT: 422,
    ErrorCode.UNAVAILABLE: 503,
    ErrorCode.INTERNAL: 500,
}


class EmsError(Exception):
    """Base of every resEMS domain error. ``extra`` lands in the problem-details body."""

    code: ErrorCode = ErrorCode.INTERNAL

    def __init__(self, detail: str, *, code: ErrorCode | None = None, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        if code is not None:
            self.code = code
        self.extra = extra

    @property
    def status(self) -> int:
        return ERROR_CODE_TO_HTTP_STATUS[self.code]


class InvalidInput(EmsError):
    code = ErrorCode.INVALID_INPUT


class NotFound(EmsError):
    code = ErrorCode.NOT_FOUND


class Conflict(EmsError):
    code = ErrorCode.CONFLICT


class Gone(EmsError):
    """A resource that existed and was (soft-)deleted: 410 with what is known about it."""

    code = ErrorCode.GONE


class Unavailable(EmsError):
    code = ErrorCode.UNAVAILABLE


class EmptySelection(EmsError):
    code = ErrorCode.EMPTY_SELECTION


class CorruptArtifact(EmsError):
    code = ErrorCode.CORRUPT_ARTIFACT


_BY_CODE: dict[ErrorCode, type[EmsError]] = {
    ErrorCode.INVALID_INPUT: InvalidInput,
    ErrorCode.NOT_FOUND: NotFound,
    ErrorCode.CONFLICT: Conflict,
    ErrorCode.GONE: Gone,
    ErrorCode.UNAVAILABLE: Unavailable,
    ErrorCode.EMPTY_SELECTION: EmptySelection,
    ErrorCode.CORRUPT_ARTIFACT: CorruptArtifact,
}


def error_from_code(code: str, detail: str, **extra: Any) -> EmsError:
    """Rebuild a typed error from a problem-details ``code`` (used by the HTTP clients)."""
    try:
        ec = ErrorCode(code)
    except ValueError:
        ec = ErrorCode.INTERNAL
    cls = _BY_CODE.get(ec, EmsError)
    return cls(detail, code=ec, **extra)


def validation_summary(errors: Sequence[Mapping[str, Any]]) -> str:
    """One line for a pydantic ``ValidationError.errors()`` list: the first bad field and its
    message, and how many others there are (``zones[2].c_th_kwh_per_k: Input should be
    greater than 0 (and 2 more errors)``). For a command's stderr and a service's log, where a
    multi-line dump of every error hides the first one."""
    if not errors:
        return "invalid input"
    first = errors[0]
    loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in first.get("loc", ()))
    msg = " ".join(str(first.get("msg", "invalid")).removeprefix("Value error, ").split())
    line = f"{loc.removeprefix('.')}: {msg}" if loc else msg
    more = len(errors) - 1
    return line + (f" (and {more} more error{'s' if more > 1 else ''})" if more else "")
