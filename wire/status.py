"""One error, three carriers: the gRPC status with rich details, the REST JSON body, the Drive
stream's in-band `StepResponse.error`. All three hold a vldrive.v1.Error's fields: code (ours,
wire/errors.py), message (starts with the field), field, retry_after_s.

Over gRPC the status (the code's gRPC status, the message) carries `google.rpc.Status` details
(grpcio-status, trailing metadata `grpc-status-details-bin`): `ErrorInfo` (reason = our code,
domain "vldrive.v1": RESOURCE_EXHAUSTED and PAYLOAD_TOO_LARGE share a gRPC status),
`BadRequest` with one field violation when the error names a field, and `RetryInfo` when a
retry can succeed later. A `retry-after` trailing entry (whole seconds) stays for clients that
read no details.
"""
from __future__ import annotations

import math

import grpc
from google.protobuf import any_pb2, duration_pb2
from google.rpc import error_details_pb2, status_pb2
from grpc_status import rpc_status

from .errors import GRPC_STATUS, ServiceError
from .v1 import policy_pb2 as pb

DOMAIN = "vldrive.v1"
DETAILS_KEY = "grpc-status-details-bin"


def retry_after_header(retry_after_s: float) -> str:
    """Whole seconds, at least 1 (HTTP Retry-After, gRPC `retry-after`)."""
    return str(max(1, round(retry_after_s)))


def error_msg(e: ServiceError) -> "pb.Error":
    """The Error message of a ServiceError (REST body, Drive in-band error)."""
    m = pb.Error(code=e.code.value, message=e.message)
    if e.field:
        m.field = e.field
    if e.retry_after_s is not None:
        m.retry_after_s = float(e.retry_after_s)
    return m


def error_response(e: ServiceError) -> "pb.ErrorResponse":
    return pb.ErrorResponse(error=error_msg(e))


def to_grpc_status(e: ServiceError) -> grpc.Status:
    """The status to `context.abort_with_status` with: code, message and rich details."""
    details = [error_details_pb2.ErrorInfo(reason=e.code.value, domain=DOMAIN)]
    if e.field:
        details.append(error_details_pb2.BadRequest(field_violations=[
            error_details_pb2.BadRequest.FieldViolation(field=e.field, description=e.message)]))
    if e.retry_after_s is not None:
        secs = max(0.0, float(e.retry_after_s))
        whole = math.floor(secs)
        details.append(error_details_pb2.RetryInfo(retry_delay=duration_pb2.Duration(
            seconds=whole, nanos=int(round((secs - whole) * 1e9)) % 1_000_000_000)))
    st = status_pb2.Status(code=GRPC_STATUS[e.code].value[0], message=e.message)
    for d in details:
        a = any_pb2.Any()
        a.Pack(d)
        st.details.append(a)
    status = rpc_status.to_status(st)
    if e.retry_after_s is not None:
        status = _Status(status.code, status.details, tuple(status.trailing_metadata) + (
            ("retry-after", retry_after_header(e.retry_after_s)),))
    return status


class _Status(grpc.Status):
    def __init__(self, code, details, trailing_metadata):
        self.code, self.details, self.trailing_metadata = code, details, trailing_metadata


def _items(metadata):
    """(key, value) pairs of sync (tuples) or grpc.aio (Metadata) trailing metadata."""
    if metadata is None:
        return ()
    if hasattr(metadata, "keys") and hasattr(metadata, "get_all"):
        return [(k, v) for k in dict.fromkeys(metadata.keys()) for v in metadata.get_all(k)]
    return list(metadata)


def from_grpc(status: grpc.StatusCode | None, details: str,
              trailing_metadata) -> "pb.Error | None":
    """The Error a gRPC status carries in its rich details; None when it carries none (not the
    server's own error: a transport failure, a proxy, gRPC's own limits)."""
    rich = None
    for k, v in _items(trailing_metadata):
        if k == DETAILS_KEY:
            try:
                rich = status_pb2.Status.FromString(v)
            except Exception:                        # noqa: BLE001 (not ours)
                return None
    if rich is None or (status is not None and rich.code != status.value[0]):
        return None
    out = pb.Error(message=rich.message or details or "")
    for a in rich.details:
        if a.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
            info = error_details_pb2.ErrorInfo()
            a.Unpack(info)
            if info.domain == DOMAIN:
                out.code = info.reason
        elif a.Is(error_details_pb2.BadRequest.DESCRIPTOR):
            br = error_details_pb2.BadRequest()
            a.Unpack(br)
            if br.field_violations:
                out.field = br.field_violations[0].field
        elif a.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            ri = error_details_pb2.RetryInfo()
            a.Unpack(ri)
            out.retry_after_s = ri.retry_delay.seconds + ri.retry_delay.nanos / 1e9
    if not out.code:
        return None
    return out


__all__ = ["DOMAIN", "DETAILS_KEY", "error_msg", "error_response", "to_grpc_status",
           "from_grpc", "retry_after_header"]
