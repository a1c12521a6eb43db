"""Service errors and the one code table: code ↔ HTTP status, code ↔ gRPC status.

Every error the server raises on purpose is a `ServiceError` with a code from `Code`; both
transports translate it with the tables below (the server one way, the SDK in sim/client.py
the other way), so REST, gRPC and the client always agree. wire/status.py carries the same
error as gRPC rich status details and as the REST JSON body.
"""
from __future__ import annotations

import enum

import grpc


class Code(str, enum.Enum):
    INVALID_ARGUMENT = "INVALID_ARGUMENT"
    NOT_FOUND = "NOT_FOUND"
    FAILED_PRECONDITION = "FAILED_PRECONDITION"
    ABORTED = "ABORTED"
    RESOURCE_EXHAUSTED = "RESOURCE_EXHAUSTED"
    UNAUTHENTICATED = "UNAUTHENTICATED"
    DEADLINE_EXCEEDED = "DEADLINE_EXCEEDED"
    UNAVAILABLE = "UNAVAILABLE"
    PAYLOAD_TOO_LARGE = "PAYLOAD_TOO_LARGE"     # HTTP 413; gRPC has no body limit of its own
    INTERNAL = "INTERNAL"


HTTP_STATUS = {
    Code.INVALID_ARGUMENT: 422, Code.NOT_FOUND: 404, Code.FAILED_PRECONDITION: 409,
    Code.ABORTED: 409, Code.RESOURCE_EXHAUSTED: 429, Code.UNAUTHENTICATED: 401,
    Code.DEADLINE_EXCEEDED: 504, Code.UNAVAILABLE: 503, Code.PAYLOAD_TOO_LARGE: 413,
    Code.INTERNAL: 500,
}

GRPC_STATUS = {
    Code.INVALID_ARGUMENT: grpc.StatusCode.INVALID_ARGUMENT,
    Code.NOT_FOUND: grpc.StatusCode.NOT_FOUND,
    Code.FAILED_PRECONDITION: grpc.StatusCode.FAILED_PRECONDITION,
    Code.ABORTED: grpc.StatusCode.ABORTED,
    Code.RESOURCE_EXHAUSTED: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Code.UNAUTHENTICATED: grpc.StatusCode.UNAUTHENTICATED,
    Code.DEADLINE_EXCEEDED: grpc.StatusCode.DEADLINE_EXCEEDED,
    Code.UNAVAILABLE: grpc.StatusCode.UNAVAILABLE,
    Code.PAYLOAD_TOO_LARGE: grpc.StatusCode.RESOURCE_EXHAUSTED,
    Code.INTERNAL: grpc.StatusCode.INTERNAL,
}

# The reverse maps, for answers that carry no code of ours (a proxy's 502, gRPC's own
# statuses). An HTTP status several codes share (409: FAILED_PRECONDITION or ABORTED) maps to
# the first in Code's order; the server's own answers always name their code.
CODE_FOR_HTTP: dict[int, Code] = {}
for _code, _status in HTTP_STATUS.items():
    CODE_FOR_HTTP.setdefault(_status, _code)
CODE_FOR_HTTP.update({400: Code.INVALID_ARGUMENT, 403: Code.UNAUTHENTICATED,
                      405: Code.INVALID_ARGUMENT, 502: Code.UNAVAILABLE})
# every gRPC status that is one of our codes (RESOURCE_EXHAUSTED stays itself, not 413)
CODE_FOR_GRPC: dict[grpc.StatusCode, Code] = {s: c for c, s in GRPC_STATUS.items()
                                              if c is not Code.PAYLOAD_TOO_LARGE}


def code_for_http(status: int) -> Code:
    """The code of an HTTP error answer that names none (5xx → INTERNAL, other 4xx →
    INVALID_ARGUMENT)."""
    return CODE_FOR_HTTP.get(status, Code.INTERNAL if status >= 500 else Code.INVALID_ARGUMENT)


class ServiceError(Exception):
    def __init__(self, code: Code, message: str, field: str | None = None,
                 retry_after_s: float | None = None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.field = field
        self.retry_after_s = retry_after_s

    @property
    def http_status(self) -> int:
        return HTTP_STATUS[self.code]

    @property
    def grpc_status(self) -> grpc.StatusCode:
        return GRPC_STATUS[self.code]

    def to_dict(self) -> dict:
        """The REST error body's "error" object (the JSON of vldrive.v1.Error)."""
        d = {"code": self.code.value, "message": self.message}
        if self.field:
            d["field"] = self.field
        if self.retry_after_s is not None:
            d["retry_after_s"] = float(self.retry_after_s)
        return d

    def __repr__(self) -> str:
        return f"ServiceError({self.code.value}, {self.message!r})"


def invalid(field: str, message: str) -> ServiceError:
    """INVALID_ARGUMENT whose message starts with the field name."""
    return ServiceError(Code.INVALID_ARGUMENT, f"{field}: {message}", field=field)
