"""Shared fixtures for the service tests: a tiny-preset engine and synthetic sensor frames."""
from __future__ import annotations

import base64

import numpy as np
import torch

from sim.client import encode_image, lidar_bytes
from vldrive.sensors import FrameInput, raw_image
from service.engine import Engine, StepInput
from service.metrics import Metrics
from service.settings import ServerSettings
from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer

PRESET = "vldrive-tiny"


def make_engine(**overrides) -> Engine:
    s = ServerSettings(preset=PRESET, warmup=False, workers=1, threads=1, max_wait_ms=2.0)
    for k, v in overrides.items():
        setattr(s, k, v)
    clock = overrides.pop("clock", None)
    torch.manual_seed(0)
    model = VLDrive(VLDriveConfig.from_name(PRESET)).eval()
    eng = Engine(model, default_tokenizer(), s.validate(), Metrics(),
                 **({"clock": clock} if clock else {}))
    return eng.start()


def arrays(t: int, cfg=None):
    """Deterministic camera arrays and LiDAR points for frame t."""
    sn = (cfg or VLDriveConfig.from_name(PRESET)).sensors
    rng = np.random.default_rng(1000 + t)
    cams = {"front": rng.integers(0, 256, (sn.front_height, sn.front_width, 3), dtype=np.uint8)}
    for v in ("left", "right", "rear"):
        cams[v] = rng.integers(0, 256, (sn.side_height, sn.side_width, 3), dtype=np.uint8)
    pts = np.concatenate([rng.uniform(-25, 35, (800, 1)), rng.uniform(-30, 30, (800, 1)),
                          rng.uniform(-2.5, 1.0, (800, 1)), rng.uniform(0, 1, (800, 1))], 1)
    return cams, pts.astype(np.float32)


def frame_input(t: int, speed: float = 3.0) -> FrameInput:
    cams, pts = arrays(t)
    return FrameInput(cameras={k: raw_image(v) for k, v in cams.items()},
                      lidar=lidar_bytes(pts), speed=speed)


def step_input(t: int, **kw) -> StepInput:
    return StepInput(frame_index=t, timestamp=t * 0.1, frame=frame_input(t, kw.pop("speed", 3.0)),
                     **kw)


def json_step(t: int, speed: float = 3.0, png: bool = False, **extra) -> dict:
    cams, pts = arrays(t)
    images = {}
    for k, v in cams.items():
        if png:
            images[k] = {"encoded": base64.b64encode(encode_image(v, image_format="png")).decode()}
        else:
            images[k] = {"raw": {"data": base64.b64encode(v.tobytes()).decode(),
                                 "height": v.shape[0], "width": v.shape[1], "channels": 3}}
    body = {"frame_index": t, "timestamp": t * 0.1, "speed": speed, "cameras": images,
            "lidar": base64.b64encode(lidar_bytes(pts)).decode()}
    body.update(extra)
    return body


def proto_step(t: int, session_id: str = "", speed: float = 3.0, **extra):
    from wire.v1 import policy_pb2 as pb
    cams, pts = arrays(t)
    msg = pb.StepRequest(session_id=session_id, frame_index=t, timestamp=t * 0.1, speed=speed,
                         lidar=lidar_bytes(pts))
    for k, v in cams.items():
        msg.cameras[k].raw.CopyFrom(pb.RawImage(data=v.tobytes(), height=v.shape[0],
                                                width=v.shape[1], channels=3))
    for k, v in extra.items():
        setattr(msg, k, v.encode() if isinstance(v, str) else v)
    return msg


def outcome_key(d: dict) -> tuple:
    """The model/controller part of a step answer (timings and batch size excluded)."""
    return (d["frame_index"], tuple((round(w["x"], 6), round(w["y"], 6)) for w in d["waypoints"]),
            round(d["steer"], 6), round(d["throttle"], 6), d["brake"],
            round(d["end_probability"], 6), d["end_fired"], d["kept_tokens"], d["committed"])
