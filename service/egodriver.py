"""AlpaSim's egodriver contract (``egodriver.EgodriverService``, protos/alpasim_grpc/v0) as a
third front end: a servicer on the same gRPC server and the same engine as vldrive.v1.Policy —
same sessions (one engine session per ``session_uuid``), batching, limits, API key (x-api-key /
authorization metadata, the session bound to the key's owner), metrics (transport label
``egodriver``).

How the runtime's world becomes the model's frame
-------------------------------------------------
* **Cameras.** ``start_session`` maps the vehicle's ``available_cameras`` onto the model's four
  views. By name first (``logical_id``, case-insensitive): containing ``rear`` / ``back`` →
  rear; else ``left`` → left; else ``right`` → right; else ``front`` / ``center`` / ``centre``
  / ``fwd`` → front (so alpasim's ``camera_front_wide_120fov`` → front,
  ``camera_cross_left_120fov`` → left, ``camera_rear_tele_30fov`` → rear). A camera whose name
  says nothing is placed by its viewing direction in the rig (``rig_to_camera``; yaw, left
  positive): within 45° of front 0°, left +60°, right −60°, rear 180° (LMDrive's rig).
  Several candidates for one view: the one whose yaw is nearest. ``rig_to_camera`` is read as
  the camera's optical frame in the rig (alpasim's convention, carla-driver-interface's
  contract revision 2); a client declaring revision 1 (metadata
  ``carla-driver-interface-contract: 1``) sends the camera body frame. A vehicle lacking a view
  → INVALID_ARGUMENT naming it. Cameras beyond the four are accepted and their images ignored.
* **Images** arrive one camera at a time (``submit_image_observation``, JPEG / PNG); the
  servicer keeps the newest few per camera. ``drive`` takes, for each view, the newest image
  whose ``frame_end_us`` is at or before ``time_now_us``; none, or one older than
  ``max_image_age_us`` (default 500 ms), → FAILED_PRECONDITION naming the camera — an image is
  never reused past that bound. Each is decoded and resized to the model's native size
  (``GET /v1/model`` → sensor_spec.cameras) and handed to the engine as raw RGB.
* **Speed**: the norm of the rig-frame linear velocity of the newest dynamic state at or
  before ``time_now_us`` (egomotion older than the same bound → FAILED_PRECONDITION).
* **LiDAR**: the contract carries none, so every frame takes the model's no-points path (empty
  LiDAR bytes: an empty BEV).
* **Instruction**: the route (``submit_route``, rig-frame waypoints) is read by
  ``wire.navigation.Navigator`` — the LMDrive instruction language of ``wire.instructions``,
  changed only when the route's meaning changes, sent with the next frame. A text instruction
  wins where the runtime sends one: this contract revision has no field for it, so it comes as
  gRPC metadata ``x-vldrive-instruction`` (UTF-8) on ``submit_route`` or ``drive``; once
  given, route-derived instructions no longer replace it.
* **The plan**: LMDrive waypoints (x right, forward = −y, metres, 0.5 s apart) → rig
  (forward, left) = (−y, −x) → local with the ego pose at ``time_now_us`` (egomotion poses are
  local → rig, i.e. the rig's pose in the local frame). The trajectory is that ego pose at
  ``time_now_us``, then one pose per waypoint at ``time_now_us + k · 0.5 s``, each heading along
  the step that reaches it (the previous heading where a step is shorter than 1 cm).
  ``debug_info.unstructured_debug_info``: JSON with the controls, kept tokens, end
  probability, frame index, the instruction in force and the raw LMDrive waypoints. ``terminate_session`` stays false
  (the runtime owns the episode; the model's end signal is in the debug info).
* ``submit_recording_ground_truth`` is accepted and ignored; ``get_version`` names the model and
  answers the contract revision (2) in its initial metadata, as carla-driver-interface expects.
"""
from __future__ import annotations

import io
import json
import logging
import math
import threading
from collections import deque
from dataclasses import dataclass, field

from PIL import Image

from wire import navigation
from wire.egodriver import common_pb2, egodriver_pb2, egodriver_pb2_grpc
from wire.errors import Code, ServiceError, invalid

from vldrive.sensors import FrameInput, ImageInput
from .engine import Engine, StepInput, model_info
from .engine import log_id
from .grpc_server import PolicyServicer

