"""Client SDK of the VLDrive policy server: REST (httpx) and gRPC (generated stubs), sync and async.

    from sim.client import Client, Frame
    with Client("http://127.0.0.1:8000") as c:          # or Client("127.0.0.1:50051", "grpc")
        s = c.create_session("Turn left at the next intersection.")
        r = c.step(s.session_id, 0, Frame(cameras=cams, lidar=points, speed=3.2))
        r.waypoints            # (5, 2) float64, LMDrive's model frame: x right, forward = -y

Every failure is a `VLDriveError` subclass named after its status code (`NotFound`,
`InvalidArgument`, ...) carrying `code`, `message`, `field`, `http_status` (REST only) and
`retry_after_s`. A connection that cannot be made or breaks is a `TransportError` (a subclass
of `Unavailable`); a client-side timeout is a `DeadlineExceeded` with `http_status None`.

Both transports carry the server's error whole (wire/status.py): the REST body
`{"error": {"code", "message", "field", "retry_after_s"}}`, gRPC's rich status details
(`ErrorInfo` reason = code, `BadRequest` field violation, `RetryInfo`), a Drive stream's
in-band `StepResponse.error`; so `code`, `field` and `retry_after_s` are the same on both. An
answer that is not the server's (a proxy's 502, gRPC's own limits) is typed by wire/errors.py's
reverse tables.

Answers are parsed once: a REST JSON answer goes through protobuf's JSON mapping
(wire/jsonmap.py) into the same message gRPC returns, and `StepResult` / `SessionInfo` /
`ModelInfo` are built from that message (`from_pb`; `from_json` parses into it first).

Thread-safety: a sync `Client` may be shared by threads on either transport (a gRPC channel and
an `httpx.Client` are both thread-safe; `max_connections` bounds httpx's pool, so size it to the
number of threads stepping at once). A `DriveStream` serialises its own `send`s (one frame in
flight per stream, as the server requires per session); use one stream per vehicle. An
`AsyncClient` belongs to the event loop that first uses it.

Replay (pre-serialised frames): `encode_step_proto(...)` / `encode_step_json(...)` build a body
once; `patch_step_proto(body, session_id, frame_index)` / `patch_step_json(body, frame_index)`
re-target it cheaply (no re-encoding of the sensors), and `step_raw` / `step_msg` /
`DriveStream.send_msg` send it. `AsyncClient.step_fast(session_id, parts, lane=)` is the
load generator's path: the body in pieces, over REST on a keep-alive HTTP/1.1 connection per
lane (vehicle), or gRPC.

Fleets (issue 12): every request for a session carries its id in `x-session-id` (REST: a
header; gRPC: metadata), so a proxy can hash on it. A step that meets UNAVAILABLE (a
connection refused / broken, a replica going away, a 503) is retried with the same frame index
— the server answers an already applied index with the answer it gave, so a retry is never a
second application — up to `retries` times (default 3) with exponential backoff from
`retry_backoff_s`; `retries=0` turns it off. The Drive stream is not retried (a broken stream
is the caller's to reopen).

No torch anywhere: this module needs numpy, pillow, httpx, grpcio and the generated `wire.v1`
stubs only.
"""
from __future__ import annotations

import asyncio
import base64
import io
import json
import queue
import threading
import time
import weakref
from dataclasses import dataclass, field as dc_field
from typing import Any
from urllib.parse import urlsplit

import grpc
import httpx
import numpy as np

from wire import jsonmap
from wire import status as wire_status
from wire.errors import code_for_http
from wire.v1 import policy_pb2 as pb
from wire.v1 import policy_pb2_grpc as pb_grpc

__all__ = [
    "VLDriveError", "NotFound", "FailedPrecondition", "Aborted", "InvalidArgument",
    "ResourceExhausted", "Unauthenticated", "DeadlineExceeded", "Unavailable", "PayloadTooLarge",
    "Internal", "TransportError", "error_for",
    "Frame", "StepResult", "SessionInfo", "ModelInfo",
    "Client", "AsyncClient", "DriveStream", "AsyncDriveStream",
    "encode_image", "lidar_bytes", "step_request", "step_json",
    "encode_step_proto", "encode_frame_proto", "encode_step_json",
    "patch_step_proto", "patch_step_json", "PROTO", "JSON",
]

PROTO = "application/x-protobuf"
JSON = "application/json"
_STEP_PATH = "/vldrive.v1.Policy/Step"
_DRIVE_PATH = "/vldrive.v1.Policy/Drive"
_GRPC_OPTIONS = [("grpc.max_receive_message_length", 64 * 1024 * 1024),
                 ("grpc.max_send_message_length", 64 * 1024 * 1024)]


# ============================================================================ errors
class VLDriveError(Exception):
    """A request the server (or the way to it) refused. `code` is the gRPC status name."""
    code: str = "UNKNOWN"

    def __init__(self, message: str, *, code: str | None = None, field: str | None = None,
                 http_status: int | None = None, retry_after_s: float | None = None):
        super().__init__(message)
        if code is not None:
            self.code = code
        self.message = message
        self.field = field or None
        self.http_status = http_status
        self.retry_after_s = retry_after_s

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(code={self.code!r}, message={self.message!r}, "
                f"field={self.field!r}, http_status={self.http_status!r}, "
                f"retry_after_s={self.retry_after_s!r})")


class NotFound(VLDriveError):
    code = "NOT_FOUND"


class FailedPrecondition(VLDriveError):
    code = "FAILED_PRECONDITION"


class Aborted(VLDriveError):
    code = "ABORTED"


class InvalidArgument(VLDriveError):
    code = "INVALID_ARGUMENT"


class ResourceExhausted(VLDriveError):
    code = "RESOURCE_EXHAUSTED"


class Unauthenticated(VLDriveError):
    code = "UNAUTHENTICATED"


class DeadlineExceeded(VLDriveError):
    code = "DEADLINE_EXCEEDED"


class Unavailable(VLDriveError):
    code = "UNAVAILABLE"


class PayloadTooLarge(VLDriveError):
    code = "PAYLOAD_TOO_LARGE"


class Internal(VLDriveError):
    code = "INTERNAL"


class TransportError(Unavailable):
    """No answer from the server: connection refused / reset, stream broken. code UNAVAILABLE."""


_BY_CODE: dict[str, type[VLDriveError]] = {c.code: c for c in (
    NotFound, FailedPrecondition, Aborted, InvalidArgument, ResourceExhausted, Unauthenticated,
    DeadlineExceeded, Unavailable, PayloadTooLarge, Internal)}


def error_for(code: str, message: str, field: str | None = None, http_status: int | None = None,
              retry_after_s: float | None = None) -> VLDriveError:
    """The typed exception for a status code name (unknown codes → plain VLDriveError)."""
    cls = _BY_CODE.get(code, VLDriveError)
    return cls(message, code=code, field=field, http_status=http_status,
               retry_after_s=retry_after_s)


