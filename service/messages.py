"""The one place engine inputs / outcomes ↔ wire messages, for every transport: the gRPC
servicer, REST's x-protobuf bodies and REST JSON (parsed into the same messages by
wire/jsonmap.py first)."""
from __future__ import annotations

from wire import jsonmap
from wire.v1 import policy_pb2 as pb

from vldrive.sensors import FrameInput, ImageInput
from .engine import StepInput, StepOutcome


def step_input(msg: "pb.StepRequest") -> StepInput:
    cams = {}
    for name, img in msg.cameras.items():
        kind = img.WhichOneof("data")
        if kind == "raw":
            cams[name] = ImageInput(raw=bytes(img.raw.data), height=img.raw.height,
                                    width=img.raw.width, channels=img.raw.channels)
        elif kind == "encoded":
            cams[name] = ImageInput(encoded=bytes(img.encoded))
        else:
            cams[name] = ImageInput()        # neither set: the codec names the field
    frame = FrameInput(cameras=cams, lidar=bytes(msg.lidar), speed=msg.speed)
    return StepInput(msg.frame_index, msg.timestamp, frame,
                     bytes(msg.instruction) if msg.HasField("instruction") else None,
                     bytes(msg.notice) if msg.HasField("notice") else None, msg.deadline_ms)


def step_response(o: StepOutcome) -> "pb.StepResponse":
    return pb.StepResponse(
        session_id=o.session_id, frame_index=o.frame_index,
        waypoints=[pb.Waypoint(x=x, y=y) for x, y in o.waypoints], steer=o.steer,
        throttle=o.throttle, brake=o.brake, end_probability=o.end_probability,
        end_fired=o.end_fired, kept_tokens=o.kept_tokens, committed=o.committed,
        batch_size=o.batch_size,
        timings=pb.Timings(queue_ms=o.queue_ms, model_ms=o.model_ms, total_ms=o.total_ms))


def session_msg(d: dict) -> "pb.Session":
    return pb.Session(
        session_id=d["session_id"], vehicle_id=d["vehicle_id"], instruction=d["instruction"],
        notices=d["notices"], frames_seen=d["frames_seen"],
        last_frame_index=d["last_frame_index"], cached_frames=d["cached_frames"],
        cached_tokens=d["cached_tokens"], memory_bytes=d["memory_bytes"], age_s=d["age_s"],
        idle_s=d["idle_s"], options=pb.SessionOptions(**d["options"]))


def close_msg(d: dict) -> "pb.CloseSessionResponse":
    return pb.CloseSessionResponse(session_id=d["session_id"], closed=d["closed"])


def model_info_msg(d: dict) -> "pb.ModelInfo":
    """The engine's model_info() dict → ModelInfo. The sensor spec and limits dicts go through
    the strict JSON mapping, so a key the .proto does not describe fails loudly (a test runs
    every preset through it) instead of vanishing from the answer."""
    m = pb.ModelInfo(preset=d["preset"], dtype=d["dtype"], parameters=d["parameters"],
                     sensor_spec=jsonmap.from_dict(dict(d["sensor_spec"]), pb.SensorSpec),
                     limits=jsonmap.from_dict(dict(d["limits"]), pb.Limits))
    if d.get("checkpoint") is not None:
        m.checkpoint = d["checkpoint"]
    return m