log = logging.getLogger("vldrive.egodriver")
SERVICE = egodriver_pb2.DESCRIPTOR.services_by_name["EgodriverService"].full_name
VIEWS = ("front", "left", "right", "rear")
NOMINAL_YAW_DEG = {"front": 0.0, "left": 60.0, "right": -60.0, "rear": 180.0}
YAW_TOLERANCE_DEG = 45.0
MAX_IMAGE_AGE_US = 500_000
WAYPOINT_DT_US = 500_000               # LMDrive's waypoints are 0.5 s apart
CONTRACT_KEY = "carla-driver-interface-contract"
CONTRACT_REVISION = 2
INSTRUCTION_KEY = "x-vldrive-instruction"
API_VERSION = (0, 55, 0)               # alpasim_grpc's version at the revision carried here
_KEEP_IMAGES = 4
_KEEP_POSES = 16


# ------------------------------------------------------------------------------ geometry
def _quat(q) -> tuple[float, float, float, float]:
    w, x, y, z = float(q.w), float(q.x), float(q.y), float(q.z)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (1.0, 0.0, 0.0, 0.0) if n < 1e-12 else (w / n, x / n, y / n, z / n)


def _rotate(q, v):
    """Rotate vector v by unit quaternion q = (w, x, y, z)."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec × v; v' = v + w t + q_vec × t
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def _mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _yaw_quat(h: float):
    return (math.cos(h / 2), 0.0, 0.0, math.sin(h / 2))


def camera_yaw_deg(pose, revision: int = CONTRACT_REVISION) -> float | None:
    """The camera's viewing direction in the rig as a yaw (left positive), or None when it
    looks (nearly) straight up / down or no pose is given."""
    axis = (0.0, 0.0, 1.0) if revision >= 2 else (1.0, 0.0, 0.0)   # optical z / body x
    d = _rotate(_quat(pose.quat), axis)
    if math.hypot(d[0], d[1]) < 0.3:
        return None
    return math.degrees(math.atan2(d[1], d[0]))


def plan_poses(waypoints, ego_pose, time_now_us: int) -> list:
    """LMDrive waypoints [(x right, y = −forward)] → [PoseAtTime] in the local frame: the ego
    pose at time_now_us first, then one per waypoint, WAYPOINT_DT_US apart."""
    t = (float(ego_pose.vec.x), float(ego_pose.vec.y), float(ego_pose.vec.z))
    q = _quat(ego_pose.quat)
    out = [common_pb2.PoseAtTime(pose=common_pb2.Pose(vec=common_pb2.Vec3(x=t[0], y=t[1], z=t[2]),
                                                      quat=common_pb2.Quat(w=q[0], x=q[1],
                                                                           y=q[2], z=q[3])),
                                 timestamp_us=time_now_us)]
    # the ego's heading in the local frame (its rig x axis projected on the ground)
    fx, fy, _ = _rotate(q, (1.0, 0.0, 0.0))
    heading = math.atan2(fy, fx)
    prev = t
    for k, (wx, wy) in enumerate(waypoints, start=1):
        rig = (-float(wy), -float(wx), 0.0)                 # (forward, left, up)
        r = _rotate(q, rig)
        p = (t[0] + r[0], t[1] + r[1], t[2] + r[2])
        if math.hypot(p[0] - prev[0], p[1] - prev[1]) >= 0.01:
            heading = math.atan2(p[1] - prev[1], p[0] - prev[0])
        hq = _yaw_quat(heading)
        out.append(common_pb2.PoseAtTime(
            pose=common_pb2.Pose(vec=common_pb2.Vec3(x=p[0], y=p[1], z=p[2]),
                                 quat=common_pb2.Quat(w=hq[0], x=hq[1], y=hq[2], z=hq[3])),
            timestamp_us=time_now_us + k * WAYPOINT_DT_US))
        prev = p
    return out


# ------------------------------------------------------------------------------ cameras
def _name_view(logical_id: str) -> str | None:
    n = logical_id.lower()
    if "rear" in n or "back" in n:
        return "rear"
    if "left" in n:
        return "left"
    if "right" in n:
        return "right"
    if any(w in n for w in ("front", "center", "centre", "fwd")):
        return "front"
    return None


def map_cameras(cameras, revision: int = CONTRACT_REVISION) -> dict[str, str]:
    """available_cameras → {view: logical_id}; raises INVALID_ARGUMENT naming a missing view."""
    named: dict[str, list] = {v: [] for v in VIEWS}
    unnamed = []
    for c in cameras:
        lid = c.logical_id or c.intrinsics.logical_id
        yaw = camera_yaw_deg(c.rig_to_camera, revision) if c.HasField("rig_to_camera") else None
        view = _name_view(lid)
        (named[view] if view else unnamed).append((lid, yaw))
    out, used = {}, set()

    def off(view, yaw):
        return 0.0 if yaw is None else abs((yaw - NOMINAL_YAW_DEG[view] + 180.0) % 360.0 - 180.0)

    for view in VIEWS:
        cands = [c for c in named[view] if c[0] not in used]
        if not cands:
            cands = [c for c in unnamed if c[0] not in used and c[1] is not None
                     and off(view, c[1]) <= YAW_TOLERANCE_DEG]
        if not cands:
            have = ", ".join(repr(c.logical_id or c.intrinsics.logical_id) for c in cameras)
            raise invalid("rollout_spec.vehicle.available_cameras",
                          f"no {view} camera (the model needs front, left, right and rear; "
                          f"the vehicle declares {have or 'none'}; a camera maps to {view} by "
                          f"its name or a yaw within {YAW_TOLERANCE_DEG:.0f} deg of "
                          f"{NOMINAL_YAW_DEG[view]:.0f} deg)")
        lid = min(cands, key=lambda c: off(view, c[1]))[0]
        out[view] = lid
        used.add(lid)
    return out


# ------------------------------------------------------------------------------ sessions
@dataclass
class _Rollout:
    engine_id: str
    owner: str | None
    views: dict[str, str]                               # view -> logical id
    images: dict[str, deque] = field(default_factory=dict)   # logical id -> (end_us, bytes)
    poses: deque = field(default_factory=lambda: deque(maxlen=_KEEP_POSES))  # (us, Pose, speed)
    navigator: navigation.Navigator = field(default_factory=navigation.Navigator)
    pending_instruction: str | None = None
    instruction: str | None = None
    text_override: bool = False
    frame_index: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


def _native_sizes(engine: Engine) -> dict[str, tuple[int, int]]:
    cams = model_info(engine)["sensor_spec"]["cameras"]
    return {v: (int(cams[v]["width"]), int(cams[v]["height"])) for v in VIEWS}


class EgodriverServicer(egodriver_pb2_grpc.EgodriverServiceServicer):
    _owner = PolicyServicer._owner          # the same API-key check as vldrive.v1.Policy
    TRANSPORT = "egodriver"

    def __init__(self, engine: Engine, max_image_age_us: int = MAX_IMAGE_AGE_US):
        self.engine = engine
        self.max_image_age_us = max_image_age_us
        self.sizes = _native_sizes(engine)
        self._rollouts: dict[str, _Rollout] = {}
        self._lock = threading.Lock()

    # -- helpers
    _call = PolicyServicer._call            # auth, the counted outcome, errors as rich status

    def _rollout(self, uuid: str, owner) -> _Rollout:
        with self._lock:
            r = self._rollouts.get(uuid)
        if r is None or r.owner != owner:       # another key's session is as good as absent
            raise ServiceError(Code.NOT_FOUND, "session_uuid: no such session",
                               field="session_uuid")
        return r

    def _purge(self) -> None:
        """Forget rollouts whose engine session is gone (expired by the TTL)."""
        with self._lock:
            items = list(self._rollouts.items())
        for uuid, r in items:
            try:
                self.engine.get_session(r.engine_id, r.owner)
            except ServiceError as e:
                if e.code == Code.NOT_FOUND:
                    with self._lock:
                        self._rollouts.pop(uuid, None)

    @staticmethod
    def _metadata(context, key: str) -> str | None:
        for k, v in context.invocation_metadata():
            if k == key:
                return v.decode() if isinstance(v, bytes) else v
        return None

    def _text_instruction(self, context, r: _Rollout) -> None:
        text = self._metadata(context, INSTRUCTION_KEY)
        if text:
            r.text_override = True
            if text != r.instruction:
                r.pending_instruction = text

    # -- rpcs
    def get_version(self, request, context):
        def run(owner):
            info = model_info(self.engine)
            context.send_initial_metadata(((CONTRACT_KEY, str(CONTRACT_REVISION)),))
            v = common_pb2.VersionId(
                version_id=f"vldrive-{info['preset']}-{info['checkpoint'] or 'untrained'}"
                           f"-{info['dtype']}", git_hash="")
            v.grpc_api_version.major, v.grpc_api_version.minor, v.grpc_api_version.patch = \
                API_VERSION
            return v
        return self._call("get_version", context, run)

    def start_session(self, request, context):
        def run(owner):
            uuid = request.session_uuid
            if not uuid:
                raise invalid("session_uuid", "required")
            if len(uuid) > 128:
                raise invalid("session_uuid", f"at most 128 characters, got {len(uuid)}")
            rev_text = self._metadata(context, CONTRACT_KEY)
            try:
                revision = int(rev_text) if rev_text else CONTRACT_REVISION
            except ValueError:
                raise invalid(CONTRACT_KEY, f"not a revision: {rev_text!r}") from None
            if revision not in (1, 2):
                raise invalid(CONTRACT_KEY, f"revision {revision} is not one of (1, 2)")
            views = map_cameras(request.rollout_spec.vehicle.available_cameras, revision)
            self._purge()
            with self._lock:
                if uuid in self._rollouts:
                    raise ServiceError(Code.FAILED_PRECONDITION, "session_uuid: already started",
                                       field="session_uuid")
                # reserve the uuid while the engine creates the session
                self._rollouts[uuid] = None          # type: ignore[assignment]
            try:
                scene = request.debug_info.scene_id if request.HasField("debug_info") else ""
                s = self.engine.create_session(owner, f"alpasim:{scene}"[:128])
            except BaseException:
                with self._lock:
                    self._rollouts.pop(uuid, None)
                raise
            r = _Rollout(s["session_id"], owner, views,
                         images={lid: deque(maxlen=_KEEP_IMAGES) for lid in views.values()})
            with self._lock:
                self._rollouts[uuid] = r
            log.info("egodriver session started engine=%s cameras=%s revision=%d",
                     log_id(r.engine_id), views, revision)
            return common_pb2.SessionRequestStatus()
        return self._call("start_session", context, run)

    def close_session(self, request, context):
        def run(owner):
            r = self._rollout(request.session_uuid, owner)
            with self._lock:
                self._rollouts.pop(request.session_uuid, None)
            try:
                self.engine.close_session(r.engine_id, owner)
            except ServiceError as e:
                if e.code != Code.NOT_FOUND:      # expired meanwhile: closed all the same
                    raise
            return common_pb2.Empty()
        return self._call("close_session", context, run)

    def submit_image_observation(self, request, context):
        def run(owner):
            r = self._rollout(request.session_uuid, owner)
            img = request.camera_image
            if not img.image_bytes:
                raise invalid("camera_image.image_bytes", f"empty (camera {img.logical_id!r})")
            with r.lock:
                q = r.images.get(img.logical_id)
                if q is not None:              # a camera the model does not use: ignored
                    q.append((int(img.frame_end_us), bytes(img.image_bytes)))
            return common_pb2.Empty()
        return self._call("submit_image_observation", context, run)

    def submit_egomotion_observation(self, request, context):
        def run(owner):
            r = self._rollout(request.session_uuid, owner)
            poses, states = request.trajectory.poses, request.dynamic_states
            if states and len(states) != len(poses):
                raise invalid("dynamic_states", f"{len(states)} entries for {len(poses)} poses "
                                                "(they correspond 1:1)")
            with r.lock:
                for i, p in enumerate(poses):
                    speed = None
                    if states:
                        v = states[i].linear_velocity
                        speed = math.hypot(v.x, v.y)
                    pose = common_pb2.Pose()
                    pose.CopyFrom(p.pose)
                    r.poses.append((int(p.timestamp_us), pose, speed))
                ordered = sorted(r.poses, key=lambda e: e[0])
                r.poses.clear()
                r.poses.extend(ordered)
            return common_pb2.Empty()
        return self._call("submit_egomotion_observation", context, run)

    def submit_route(self, request, context):
        def run(owner):
            r = self._rollout(request.session_uuid, owner)
            with r.lock:
                self._text_instruction(context, r)
                try:
                    new = r.navigator.update(request.route.waypoints)
                except ValueError as e:
                    raise invalid("route.waypoints", str(e).split(": ", 1)[-1]) from None
                if new is not None and not r.text_override:
                    r.pending_instruction = new.text
            return common_pb2.Empty()
        return self._call("submit_route", context, run)

    def submit_recording_ground_truth(self, request, context):
        return self._call("submit_recording_ground_truth", context,
                          lambda owner: (self._rollout(request.session_uuid, owner),
                                         common_pb2.Empty())[1])

    def _frame(self, r: _Rollout, now: int) -> FrameInput:
        cams = {}
        for view in VIEWS:
            lid = r.views[view]
            got = [e for e in r.images[lid] if e[0] <= now]
            if not got:
                raise ServiceError(Code.FAILED_PRECONDITION,
                                   f"camera {lid!r} ({view}): no image at or before "
                                   f"time_now_us {now}", field="camera_image")
            end_us, data = max(got, key=lambda e: e[0])
            if now - end_us > self.max_image_age_us:
                raise ServiceError(Code.FAILED_PRECONDITION,
                                   f"camera {lid!r} ({view}): newest image ends at {end_us} us, "
                                   f"{(now - end_us) / 1000:.0f} ms before time_now_us; at most "
                                   f"{self.max_image_age_us / 1000:.0f} ms", field="camera_image")
            w, h = self.sizes[view]
            try:
                im = Image.open(io.BytesIO(data))
                im = im.convert("RGB")
            except Exception:
                raise invalid("camera_image.image_bytes",
                              f"camera {lid!r}: not a decodable JPEG / PNG image") from None
            if im.size != (w, h):
                im = im.resize((w, h), Image.BILINEAR)
            cams[view] = ImageInput(raw=im.tobytes(), height=h, width=w, channels=3)
        return FrameInput(cameras=cams, lidar=b"", speed=0.0)

    def drive(self, request, context):
        def run(owner):
            r = self._rollout(request.session_uuid, owner)
            now = int(request.time_now_us)
            with r.lock:
                self._text_instruction(context, r)
                frame = self._frame(r, now)
                poses = [e for e in r.poses if e[0] <= now]
                if not poses:
                    raise ServiceError(Code.FAILED_PRECONDITION,
                                       f"egomotion: no pose at or before time_now_us {now}",
                                       field="trajectory")
                ts, ego, speed = poses[-1]
                if now - ts > self.max_image_age_us:
                    raise ServiceError(Code.FAILED_PRECONDITION,
                                       f"egomotion: newest pose is {(now - ts) / 1000:.0f} ms "
                                       f"before time_now_us; at most "
                                       f"{self.max_image_age_us / 1000:.0f} ms", field="trajectory")
                if speed is None and len(poses) >= 2 and ts > poses[-2][0]:
                    (t0, p0, _), (t1, p1, _) = poses[-2], poses[-1]
                    speed = math.hypot(p1.vec.x - p0.vec.x, p1.vec.y - p0.vec.y) / ((t1 - t0) / 1e6)
                frame.speed = min(max(float(speed or 0.0), 0.0), 100.0)
                r.frame_index += 1
                instruction = r.pending_instruction
                inp = StepInput(r.frame_index, now / 1e6, frame,
                                instruction=instruction, notice=None)
                out = self.engine.step(r.engine_id, owner, inp).result()
                if instruction is not None:     # the step committed it with the frame
                    r.instruction, r.pending_instruction = instruction, None
            resp = egodriver_pb2.DriveResponse()
            resp.trajectory.poses.extend(plan_poses(out.waypoints, ego, now))
            resp.debug_info.unstructured_debug_info = json.dumps({
                "steer": out.steer, "throttle": out.throttle, "brake": out.brake,
                "kept_tokens": out.kept_tokens, "end_probability": out.end_probability,
                "end_fired": out.end_fired, "frame_index": out.frame_index,
                "speed_mps": frame.speed, "instruction": r.instruction,
                "batch_size": out.batch_size, "total_ms": out.total_ms,
                "waypoints": [list(w) for w in out.waypoints]}).encode()
            return resp
        return self._call("drive", context, run)


def add_to_server(engine: Engine, server) -> EgodriverServicer:
    servicer = EgodriverServicer(engine)
    egodriver_pb2_grpc.add_EgodriverServiceServicer_to_server(servicer, server)
    return servicer