def _from_error_msg(err: "pb.Error", http_status: int | None = None,
                    retry_after_s: float | None = None) -> VLDriveError:
    """The typed exception of a vldrive.v1.Error (REST body, gRPC details, Drive in-band)."""
    retry = err.retry_after_s if err.HasField("retry_after_s") else retry_after_s
    return error_for(err.code, err.message, err.field if err.HasField("field") else None,
                     http_status, retry)


def _retry_after(value) -> float | None:
    if value is None:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None          # an HTTP date: not something this server sends


def _from_http(resp: httpx.Response) -> VLDriveError:
    status = resp.status_code
    retry = _retry_after(resp.headers.get("retry-after"))
    try:
        err = jsonmap.parse(resp.content, pb.ErrorResponse, strict=False).error
    except Exception:        # noqa: BLE001 (not JSON)
        err = None
    if err is None or not err.code:  # not the server's error body (a proxy, an unknown route)
        return error_for(code_for_http(status).value, f"HTTP {status}: {resp.text[:200]}",
                         None, status, retry)
    return _from_error_msg(err, status, retry)


def _from_httpx_exc(e: Exception, timeout) -> VLDriveError:
    if isinstance(e, httpx.TimeoutException) and not isinstance(e, httpx.ConnectTimeout):
        return DeadlineExceeded(f"client: no answer within {timeout} s ({type(e).__name__})")
    return TransportError(f"transport: {type(e).__name__}: {e}")


def _from_grpc(e: grpc.RpcError, timed_out: bool = False) -> VLDriveError:
    code_fn = getattr(e, "code", None)
    if code_fn is None:
        return TransportError(f"transport: {e!r}")
    status = code_fn()
    details = (e.details() if hasattr(e, "details") else "") or ""
    try:
        md = e.trailing_metadata()
    except Exception:        # noqa: BLE001
        md = None
    name = status.name if status is not None else "UNKNOWN"
    if timed_out:
        return DeadlineExceeded(f"client: no answer in time ({details or name})")
    err = wire_status.from_grpc(status, details, md)
    if err is not None:      # the server's own error, whole
        return _from_error_msg(err)
    # not the server's: gRPC's own statuses
    if name == "DEADLINE_EXCEEDED":
        return DeadlineExceeded(f"client: no answer in time ({details or name})")
    if name == "UNAVAILABLE":
        return TransportError(f"transport: {details or name}")
    if name == "CANCELLED":
        return TransportError(f"transport: call cancelled ({details})")
    if name == "RESOURCE_EXHAUSTED" and "larger than max" in details:
        return PayloadTooLarge(f"body: {details}")
    return error_for(name, details)


# ============================================================================ data
@dataclass
class Frame:
    """What a vehicle sends each tick."""
    cameras: dict[str, Any]        # name -> HxWx3 uint8 (sent JPEG q90 or raw) or encoded bytes
    lidar: Any                     # (N, 4) float32 x, y, z, intensity (model LiDAR frame), or bytes
    speed: float                   # m/s
    timestamp: float = 0.0


@dataclass(eq=False)
class StepResult:
    session_id: str
    frame_index: int
    waypoints: np.ndarray          # (5, 2) float64, model frame: x right, forward = -y
    steer: float
    throttle: float
    brake: bool
    end_probability: float
    end_fired: bool
    kept_tokens: int
    committed: bool
    batch_size: int
    queue_ms: float
    model_ms: float
    total_ms: float

    @classmethod
    def from_pb(cls, m: "pb.StepResponse") -> "StepResult":
        wp = np.array([(w.x, w.y) for w in m.waypoints], dtype=np.float64).reshape(-1, 2)
        t = m.timings
        return cls(m.session_id, int(m.frame_index), wp, float(m.steer), float(m.throttle),
                   bool(m.brake), float(m.end_probability), bool(m.end_fired),
                   int(m.kept_tokens), bool(m.committed), int(m.batch_size),
                   float(t.queue_ms), float(t.model_ms), float(t.total_ms))

    @classmethod
    def from_json(cls, d: dict) -> "StepResult":
        """From a REST JSON answer (parsed into the message first)."""
        return cls.from_pb(jsonmap.from_dict(dict(d), pb.StepResponse, strict=False))


@dataclass
class SessionInfo:
    session_id: str
    vehicle_id: str
    instruction: str
    notices: list[str]
    frames_seen: int
    last_frame_index: int          # -1 before the first step
    cached_frames: int
    cached_tokens: int
    memory_bytes: int
    age_s: float
    idle_s: float
    frame_window: int
    lm_frame_stride: int

    @classmethod
    def from_pb(cls, m: "pb.Session") -> "SessionInfo":
        return cls(m.session_id, m.vehicle_id, m.instruction, list(m.notices),
                   int(m.frames_seen), int(m.last_frame_index), int(m.cached_frames),
                   int(m.cached_tokens), int(m.memory_bytes), float(m.age_s), float(m.idle_s),
                   int(m.options.frame_window), int(m.options.lm_frame_stride))

    @classmethod
    def from_json(cls, d: dict) -> "SessionInfo":
        """From a REST JSON answer (parsed into the message first)."""
        return cls.from_pb(jsonmap.from_dict(dict(d), pb.Session, strict=False))


@dataclass
class ModelInfo:
    preset: str
    dtype: str
    sensor_spec: dict              # as vldrive.config.sensor_spec builds it (sim/sensors.py)
    limits: dict
    parameters: int
    checkpoint: str | None = dc_field(default=None, compare=False)   # its name; None: none

    @classmethod
    def from_pb(cls, m: "pb.ModelInfo") -> "ModelInfo":
        # the one place the SensorSpec / Limits messages become the dicts the simulator uses:
        # their JSON mapping, whose keys are the dict's (tests/test_wire.py round-trips it)
        return cls(m.preset, m.dtype, jsonmap.to_dict(m.sensor_spec), jsonmap.to_dict(m.limits),
                   int(m.parameters), m.checkpoint if m.HasField("checkpoint") else None)

    @classmethod
    def from_json(cls, d: dict) -> "ModelInfo":
        """From a REST JSON answer (parsed into the message first)."""
        return cls.from_pb(jsonmap.from_dict(dict(d), pb.ModelInfo, strict=False))


# ============================================================================ encoding
def _utf8(text) -> bytes:
    return text.encode("utf-8") if isinstance(text, str) else bytes(text)


def _text(text) -> str:
    return text if isinstance(text, str) else bytes(text).decode("utf-8")


def _rgb(img) -> np.ndarray:
    a = np.asarray(img)
    if a.dtype != np.uint8:
        raise TypeError(f"camera image: expected uint8, got {a.dtype}")
    if a.ndim != 3:
        raise ValueError(f"camera image: expected H x W x C, got shape {a.shape}")
    return np.ascontiguousarray(a)


