"""Pydantic wire models of the REST JSON API (protobuf stays at the gRPC / x-protobuf edge).

They mirror protos/vldrive/v1/policy.proto field by field; binary payloads are base64 strings.
Conversion to the engine's plain inputs lives here too, so both body formats meet in one place.
"""
from __future__ import annotations

import base64
import binascii

from pydantic import BaseModel, ConfigDict, Field

from vldrive.sensors import FrameInput, ImageInput
from .engine import StepInput
from wire.errors import invalid


def b64(value: str | None, field: str) -> bytes:
    if not value:
        return b""
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise invalid(field, "not valid base64") from None


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class RawImageJSON(_Model):
    data: str = Field(description="base64 of height×width×channels uint8 bytes, row-major RGB")
    height: int = Field(ge=0, description="pixels")
    width: int = Field(ge=0, description="pixels")
    channels: int = Field(ge=0, description="must be 3 (RGB)")


class ImageJSON(_Model):
    encoded: str | None = Field(None, description="base64 of a JPEG or PNG file")
    raw: RawImageJSON | None = Field(None, description="raw uint8 pixels with their shape")


class SessionOptionsJSON(_Model):
    frame_window: int = Field(0, ge=0, description="LM frames a visual query sees incl. its "
                                                   "own; 0 = server default")
    lm_frame_stride: int = Field(0, ge=0, description="commit every n-th frame to the LM "
                                                      "cache; 0 = server default")


class CreateSessionJSON(_Model):
    vehicle_id: str = Field("", description="free-form label, echoed back")
    instruction: str = Field("", description="navigation instruction (may be empty)")
    options: SessionOptionsJSON = Field(default_factory=SessionOptionsJSON)


class TextJSON(_Model):
    instruction: str | None = Field(None, description="a new navigation instruction")
    notice: str | None = Field(None, description="a notice (e.g. a pedestrian ahead)")


class StepJSON(_Model):
    # strict: JSON true / "2" are not frame indices; bounded to the int64 of the wire
    frame_index: int = Field(strict=True, ge=-(2 ** 63), le=2 ** 63 - 1,
                             description="strictly increasing per session")
    timestamp: float = Field(0.0, description="seconds, client clock")
    speed: float = Field(description="m/s, finite, >= 0")
    cameras: dict[str, ImageJSON] = Field(description="exactly the views of GET /v1/model: "
                                                      "front, left, right, rear")
    lidar: str = Field("", description="base64 of little-endian float32 N×4 "
                                       "(x, y, z, intensity) in the model's LiDAR frame")
    instruction: str | None = Field(None, description="new navigation instruction, applied "
                                                      "before this frame")
    notice: str | None = Field(None, description="notice, applied before this frame")
    deadline_ms: float = Field(0.0, ge=0, description="0 = server default; a step that cannot "
                                                      "start in time is dropped (504)")

    def to_input(self) -> StepInput:
        cams = {}
        for name, img in self.cameras.items():
            f = f"cameras.{name}"
            cams[name] = ImageInput(
                encoded=b64(img.encoded, f) if img.encoded is not None else None,
                raw=b64(img.raw.data, f) if img.raw is not None else None,
                height=img.raw.height if img.raw else 0, width=img.raw.width if img.raw else 0,
                channels=img.raw.channels if img.raw else 0)
        frame = FrameInput(cameras=cams, lidar=b64(self.lidar, "lidar"), speed=self.speed)
        return StepInput(self.frame_index, self.timestamp, frame, self.instruction, self.notice,
                         self.deadline_ms)


class WaypointJSON(BaseModel):
    x: float = Field(description="metres, to the right")
    y: float = Field(description="metres; forward is −y (LMDrive's model frame)")


class TimingsJSON(BaseModel):
    queue_ms: float = Field(description="waiting for the engine")
    model_ms: float = Field(description="batched model step and controller")
    total_ms: float = Field(description="engine receipt (incl. decode) to answer")


class StepResponseJSON(BaseModel):
    session_id: str
    frame_index: int = Field(description="echoed")
    waypoints: list[WaypointJSON] = Field(description="5 points, 0.5 s apart")
    steer: float = Field(description="[-1, 1]")
    throttle: float = Field(description="[0, 0.75]")
    brake: bool
    end_probability: float = Field(description="P(instruction completed)")
    end_fired: bool = Field(description="> threshold: frame cache and notices were cleared")
    kept_tokens: int = Field(description="visual tokens CCDP kept for this frame")
    committed: bool = Field(description="this frame entered the LM cache (stride frames)")
    batch_size: int = Field(description="sessions stepped together")
    timings: TimingsJSON


class SessionJSON(BaseModel):
    session_id: str
    vehicle_id: str
    instruction: str
    notices: list[str]
    frames_seen: int
    last_frame_index: int = Field(description="-1 before the first step")
    cached_frames: int = Field(description="LM frames in the visual KV cache")
    cached_tokens: int = Field(description="text + visual tokens cached")
    memory_bytes: int = Field(description="memory bank + KV caches")
    age_s: float
    idle_s: float
    options: SessionOptionsJSON


class CloseJSON(BaseModel):
    session_id: str
    closed: bool


class ErrorBody(BaseModel):
    code: str = Field(description="gRPC status name, e.g. INVALID_ARGUMENT")
    message: str = Field(description="starts with the offending field")
    field: str | None = None


class ErrorJSON(BaseModel):
    error: ErrorBody