def encode_image(img, quality: int = 90) -> bytes:
    """HxWx3 uint8 → JPEG bytes (PIL, quality 90 by default; deterministic)."""
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(_rgb(img)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def lidar_bytes(lidar) -> bytes:
    """(N, 4) points → little-endian float32 bytes; bytes pass through; None → empty."""
    if lidar is None:
        return b""
    if isinstance(lidar, (bytes, bytearray, memoryview)):
        return bytes(lidar)
    return np.ascontiguousarray(lidar, dtype="<f4").tobytes()


def _check_format(image_format: str) -> None:
    if image_format not in ("jpeg", "raw"):
        raise ValueError(f"image_format: 'jpeg' or 'raw', got {image_format!r}")


def step_request(session_id: str, frame_index: int, frame: Frame, instruction=None, notice=None,
                 deadline_ms: float = 0.0, image_format: str = "jpeg") -> "pb.StepRequest":
    """The StepRequest message of one frame (cameras JPEG-encoded or raw, bytes as given)."""
    _check_format(image_format)
    msg = pb.StepRequest(session_id=session_id or "", frame_index=int(frame_index),
                         timestamp=float(frame.timestamp), speed=float(frame.speed),
                         lidar=lidar_bytes(frame.lidar), deadline_ms=float(deadline_ms))
    for name, img in frame.cameras.items():
        if isinstance(img, (bytes, bytearray, memoryview)):
            msg.cameras[name].encoded = bytes(img)
        elif image_format == "jpeg":
            msg.cameras[name].encoded = encode_image(img)
        else:
            a = _rgb(img)
            r = msg.cameras[name].raw
            r.data = a.tobytes()
            r.height, r.width, r.channels = a.shape
    if instruction is not None:
        msg.instruction = _utf8(instruction)
    if notice is not None:
        msg.notice = _utf8(notice)
    return msg


def step_json(frame_index: int, frame: Frame, instruction=None, notice=None,
              deadline_ms: float = 0.0, image_format: str = "jpeg") -> dict:
    """The JSON body of one frame (payloads base64); `frame_index` is the first key."""
    _check_format(image_format)
    b64 = lambda b: base64.b64encode(b).decode("ascii")  # noqa: E731
    cams = {}
    for name, img in frame.cameras.items():
        if isinstance(img, (bytes, bytearray, memoryview)):
            cams[name] = {"encoded": b64(bytes(img))}
        elif image_format == "jpeg":
            cams[name] = {"encoded": b64(encode_image(img))}
        else:
            a = _rgb(img)
            cams[name] = {"raw": {"data": b64(a.tobytes()), "height": a.shape[0],
                                  "width": a.shape[1], "channels": a.shape[2]}}
    d = {"frame_index": int(frame_index), "timestamp": float(frame.timestamp),
         "speed": float(frame.speed), "cameras": cams, "lidar": b64(lidar_bytes(frame.lidar))}
    if instruction is not None:
        d["instruction"] = _text(instruction)
    if notice is not None:
        d["notice"] = _text(notice)
    if deadline_ms:
        d["deadline_ms"] = float(deadline_ms)
    return d


def encode_step_proto(session_id: str, frame_index: int, frame: Frame, instruction=None,
                      notice=None, deadline_ms: float = 0.0, image_format: str = "jpeg") -> bytes:
    """A serialised StepRequest: the body of REST `x-protobuf` steps and of gRPC Step / Drive."""
    return step_request(session_id, frame_index, frame, instruction, notice, deadline_ms,
                        image_format).SerializeToString()


encode_frame_proto = encode_step_proto     # the name API.md uses


def encode_step_json(frame_index: int, frame: Frame, instruction=None, notice=None,
                     deadline_ms: float = 0.0, image_format: str = "jpeg") -> bytes:
    """A REST JSON step body (bytes), starting with `{"frame_index":` (see patch_step_json)."""
    return json.dumps(step_json(frame_index, frame, instruction, notice, deadline_ms,
                                image_format), separators=(",", ":")).encode()


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def patch_step_proto(body: bytes, session_id: str | None = None,
                     frame_index: int | None = None) -> bytes:
    """Re-target a serialised StepRequest without re-encoding it: protobuf's last-one-wins rule
    for scalar fields, so the fields are appended (always written, even 0 / "")."""
    extra = b""
    if session_id is not None:
        sid = session_id.encode("utf-8")
        extra += b"\x0a" + _varint(len(sid)) + sid          # field 1, length-delimited
    if frame_index is not None:
        extra += b"\x10" + _varint(int(frame_index))        # field 2, varint (int64)
    return bytes(body) + extra


_JSON_HEAD = b'{"frame_index":'


def patch_step_json(body: bytes, frame_index: int) -> bytes:
    """Set the frame index of a body from `encode_step_json` (its first key) without parsing."""
    if not body.startswith(_JSON_HEAD):
        raise ValueError('patch_step_json: body must start with {"frame_index": '
                         '(use encode_step_json)')
    return _JSON_HEAD + str(int(frame_index)).encode() + body[body.index(b",", len(_JSON_HEAD)):]


def _ser(m) -> bytes:
    """gRPC request serializer that also takes pre-serialised bytes."""
    return m if isinstance(m, (bytes, bytearray)) else m.SerializeToString()


def _session_body(msg_cls, session_id: str, kind: str, text) -> "pb.Message":
    return msg_cls(session_id=session_id, **{kind: _utf8(text)})


def _create_msg(instruction, vehicle_id, frame_window, lm_frame_stride):
    return pb.CreateSessionRequest(
        vehicle_id=vehicle_id or "", instruction=_utf8(instruction or ""),
        options=pb.SessionOptions(frame_window=int(frame_window),
                                  lm_frame_stride=int(lm_frame_stride)))


def _create_json(instruction, vehicle_id, frame_window, lm_frame_stride) -> dict:
    return {"vehicle_id": vehicle_id or "", "instruction": _text(instruction or ""),
            "options": {"frame_window": int(frame_window),
                        "lm_frame_stride": int(lm_frame_stride)}}


def _rest_url(url: str) -> str:
    url = url.rstrip("/")
    return url if "://" in url else f"http://{url}"


def _grpc_target(url: str) -> str:
    """"host:port" (a "grpc://" or "http://" prefix is dropped)."""
    for p in ("grpc://", "http://"):
        if url.startswith(p):
            return url[len(p):].rstrip("/")
    return url.rstrip("/")


def _check(transport: str, body: str, image_format: str) -> None:
    if transport not in ("rest", "grpc"):
        raise ValueError(f"transport: 'rest' or 'grpc', got {transport!r}")
    if body not in ("proto", "json"):
        raise ValueError(f"body: 'proto' or 'json', got {body!r}")
    _check_format(image_format)


class _RestCodec:
    """Request building and answer parsing shared by Client and AsyncClient (REST)."""

    def __init__(self, body: str, image_format: str):
        self.proto = body == "proto"
        self.image_format = image_format

    # → (method, path, content bytes | None, headers)
    def create(self, instruction, vehicle_id, frame_window, lm_frame_stride):
        if self.proto:
            return ("POST", "/v1/sessions", _create_msg(instruction, vehicle_id, frame_window,
                                                        lm_frame_stride).SerializeToString(),
                    {"content-type": PROTO})
        return ("POST", "/v1/sessions", json.dumps(_create_json(
            instruction, vehicle_id, frame_window, lm_frame_stride)).encode(),
            {"content-type": JSON})

    def get(self, session_id):
        return ("GET", f"/v1/sessions/{session_id}", None,
                _sid_headers(self._accept(), session_id))

    def delete(self, session_id):
        return ("DELETE", f"/v1/sessions/{session_id}", None,
                _sid_headers(self._accept(), session_id))

    def text(self, session_id, kind, text):
        path = f"/v1/sessions/{session_id}/{kind}"
        if self.proto:
            cls = pb.SetInstructionRequest if kind == "instruction" else pb.AddNoticeRequest
            return ("POST", path, _session_body(cls, session_id, kind, text).SerializeToString(),
                    {"content-type": PROTO, SESSION_HEADER: session_id})
        return ("POST", path, json.dumps({kind: _text(text)}).encode(),
                {"content-type": JSON, SESSION_HEADER: session_id})

    def step(self, session_id, frame_index, frame, instruction, notice, deadline_ms):
        if self.proto:
            body = encode_step_proto(session_id, frame_index, frame, instruction, notice,
                                     deadline_ms, self.image_format)
            return self.step_raw(session_id, body, PROTO)
        body = encode_step_json(frame_index, frame, instruction, notice, deadline_ms,
                                self.image_format)
        return self.step_raw(session_id, body, JSON)

    def step_raw(self, session_id, body, content_type):
        return ("POST", f"/v1/sessions/{session_id}/steps", bytes(body),
                {"content-type": content_type, SESSION_HEADER: session_id})

    def _accept(self):
        return {"accept": PROTO} if self.proto else {"accept": JSON}

    @staticmethod
    def parse(resp: httpx.Response, msg_cls, from_pb, from_json=None):
        """The answer as `msg_cls` (protobuf, or JSON through the JSON mapping) → from_pb.
        (`from_json` is ignored: there is one parser, from the message.)"""
        if resp.status_code >= 400:
            raise _from_http(resp)
        if resp.headers.get("content-type", "").startswith(PROTO):
            return from_pb(msg_cls.FromString(resp.content))
        return from_pb(jsonmap.parse(resp.content, msg_cls, strict=False))


def _http_limits(max_connections: int) -> httpx.Limits:
    return httpx.Limits(max_connections=max_connections,
                        max_keepalive_connections=max_connections)


SESSION_HEADER = "x-session-id"      # the proxy's hash key (REST header, gRPC metadata)


def _sid_headers(headers: dict, session_id: str) -> dict:
    return {**headers, SESSION_HEADER: session_id}


def _retry_delays(retries: int, backoff_s: float):
    """The waits before each retry: backoff, ×2 each time, capped at 2 s."""
    return [min(2.0, backoff_s * 2 ** i) for i in range(max(0, retries))]


def _headers(api_key: str | None) -> dict:
    h = {"user-agent": "vldrive-sim/1"}
    if api_key:
        h["authorization"] = f"Bearer {api_key}"
    return h


# ============================================================================ sync client
class Client:
    """Sync client. url: "http://host:port" for rest, "host:port" for grpc.

    body ("proto" | "json") is REST's body format; image_format ("jpeg" | "raw") how numpy
    camera arrays are sent (bytes are sent as given, as encoded images). timeout: seconds per
    request (None: no limit); in a Drive stream, per frame.
    """

    def __init__(self, url: str, transport: str = "rest", api_key: str | None = None,
                 timeout: float | None = 30.0, body: str = "proto", image_format: str = "jpeg",
                 *, max_connections: int = 100, grpc_options: list | None = None,
                 retries: int = 3, retry_backoff_s: float = 0.1):
        _check(transport, body, image_format)
        if retries < 0 or retry_backoff_s < 0:
            raise ValueError(f"retries / retry_backoff_s: must be >= 0, got {retries} / "
                             f"{retry_backoff_s}")
        self.retries, self.retry_backoff_s = retries, retry_backoff_s
        self.url, self.transport, self.timeout = url, transport, timeout
        self.body, self.image_format = body, image_format
        self._md = (("authorization", f"Bearer {api_key}"),) if api_key else None
        self._http = None
        self._channel = None
        self._streams: "weakref.WeakSet[DriveStream]" = weakref.WeakSet()
        if transport == "rest":
            self._rest = _RestCodec(body, image_format)
            self._http = httpx.Client(base_url=_rest_url(url), timeout=timeout,
                                      headers=_headers(api_key),
                                      limits=_http_limits(max_connections))
        else:
            self._channel = grpc.insecure_channel(_grpc_target(url),
                                                  options=grpc_options or _GRPC_OPTIONS)
            self._stub = pb_grpc.PolicyStub(self._channel)
            self._step_call = self._channel.unary_unary(
                _STEP_PATH, request_serializer=_ser,
                response_deserializer=pb.StepResponse.FromString)
            self._drive_call = self._channel.stream_stream(
                _DRIVE_PATH, request_serializer=_ser,
                response_deserializer=pb.StepResponse.FromString)

    # -- plumbing
    def _send(self, req, msg_cls, from_pb, from_json=None):
        method, path, content, headers = req
        try:
            resp = self._http.request(method, path, content=content, headers=headers)
        except httpx.TransportError as e:
            raise _from_httpx_exc(e, self.timeout) from e
        return _RestCodec.parse(resp, msg_cls, from_pb)

    def _md_for(self, session_id: str | None):
        if not session_id:
            return self._md
        return (*(self._md or ()), (SESSION_HEADER, session_id))

    def _rpc(self, fn, request, session_id: str | None = None):
        try:
            return fn(request, timeout=self.timeout, metadata=self._md_for(session_id))
        except grpc.RpcError as e:
            raise _from_grpc(e) from None

    def _retrying(self, call):
        """call() again on UNAVAILABLE (same request: the same frame index), `retries` times."""
        for wait in _retry_delays(self.retries, self.retry_backoff_s):
            try:
                return call()
            except Unavailable as e:
                time.sleep(max(wait, e.retry_after_s or 0.0))
        return call()

    # -- API
    def model_info(self) -> ModelInfo:
        if self._http is not None:
            return self._send(("GET", "/v1/model", None, self._rest._accept()), pb.ModelInfo,
                              ModelInfo.from_pb)
        return ModelInfo.from_pb(self._rpc(self._stub.GetModel, pb.GetModelRequest()))

    def create_session(self, instruction: str = "", vehicle_id: str = "", frame_window: int = 0,
                       lm_frame_stride: int = 0) -> SessionInfo:
        if self._http is not None:
            return self._send(self._rest.create(instruction, vehicle_id, frame_window,
                                                lm_frame_stride),
                              pb.Session, SessionInfo.from_pb)
        return SessionInfo.from_pb(self._rpc(self._stub.CreateSession, _create_msg(
            instruction, vehicle_id, frame_window, lm_frame_stride)))

    def get_session(self, session_id: str) -> SessionInfo:
        if self._http is not None:
            return self._send(self._rest.get(session_id), pb.Session, SessionInfo.from_pb)
        return SessionInfo.from_pb(self._rpc(self._stub.GetSession,
                                             pb.SessionRef(session_id=session_id), session_id))

    def close_session(self, session_id: str) -> None:
        if self._http is not None:
            self._send(self._rest.delete(session_id), pb.CloseSessionResponse, lambda m: None)
        else:
            self._rpc(self._stub.CloseSession, pb.SessionRef(session_id=session_id), session_id)

    def set_instruction(self, session_id: str, text) -> SessionInfo:
        return self._text_op(session_id, "instruction", text)

    def add_notice(self, session_id: str, text) -> SessionInfo:
        return self._text_op(session_id, "notice", text)

    def _text_op(self, session_id, kind, text) -> SessionInfo:
        if self._http is not None:
            return self._send(self._rest.text(session_id, kind, text), pb.Session,
                              SessionInfo.from_pb)
        if kind == "instruction":
            return SessionInfo.from_pb(self._rpc(self._stub.SetInstruction, _session_body(
                pb.SetInstructionRequest, session_id, kind, text), session_id))
        return SessionInfo.from_pb(self._rpc(self._stub.AddNotice, _session_body(
            pb.AddNoticeRequest, session_id, kind, text), session_id))

    def step(self, session_id: str, frame_index: int, frame: Frame, instruction: str | None = None,
             notice: str | None = None, deadline_ms: float = 0.0) -> StepResult:
        if self._http is not None:
            req = self._rest.step(session_id, frame_index, frame, instruction, notice,
                                  deadline_ms)
            return self._retrying(lambda: self._send(req, pb.StepResponse, StepResult.from_pb))
        return self.step_msg(step_request(session_id, frame_index, frame, instruction, notice,
                                          deadline_ms, self.image_format))

    def step_raw(self, session_id: str, body: bytes, content_type: str = PROTO) -> StepResult:
        """Send a pre-serialised step body (REST: as is, to this session's URL; gRPC: only
        `x-protobuf`, with `session_id` patched in)."""
        if self._http is not None:
            req = self._rest.step_raw(session_id, body, content_type)
            return self._retrying(lambda: self._send(req, pb.StepResponse, StepResult.from_pb))
        if not content_type.startswith(PROTO):
            raise ValueError(f"step_raw over gRPC takes {PROTO} bodies, got {content_type!r}")
        return self._step_grpc(patch_step_proto(body, session_id), session_id)

    def step_msg(self, msg, session_id: str | None = None) -> StepResult:
        """Send a StepRequest (message or serialised bytes). REST: to `session_id`, else the
        message's own; gRPC: `session_id`, when given, is patched into the message."""
        if self._http is not None:
            if isinstance(msg, (bytes, bytearray)):
                if session_id is None:
                    session_id = pb.StepRequest.FromString(msg).session_id
                return self.step_raw(session_id, msg, PROTO)
            return self.step_raw(session_id or msg.session_id, msg.SerializeToString(), PROTO)
        if session_id is not None:
            msg = patch_step_proto(_ser(msg), session_id)
        return self._step_grpc(msg, session_id)

    def _step_grpc(self, msg, session_id: str | None) -> StepResult:
        if session_id is None:
            session_id = (msg.session_id if not isinstance(msg, (bytes, bytearray))
                          else pb.StepRequest.FromString(msg).session_id)
        return StepResult.from_pb(self._retrying(
            lambda: self._rpc(self._step_call, msg, session_id)))

    def drive(self, session_id: str) -> "DriveStream":
        """A gRPC Drive stream for one session (gRPC transport only)."""
        if self._channel is None:
            raise ValueError("drive: the Drive stream needs transport='grpc'")
        s = DriveStream(self, session_id)
        self._streams.add(s)
        return s

    def ready(self) -> bool:
        """REST: GET /readyz is 200; gRPC: the health service says SERVING."""
        try:
            if self._http is not None:
                return self._http.get("/readyz").status_code == 200
            from grpc_health.v1 import health_pb2, health_pb2_grpc
            r = health_pb2_grpc.HealthStub(self._channel).Check(
                health_pb2.HealthCheckRequest(service="vldrive.v1.Policy"),
                timeout=self.timeout)
            return r.status == health_pb2.HealthCheckResponse.SERVING
        except (httpx.TransportError, grpc.RpcError):
            return False

    def close(self) -> None:
        for s in list(self._streams):
            s._abandon()
        if self._http is not None:
            self._http.close()
        if self._channel is not None:
            self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Watchdog:
    """One daemon thread that cancels Drive calls whose current frame has had no answer within
    the client's timeout (a gRPC stream iterator has no per-message timeout of its own)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._armed: dict = {}          # stream -> deadline (monotonic)
        self._wake = threading.Event()
        self._next: float | None = None
        self._thread: threading.Thread | None = None

    def arm(self, stream, deadline: float) -> None:
        with self._lock:
            self._armed[stream] = deadline
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="vldrive-sim-watchdog",
                                                daemon=True)
                self._thread.start()
            wake = self._next is None or deadline < self._next
        if wake:
            self._wake.set()

    def disarm(self, stream) -> None:
        with self._lock:
            self._armed.pop(stream, None)

    def _run(self) -> None:
        while True:
            with self._lock:
                now = time.monotonic()
                expired = [s for s, d in self._armed.items() if d <= now]
                for s in expired:
                    del self._armed[s]
                self._next = min(self._armed.values(), default=None)
                wait = None if self._next is None else max(0.0, self._next - now)
            for s in expired:
                s._expire()
            self._wake.wait(wait)
            self._wake.clear()


_WATCHDOG = _Watchdog()


class DriveStream:
    """A bidirectional Drive stream: `send` one frame, get its answer. A frame the server rejects
    raises its typed error and the stream goes on; a session-level failure (unknown session,
    wrong key) ends it (later sends raise the same error). A frame with no answer within the
    client's timeout cancels the stream (DeadlineExceeded)."""

    def __init__(self, client: Client, session_id: str):
        self.session_id = session_id
        self._timeout = client.timeout
        self._q: "queue.Queue" = queue.Queue()
        self._lock = threading.Lock()
        self._first = True
        self._failed: VLDriveError | None = None
        self._timed_out = False
        self._closed = False
        self._call = client._drive_call(self._requests(self._q),
                                        metadata=client._md_for(session_id))

    @staticmethod
    def _requests(q: "queue.Queue"):
        # no reference to the stream here, so an abandoned stream can be collected (__del__)
        while True:
            m = q.get()
            if m is None:
                return
            yield m

    def __del__(self):
        try:
            self._q.put(None)       # let gRPC's request-consuming thread finish
        except Exception:           # noqa: BLE001 (interpreter shutdown)
            pass

    def send(self, frame_index: int, frame: Frame, instruction: str | None = None,
             notice: str | None = None, deadline_ms: float = 0.0,
             image_format: str = "jpeg") -> StepResult:
        msg = step_request(self.session_id if self._first else "", frame_index, frame,
                           instruction, notice, deadline_ms, image_format)
        return self.send_msg(msg)

    def send_msg(self, msg) -> StepResult:
        """Send a StepRequest message or its serialised bytes (the session id is patched into
        the stream's first message when it has none)."""
        with self._lock:
            if self._failed is not None:
                raise self._failed
            if self._closed:
                raise TransportError("transport: Drive stream is closed")
            if self._first:
                if isinstance(msg, (bytes, bytearray)):
                    msg = patch_step_proto(msg, self.session_id)
                elif not msg.session_id:
                    m2 = pb.StepRequest()
                    m2.CopyFrom(msg)
                    m2.session_id = self.session_id
                    msg = m2
                self._first = False
            self._q.put(msg)
            if self._timeout is not None:
                _WATCHDOG.arm(self, time.monotonic() + self._timeout)
            try:
                resp = next(self._call)
            except StopIteration:
                self._failed = TransportError("transport: Drive stream ended by the server")
                raise self._failed from None
            except grpc.RpcError as e:
                self._failed = _from_grpc(e, timed_out=self._timed_out)
                raise self._failed from None
            finally:
                if self._timeout is not None:
                    _WATCHDOG.disarm(self)
        if resp.HasField("error"):
            raise _from_error_msg(resp.error)
        return StepResult.from_pb(resp)

    def _expire(self) -> None:
        self._timed_out = True
        self._call.cancel()

    def _abandon(self) -> None:
        self._closed = True
        self._q.put(None)

    def close(self) -> None:
        """End the request stream and wait (up to the timeout) for the server to finish it."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._q.put(None)
            if self._failed is not None:
                return
            if self._timeout is not None:
                _WATCHDOG.arm(self, time.monotonic() + self._timeout)
            try:
                for _ in self._call:
                    pass
            except grpc.RpcError:
                pass
            finally:
                _WATCHDOG.disarm(self)

    def __enter__(self) -> "DriveStream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def failed(self) -> VLDriveError | None:
        """The error that ended this stream (every later send raises it); None while it is
        usable, also after a frame the server rejected on its own."""
        return self._failed


# ============================================================================ async client
class AsyncClient:
    """Async client (httpx.AsyncClient / grpc.aio) with Client's methods as coroutines."""

    def __init__(self, url: str, transport: str = "rest", api_key: str | None = None,
                 timeout: float | None = 30.0, body: str = "proto", image_format: str = "jpeg",
                 *, max_connections: int = 100, grpc_options: list | None = None,
                 retries: int = 3, retry_backoff_s: float = 0.1):
        _check(transport, body, image_format)
        if retries < 0 or retry_backoff_s < 0:
            raise ValueError(f"retries / retry_backoff_s: must be >= 0, got {retries} / "
                             f"{retry_backoff_s}")
        self.retries, self.retry_backoff_s = retries, retry_backoff_s
        self.url, self.transport, self.timeout = url, transport, timeout
        self.body, self.image_format = body, image_format
        self._md = (("authorization", f"Bearer {api_key}"),) if api_key else None
        self._grpc_options = grpc_options or _GRPC_OPTIONS
        self._http = None
        self._channel = None
        if transport == "rest":
            self._rest = _RestCodec(body, image_format)
            self._http = httpx.AsyncClient(base_url=_rest_url(url), timeout=timeout,
                                           headers=_headers(api_key),
                                           limits=_http_limits(max_connections))

    def _grpc(self):
        """The grpc.aio channel is made on first use, inside the running event loop."""
        if self._channel is None:
            self._channel = grpc.aio.insecure_channel(_grpc_target(self.url),
                                                      options=self._grpc_options)
            self._stub = pb_grpc.PolicyStub(self._channel)
            self._step_call = self._channel.unary_unary(
                _STEP_PATH, request_serializer=_ser,
                response_deserializer=pb.StepResponse.FromString)
            self._drive_call = self._channel.stream_stream(
                _DRIVE_PATH, request_serializer=_ser,
                response_deserializer=pb.StepResponse.FromString)
        return self._stub

    async def _send(self, req, msg_cls, from_pb, from_json=None):
        method, path, content, headers = req
        try:
            resp = await self._http.request(method, path, content=content, headers=headers)
        except httpx.TransportError as e:
            raise _from_httpx_exc(e, self.timeout) from e
        return _RestCodec.parse(resp, msg_cls, from_pb)

    _md_for = Client._md_for

    async def _rpc(self, name: str, request, session_id: str | None = None):
        stub = self._grpc()
        fn = self._step_call if name == "Step" else getattr(stub, name)
        try:
            return await fn(request, timeout=self.timeout, metadata=self._md_for(session_id))
        except grpc.RpcError as e:
            raise _from_grpc(e) from None

    async def _retrying(self, call):
        """await call() again on UNAVAILABLE (the same request), `retries` times."""
        for wait in _retry_delays(self.retries, self.retry_backoff_s):
            try:
                return await call()
            except Unavailable as e:
                await asyncio.sleep(max(wait, e.retry_after_s or 0.0))
        return await call()

    async def model_info(self) -> ModelInfo:
        if self._http is not None:
            return await self._send(("GET", "/v1/model", None, self._rest._accept()), pb.ModelInfo,
                                    ModelInfo.from_pb)
        return ModelInfo.from_pb(await self._rpc("GetModel", pb.GetModelRequest()))

    async def create_session(self, instruction: str = "", vehicle_id: str = "",
                             frame_window: int = 0, lm_frame_stride: int = 0) -> SessionInfo:
        if self._http is not None:
            return await self._send(self._rest.create(instruction, vehicle_id, frame_window,
                                                      lm_frame_stride),
                                    pb.Session, SessionInfo.from_pb)
        return SessionInfo.from_pb(await self._rpc("CreateSession", _create_msg(
            instruction, vehicle_id, frame_window, lm_frame_stride)))

    async def get_session(self, session_id: str) -> SessionInfo:
        if self._http is not None:
            return await self._send(self._rest.get(session_id), pb.Session, SessionInfo.from_pb)
        return SessionInfo.from_pb(await self._rpc("GetSession",
                                                   pb.SessionRef(session_id=session_id),
                                                   session_id))

    async def close_session(self, session_id: str) -> None:
        if self._http is not None:
            await self._send(self._rest.delete(session_id), pb.CloseSessionResponse,
                             lambda m: None)
        else:
            await self._rpc("CloseSession", pb.SessionRef(session_id=session_id), session_id)

    async def set_instruction(self, session_id: str, text) -> SessionInfo:
        return await self._text_op(session_id, "instruction", text)

    async def add_notice(self, session_id: str, text) -> SessionInfo:
        return await self._text_op(session_id, "notice", text)

    async def _text_op(self, session_id, kind, text) -> SessionInfo:
        if self._http is not None:
            return await self._send(self._rest.text(session_id, kind, text), pb.Session,
                                    SessionInfo.from_pb)
        if kind == "instruction":
            return SessionInfo.from_pb(await self._rpc("SetInstruction", _session_body(
                pb.SetInstructionRequest, session_id, kind, text), session_id))
        return SessionInfo.from_pb(await self._rpc("AddNotice", _session_body(
            pb.AddNoticeRequest, session_id, kind, text), session_id))

    async def step(self, session_id: str, frame_index: int, frame: Frame,
                   instruction: str | None = None, notice: str | None = None,
                   deadline_ms: float = 0.0) -> StepResult:
        if self._http is not None:
            req = self._rest.step(session_id, frame_index, frame, instruction, notice,
                                  deadline_ms)
            return await self._retrying(
                lambda: self._send(req, pb.StepResponse, StepResult.from_pb))
        return await self.step_msg(step_request(session_id, frame_index, frame, instruction,
                                                notice, deadline_ms, self.image_format))

    async def step_raw(self, session_id: str, body: bytes,
                       content_type: str = PROTO) -> StepResult:
        if self._http is not None:
            req = self._rest.step_raw(session_id, body, content_type)
            return await self._retrying(
                lambda: self._send(req, pb.StepResponse, StepResult.from_pb))
        if not content_type.startswith(PROTO):
            raise ValueError(f"step_raw over gRPC takes {PROTO} bodies, got {content_type!r}")
        return await self._step_grpc(patch_step_proto(body, session_id), session_id)

    async def step_msg(self, msg, session_id: str | None = None) -> StepResult:
        if self._http is not None:
            if isinstance(msg, (bytes, bytearray)):
                if session_id is None:
                    session_id = pb.StepRequest.FromString(msg).session_id
                return await self.step_raw(session_id, msg, PROTO)
            return await self.step_raw(session_id or msg.session_id, msg.SerializeToString(),
                                       PROTO)
        if session_id is not None:
            msg = patch_step_proto(_ser(msg), session_id)
        return await self._step_grpc(msg, session_id)

    async def _step_grpc(self, msg, session_id: str | None) -> StepResult:
        if session_id is None:
            session_id = (msg.session_id if not isinstance(msg, (bytes, bytearray))
                          else pb.StepRequest.FromString(msg).session_id)
        return StepResult.from_pb(await self._retrying(
            lambda: self._rpc("Step", msg, session_id)))

    async def drive(self, session_id: str) -> "AsyncDriveStream":
        if self.transport != "grpc":
            raise ValueError("drive: the Drive stream needs transport='grpc'")
        self._grpc()
        return AsyncDriveStream(self, session_id)

    async def ready(self) -> bool:
        try:
            if self._http is not None:
                return (await self._http.get("/readyz")).status_code == 200
            from grpc_health.v1 import health_pb2, health_pb2_grpc
            self._grpc()
            r = await health_pb2_grpc.HealthStub(self._channel).Check(
                health_pb2.HealthCheckRequest(service="vldrive.v1.Policy"),
                timeout=self.timeout)
            return r.status == health_pb2.HealthCheckResponse.SERVING
        except (httpx.TransportError, grpc.RpcError):
            return False

    async def close(self) -> None:
        self.close_lanes()
        if self._http is not None:
            await self._http.aclose()
        if self._channel is not None:
            await self._channel.close()

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # -- the fast path (load generation; the section "fast transport" below)
    async def step_fast(self, session_id: str, body, *, lane=None) -> StepResult:
        """Send a pre-serialised protobuf StepRequest on the cheapest path this client has:
        what one light process driving many vehicles needs. → StepResult, or the typed error.

        `body`: bytes, or a sequence of serialised StepRequests that protobuf merges into one
        (e.g. the sensors encoded once and a small per-frame header from `step_request`); over
        REST the pieces are written one after the other, never joined.

        REST with `lane` (any hashable: a vehicle's number) goes over that lane's own keep-alive
        HTTP/1.1 connection (`_Http1Conn`, opened on first use, reopened when the server closed
        it): one request at a time per lane, so a vehicle waits only for its own answers, at a
        fraction of httpx's cost per request. Plain http only: https, or no lane, is `step_raw`
        through httpx. gRPC: unary Step, `session_id` appended to the body (protobuf's
        last-one-wins), `lane` unused. The client's `timeout` holds on every path (None: none;
        a caller with its own deadline, like the load generator, passes None)."""
        parts = ((body,) if isinstance(body, (bytes, bytearray, memoryview))
                 else tuple(body))
        if self._http is None:
            return await self._step_grpc(b"".join((*parts, patch_step_proto(b"", session_id))),
                                         session_id)
        conn = self._lane(lane)
        if conn is None:
            return await self.step_raw(session_id, b"".join(parts), PROTO)
        return await self._retrying(lambda: self._step_lane(conn, session_id, parts, lane))

    async def _step_lane(self, conn, session_id, parts, lane) -> StepResult:
        try:
            async with asyncio.timeout(self.timeout):
                status, headers, data = await conn.request(
                    "POST", f"/v1/sessions/{session_id}/steps", parts, PROTO, PROTO,
                    session_id)
        except TimeoutError:
            raise DeadlineExceeded(f"client: no answer within {self.timeout} s "
                                   f"(lane {lane!r})") from None
        if status < 400 and headers.get("content-type", "").startswith(PROTO):
            # the hot path: building an httpx.Response costs ~15x the protobuf parse
            return StepResult.from_pb(pb.StepResponse.FromString(data))
        # errors and anything else: the SDK's one parser, as for httpx's answers
        return _RestCodec.parse(httpx.Response(status, headers=list(headers.items()),
                                               content=data),
                                pb.StepResponse, StepResult.from_pb, StepResult.from_json)

    def _lane(self, lane) -> "_Http1Conn | None":
        """The keep-alive connection of `lane` (None: no lane, or not plain http)."""
        if lane is None or self._http is None:
            return None
        lanes = self.__dict__.setdefault("_lanes", {})
        conn = lanes.get(lane)
        if conn is None:
            u = urlsplit(_rest_url(self.url))
            if u.scheme != "http":
                return None
            conn = lanes[lane] = _Http1Conn(u.hostname or "localhost", u.port or 80, u.netloc,
                                            u.path.rstrip("/"),
                                            {**_headers(None), **dict(self._md or ())})
        return conn

    def close_lanes(self) -> None:
        """Close every lane's connection (`close` does; a later `step_fast` reopens)."""
        for conn in self.__dict__.pop("_lanes", {}).values():
            conn.close()


class AsyncDriveStream:
    """DriveStream for asyncio (grpc.aio write / read); same error behaviour."""

    def __init__(self, client: AsyncClient, session_id: str):
        self.session_id = session_id
        self._timeout = client.timeout
        self._call = client._drive_call(metadata=client._md_for(session_id))
        self._lock = asyncio.Lock()
        self._first = True
        self._failed: VLDriveError | None = None
        self._closed = False

    async def send(self, frame_index: int, frame: Frame, instruction: str | None = None,
                   notice: str | None = None, deadline_ms: float = 0.0,
                   image_format: str = "jpeg") -> StepResult:
        msg = step_request(self.session_id if self._first else "", frame_index, frame,
                           instruction, notice, deadline_ms, image_format)
        return await self.send_msg(msg)

    async def _status_error(self) -> VLDriveError:
        try:
            code = await self._call.code()
            details = await self._call.details()
            md = await self._call.trailing_metadata()
        except Exception as e:                       # noqa: BLE001
            return TransportError(f"transport: Drive stream broken ({e!r})")
        if code == grpc.StatusCode.OK:
            return TransportError("transport: Drive stream ended by the server")
        err = grpc.aio.AioRpcError(code, grpc.aio.Metadata(), md or grpc.aio.Metadata(),
                                   details)
        return _from_grpc(err)

    async def _roundtrip(self, msg):
        await self._call.write(msg)        # (a write waits for the connection, too)
        return await self._call.read()

    async def send_msg(self, msg) -> StepResult:
        async with self._lock:
            if self._failed is not None:
                raise self._failed
            if self._closed:
                raise TransportError("transport: Drive stream is closed")
            if self._first:
                if isinstance(msg, (bytes, bytearray)):
                    msg = patch_step_proto(msg, self.session_id)
                elif not msg.session_id:
                    m2 = pb.StepRequest()
                    m2.CopyFrom(msg)
                    m2.session_id = self.session_id
                    msg = m2
                self._first = False
            try:
                resp = await asyncio.wait_for(self._roundtrip(msg), self._timeout)
            except asyncio.TimeoutError:
                self._call.cancel()
                self._failed = DeadlineExceeded(
                    f"client: no answer within {self._timeout} s (Drive stream cancelled)")
                raise self._failed from None
            except grpc.RpcError as e:
                self._failed = _from_grpc(e)
                raise self._failed from None
            except (asyncio.InvalidStateError, grpc.aio.UsageError):
                self._failed = await self._status_error()
                raise self._failed from None
            if resp is grpc.aio.EOF:
                self._failed = await self._status_error()
                raise self._failed
        if resp.HasField("error"):
            raise _from_error_msg(resp.error)
        return StepResult.from_pb(resp)

    async def _finish(self) -> None:
        await self._call.done_writing()
        while await self._call.read() is not grpc.aio.EOF:
            pass

    async def close(self) -> None:
        """End the request stream and wait (up to the timeout) for the server to finish it."""
        async with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._failed is not None:
                self._call.cancel()
                return
            try:
                await asyncio.wait_for(self._finish(), self._timeout)
            except (asyncio.TimeoutError, grpc.RpcError, asyncio.InvalidStateError,
                    grpc.aio.UsageError):
                self._call.cancel()

    async def __aenter__(self) -> "AsyncDriveStream":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def failed(self) -> VLDriveError | None:
        """The error that ended this stream (every later send raises it); None while it is
        usable, also after a frame the server rejected on its own."""
        return self._failed


# ============================================================================ fast transport
class _Http1Conn:
    """One keep-alive HTTP/1.1 connection over asyncio streams, one request at a time: the
    lanes of `AsyncClient.step_fast`. An answer is (status, headers with lower-case names,
    body); a connection that cannot be made or breaks is a `TransportError`. A request on a
    reused connection the server had closed while it was idle (nothing was read) is retried
    once on a fresh one."""

    def __init__(self, host: str, port: int, hosthdr: str, prefix: str, headers: dict):
        self.host, self.port, self.prefix = host, port, prefix
        self.extra = (f"Host: {hosthdr}\r\n" + "".join(
            f"{k}: {v}\r\n" for k, v in headers.items())).encode("latin-1")
        self.r: asyncio.StreamReader | None = None
        self.w: asyncio.StreamWriter | None = None
        self.used = False

    def close(self) -> None:
        if self.w is not None:
            try:
                self.w.close()
            except Exception:          # noqa: BLE001 (already gone)
                pass
        self.r = self.w = None

    async def request(self, method: str, path: str, parts=(), ctype: str | None = None,
                      accept: str | None = None,
                      session_id: str | None = None) -> tuple[int, dict, bytes]:
        for attempt in (0, 1):
            fresh = self.w is None or self.w.is_closing()
            try:
                if fresh:
                    self.close()
                    self.r, self.w = await asyncio.open_connection(self.host, self.port,
                                                                   limit=1 << 20)
                    self.used = False
                head = (f"{method} {self.prefix}{path} HTTP/1.1\r\n"
                        f"Content-Length: {sum(len(p) for p in parts)}\r\n")
                if ctype:
                    head += f"Content-Type: {ctype}\r\n"
                if accept:
                    head += f"Accept: {accept}\r\n"
                if session_id:
                    head += f"{SESSION_HEADER}: {session_id}\r\n"
                self.w.write(head.encode("latin-1") + self.extra + b"\r\n")
                for p in parts:
                    if p:
                        self.w.write(p)
                await self.w.drain()
                try:
                    raw = await self.r.readuntil(b"\r\n\r\n")
                except asyncio.IncompleteReadError as e:
                    if not e.partial and self.used and attempt == 0:
                        self.close()       # closed while idle: the request was never read
                        continue
                    raise
                self.used = True
                lines = raw.decode("latin-1").split("\r\n")
                status = int(lines[0].split(" ", 2)[1])
                h = {}
                for ln in lines[1:]:
                    if ln:
                        k, _, v = ln.partition(":")
                        h[k.strip().lower()] = v.strip()
                if "content-length" in h:
                    data = await self.r.readexactly(int(h["content-length"]))
                elif "chunked" in h.get("transfer-encoding", "").lower():
                    chunks = []
                    while True:
                        size = int((await self.r.readuntil(b"\r\n")).split(b";")[0], 16)
                        if size == 0:
                            await self.r.readuntil(b"\r\n")
                            break
                        chunks.append(await self.r.readexactly(size))
                        await self.r.readexactly(2)
                    data = b"".join(chunks)
                    del h["transfer-encoding"]
                elif status in (204, 304) or method == "HEAD":
                    data = b""
                else:
                    data = await self.r.read()
                    self.close()
                if h.get("connection", "").lower() == "close":
                    self.close()
                return status, h, data
            except (ConnectionError, asyncio.IncompleteReadError, OSError) as e:
                self.close()
                if isinstance(e, (BrokenPipeError, ConnectionResetError)) and self.used \
                        and attempt == 0 and not fresh:
                    continue
                raise TransportError(f"transport: {type(e).__name__}: {e}") from None
            except BaseException:
                self.close()               # cancelled or timed out mid-request: state unknown
                raise
        raise TransportError("transport: connection closed by the server")
