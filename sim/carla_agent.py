"""A CARLA leaderboard agent that drives through the VLDrive policy server.

    python leaderboard/leaderboard/leaderboard_evaluator.py \\
        --agent sim/carla_agent.py --agent-config agent.toml --routes ... --track SENSORS

The agent follows the leaderboard's ``AutonomousAgent`` interface (``setup``, ``sensors``,
``run_step``, ``destroy``, ``set_global_plan``, module-level ``get_entry_point``) and LMDrive's
own agent (opendilab/LMDrive ``leaderboard/team_code/lmdriver_agent.py``) for what it feeds the
model; the model itself runs on the server, reached with the SDK (``sim.client.Client``).

* ``sensors()`` declares LMDrive's rig: the four RGB cameras at their mounts (front, left −60°,
  right +60°, rear 180°; FOV 100°) at the sizes the server asks for (``GET /v1/model``'s sensor
  spec, read at ``setup`` when the server answers; LMDrive's sizes otherwise), the 64-channel
  LiDAR at (1.3, 0, 2.5) yawed −90°, the speedometer, GNSS and IMU (the compass).
* ``run_step`` turns CARLA's sensor dict into a step: BGRA camera arrays → RGB; LiDAR as LMDrive
  does it (this half sweep and the previous one concatenated, ego points within ±1.2 m dropped,
  shuffled and capped at the spec's ``max_points``, rotated −90° into the model's frame
  x forward / y right; non-finite points dropped, the server refuses them); speed from the
  speedometer; the route (``set_global_plan``) and the GNSS position → an LMDrive-style
  navigation instruction (``route_instruction``), sent with the frame whenever it changes.
  The answer's steer / throttle / brake become a ``carla.VehicleControl``.
* Like LMDrive, it brakes for the first ``warmup_ticks`` (20) ticks and runs the model on every
  ``model_every``-th (2nd) tick — CARLA runs at 20 Hz, the model at 10 Hz — repeating the last
  control in between.
* A dropped sensor (missing or empty in ``input_data``) or a server that cannot be reached or
  refuses the step → full brake, zero throttle, and a log line saying why (at most one per
  reason every ``log_every_s`` seconds). A server that lost the session (restarted) gets a new
  one on the next model tick.
* ``destroy()`` closes the session and the client.

Configuration (``--agent-config``): a TOML file (or none), keys ``url`` (default
``$VLDRIVE_URL`` or ``http://127.0.0.1:8000``), ``transport`` ("rest" / "grpc"), ``api_key``
(default ``$VLDRIVE_API_KEY``), ``timeout_s`` (5), ``vehicle_id`` ("carla-ego"),
``warmup_ticks`` (20), ``model_every`` (2), ``log_every_s`` (5).

Torch-free: numpy, pillow and the SDK; ``carla`` is imported when a control is built (the
leaderboard's base class, where installed, is used as the base).
"""
from __future__ import annotations

import logging
import math
import os
import sys
import time
import tomllib
from dataclasses import dataclass

import numpy as np

if not __package__:
    # the leaderboard imports an agent by file: `sim/` on sys.path, this module top-level
    # ("carla_agent"); the SDK is imported from the repository root, one level up
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sim.client import Client, Frame, NotFound, VLDriveError                   # noqa: E402
from sim.sensors import (CAMERA_MOUNTS, DEFAULT_SENSOR_SPEC, FOV_DEG,         # noqa: E402
                         LIDAR_MOUNT, camera_sizes)
from wire import instructions as instruction_set                                # noqa: E402

log = logging.getLogger("vldrive.carla_agent")

try:                      # the leaderboard's base class where it is installed (it needs carla)
    from leaderboard.autoagents.autonomous_agent import AutonomousAgent as _Base
    from leaderboard.autoagents.autonomous_agent import Track as _Track
except ImportError:       # standalone (tests, or an evaluator that only duck-types)
    _Track = None

    class _Base:          # the parts of leaderboard's AutonomousAgent the evaluator relies on
        def __init__(self, *args, **kwargs):
            self.track = "SENSORS"
            self._global_plan = None
            self._global_plan_world_coord = None
            self.wallclock_t0 = None
            if len(args) == 1 and isinstance(args[0], (str, os.PathLike)):
                self.setup(args[0])          # leaderboard 1.0: __init__(path_to_conf_file)

        def set_global_plan(self, global_plan_gps, global_plan_world_coord):
            self._global_plan_world_coord = list(global_plan_world_coord)
            self._global_plan = list(global_plan_gps)

__all__ = ["VLDriveAgent", "get_entry_point", "AgentConfig", "CAMERA_IDS", "route_instruction",
           "gps_to_metres", "lidar_to_model", "bgra_to_rgb", "brake_control"]

# leaderboard sensor id → the model's view (LMDrive's ids)
CAMERA_IDS = {"rgb_front": "front", "rgb_left": "left", "rgb_right": "right", "rgb_rear": "rear"}
# LMDrive's RoutePlanner: degrees of latitude / longitude → metres (CARLA's flat-earth GNSS)
GPS_SCALE = (111324.60662786, 111319.490945)
EGO_BOX_M = 1.2


def get_entry_point() -> str:
    return "VLDriveAgent"


@dataclass
class AgentConfig:
    url: str = ""
    transport: str = "rest"
    api_key: str | None = None
    timeout_s: float = 5.0
    vehicle_id: str = "carla-ego"
    warmup_ticks: int = 20
    model_every: int = 2
    log_every_s: float = 5.0

    @classmethod
    def load(cls, path) -> "AgentConfig":
        d: dict = {}
        if path and os.path.isfile(path):
            with open(path, "rb") as f:
                d = tomllib.load(f)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"agent config {path}: unknown keys {sorted(unknown)}")
        c = cls(**d)
        c.url = c.url or os.environ.get("VLDRIVE_URL", "http://127.0.0.1:8000")
        c.api_key = c.api_key or os.environ.get("VLDRIVE_API_KEY") or None
        if c.model_every < 1:
            raise ValueError(f"model_every: must be >= 1, got {c.model_every}")
        return c


# ============================================================================ conversions
def bgra_to_rgb(img) -> np.ndarray:
    """CARLA's camera array (H×W×4 BGRA, uint8) → H×W×3 RGB."""
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] < 3:
        raise ValueError(f"expected H x W x 4 (BGRA), got shape {a.shape}")
    return np.ascontiguousarray(a[:, :, 2::-1], dtype=np.uint8)


def _fit(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The image at the (width, height) the server asks for (a rig declared at other sizes, a
    recording): resized, as the server would refuse it."""
    w, h = size
    if rgb.shape[1] == w and rgb.shape[0] == h:
        return rgb
    from PIL import Image
    return np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR))


def lidar_to_model(points, previous=None, max_points: int = 40000, rng=None) -> np.ndarray:
    """CARLA LiDAR (N×4 x, y, z, intensity in the sensor's frame, mounted at yaw −90°) → the
    model's LiDAR frame, as LMDrive's agent prepares it: the previous half sweep appended, ego
    points (|x| and |y| < 1.2 m) dropped, shuffled, at most `max_points`, rotated −90°:
    (x, y) → (y, −x), i.e. x forward, y right. Non-finite points are dropped (LMDrive zeroes
    them; the server refuses them)."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 4)
    if previous is not None and len(previous):
        p = np.concatenate([p, np.asarray(previous, dtype=np.float32).reshape(-1, 4)])
    p = p[np.isfinite(p).all(axis=1)]
    ego = (np.abs(p[:, 0]) < EGO_BOX_M) & (np.abs(p[:, 1]) < EGO_BOX_M)
    p = p[~ego]
    if len(p) > max_points:
        rng = rng or np.random.default_rng()
        p = p[rng.permutation(len(p))[:max_points]]
    out = np.empty_like(p)
    out[:, 0] = p[:, 1]
    out[:, 1] = -p[:, 0]
    out[:, 2:] = p[:, 2:]
    return out


def gps_to_metres(lat: float, lon: float) -> tuple[float, float]:
    """GNSS degrees → metres (LMDrive's RoutePlanner scale); route and ego use the same."""
    return lat * GPS_SCALE[0], lon * GPS_SCALE[1]


def _option_name(option) -> str:
    """A leaderboard RoadOption (enum, name or value) → its name."""
    name = getattr(option, "name", None)
    if name is not None:
        return str(name).upper()
    if isinstance(option, str):
        return option.upper()
    return {-1: "VOID", 1: "LEFT", 2: "RIGHT", 3: "STRAIGHT", 4: "LANEFOLLOW",
            5: "CHANGELANELEFT", 6: "CHANGELANERIGHT"}.get(int(option), "LANEFOLLOW")


_MANOEUVRE = {"LEFT": "intersection_left", "RIGHT": "intersection_right",
              "STRAIGHT": "intersection_straight", "CHANGELANELEFT": "lane_change_left",
              "CHANGELANERIGHT": "lane_change_right"}


def route_instruction(route, position, start: int = 0, horizon_m: float = 60.0,
                      near_m: float = 10.0) -> tuple[str, int, int]:
    """The navigation instruction for a vehicle at `position` on `route`.

    route: [((x, y) metres, RoadOption), ...]; position (x, y) in the same frame; start: the
    route index reached so far (progress never goes back). → (kind, instruction id, index
    reached). The next manoeuvre (a junction's left / right / straight, a lane change) within
    `horizon_m` along the route is the instruction — with its distance when it is more than
    `near_m` away — else "follow the road" (with the distance to the next manoeuvre, if any).
    The kind is what decides whether the instruction changed (a distance alone does not).

    It renders with ``wire.instructions`` (the simulator's instruction language). It does not
    read the route's geometry as ``wire.navigation`` does for AlpaSim's contract: a CARLA route
    carries the global planner's RoadOption for every point, which names each manoeuvre
    (LMDrive's agent builds its instructions from the same options), so geometry would only
    guess what the planner says.
    """
    if not route:
        return "follow_road", instruction_set.id_for("follow_road"), 0
    pts = np.asarray([p for p, _ in route], dtype=np.float64).reshape(-1, 2)
    pos = np.asarray(position, dtype=np.float64)
    start = min(max(0, start), len(pts) - 1)
    # nearest point at or after the progress so far, looking a little ahead only
    window = pts[start:start + 20]
    i = start + int(np.argmin(np.linalg.norm(window - pos, axis=1)))
    dist = float(np.linalg.norm(pts[i] - pos))
    for j in range(i, len(pts)):
        if j > i:
            dist += float(np.linalg.norm(pts[j] - pts[j - 1]))
        if dist > horizon_m:
            break
        kind = _MANOEUVRE.get(_option_name(route[j][1]))
        if kind is None:
            continue
        if kind.startswith("intersection") and dist <= near_m:
            return kind, instruction_set.id_for(kind), i
        if kind.startswith("lane_change") and dist <= near_m:
            return kind, instruction_set.id_for(kind), i
        return kind, instruction_set.id_for(kind, distance=True), i
    return "follow_road", instruction_set.id_for("follow_road"), i


def _route_distance_arg(route, position, start: int, kind: str) -> float:
    """Distance along the route to the manoeuvre named by `kind` (for an [x] argument)."""
    pts = np.asarray([p for p, _ in route], dtype=np.float64).reshape(-1, 2)
    dist = float(np.linalg.norm(pts[start] - np.asarray(position, dtype=np.float64)))
    for j in range(start, len(pts)):
        if j > start:
            dist += float(np.linalg.norm(pts[j] - pts[j - 1]))
        if _MANOEUVRE.get(_option_name(route[j][1])) == kind:
            return dist
    return dist


def brake_control():
    """Full brake, zero throttle, wheel straight."""
    import carla
    return carla.VehicleControl(throttle=0.0, steer=0.0, brake=1.0)


# ============================================================================ the agent
class _RateLimitedLog:
    def __init__(self, every_s: float):
        self.every_s = every_s
        self._last: dict[str, float] = {}
        self.reasons: list[str] = []        # every reason, in order (also those not logged)

    def __call__(self, key: str, message: str) -> None:
        self.reasons.append(message)
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self.every_s:
            self._last[key] = now
            log.warning("braking: %s", message)


class VLDriveAgent(_Base):
    """Leaderboard agent: sensors → the VLDrive server → carla.VehicleControl."""

    def setup(self, path_to_conf_file):
        if _Track is not None:
            self.track = _Track.SENSORS
        else:
            self.track = "SENSORS"
        self.config = AgentConfig.load(path_to_conf_file)
        c = self.config
        self.client = Client(c.url, c.transport, api_key=c.api_key, timeout=c.timeout_s)
        self.sensor_spec = DEFAULT_SENSOR_SPEC
        self.max_points = 40000
        try:
            spec = self.client.model_info().sensor_spec
            self.sensor_spec = spec
            self.max_points = int(spec.get("lidar", {}).get("max_points", self.max_points))
        except VLDriveError as e:
            log.warning("server %s: no model info (%s); declaring LMDrive's camera sizes",
                        c.url, e)
        self.sizes = camera_sizes(self.sensor_spec)          # view → (width, height)
        self.session_id: str | None = None
        self.tick = -1
        self.frame_index = -1
        self.prev_lidar = None
        self.prev_control = None
        self.instruction: str | None = None          # last instruction sent
        self.instruction_kind: str | None = None
        self.route_index = 0
        self.last_result = None
        self.brake_log = _RateLimitedLog(c.log_every_s)
        self._rng = np.random.default_rng(0)
        self._route: list = []
        if getattr(self, "_global_plan", None):
            self._set_route(self._global_plan)

    # -- leaderboard interface
    def sensors(self) -> list[dict]:
        out = []
        for sensor_id, view in CAMERA_IDS.items():
            x, y, z, yaw = CAMERA_MOUNTS[view]
            w, h = self.sizes[view]
            out.append({"type": "sensor.camera.rgb", "x": x, "y": y, "z": z, "roll": 0.0,
                        "pitch": 0.0, "yaw": yaw, "width": w, "height": h, "fov": FOV_DEG,
                        "id": sensor_id})
        x, y, z = LIDAR_MOUNT
        out.append({"type": "sensor.lidar.ray_cast", "x": x, "y": y, "z": z, "roll": 0.0,
                    "pitch": 0.0, "yaw": -90.0, "id": "lidar"})
        out.append({"type": "sensor.other.imu", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0,
                    "pitch": 0.0, "yaw": 0.0, "sensor_tick": 0.05, "id": "imu"})
        out.append({"type": "sensor.other.gnss", "x": 0.0, "y": 0.0, "z": 0.0, "roll": 0.0,
                    "pitch": 0.0, "yaw": 0.0, "sensor_tick": 0.01, "id": "gps"})
        out.append({"type": "sensor.speedometer", "reading_frequency": 20, "id": "speed"})
        return out

    def set_global_plan(self, global_plan_gps, global_plan_world_coord):
        super().set_global_plan(global_plan_gps, global_plan_world_coord)
        self._set_route(self._global_plan)

    def _set_route(self, plan_gps) -> None:
        """[(gps {'lat', 'lon', 'z'}, RoadOption)] → [((x, y) metres, option)]."""
        self._route = [(gps_to_metres(float(g["lat"]), float(g["lon"])), opt)
                       for g, opt in plan_gps]
        self.route_index = 0
        self.instruction_kind = None

    def run_step(self, input_data, timestamp):
        self.tick += 1
        try:
            frame, position = self._read(input_data, timestamp)
        except _Dropped as e:
            return self._brake("sensor", str(e))
        if self.tick < self.config.warmup_ticks:
            return brake_control()
        if self.prev_control is not None and self.tick % self.config.model_every != 0:
            return self.prev_control
        kind, instruction = self._instruction(position)
        try:
            result = self._step(frame, instruction)
        except NotFound as e:                  # the server restarted: a new session next tick
            self.session_id = None
            return self._brake("session", f"server lost the session ({e}); opening a new one")
        except VLDriveError as e:
            return self._brake("server", f"server {self.config.url}: {e}")
        self.last_result = result
        self.instruction_kind = kind        # sent: a failed step resends it next time
        import carla
        control = carla.VehicleControl(steer=float(result.steer), throttle=float(result.throttle),
                                       brake=1.0 if result.brake else 0.0)
        if result.brake:
            control.throttle = 0.0
        self.prev_control = control
        return control

    def destroy(self):
        client = getattr(self, "client", None)
        if client is None:
            return
        if self.session_id is not None:
            try:
                client.close_session(self.session_id)
            except VLDriveError as e:
                log.warning("closing session: %s", e)
            self.session_id = None
        client.close()
        self.client = None

    # -- internals
    def _brake(self, key: str, why: str):
        self.brake_log(key, why)
        control = brake_control()
        self.prev_control = None          # the next model tick runs the model again
        return control

    def _read(self, input_data, timestamp):
        """CARLA's sensor dict → (Frame, position in metres or None). Raises _Dropped naming
        the missing sensor."""
        def get(sensor_id):
            item = input_data.get(sensor_id) if input_data else None
            data = item[1] if isinstance(item, (tuple, list)) and len(item) == 2 else item
            if data is None or (hasattr(data, "__len__") and len(data) == 0):
                raise _Dropped(f"sensor {sensor_id}: no data this tick (dropped)")
            return data
        cams = {}
        for sensor_id, view in CAMERA_IDS.items():
            try:
                cams[view] = _fit(bgra_to_rgb(get(sensor_id)), self.sizes[view])
            except ValueError as e:
                raise _Dropped(f"sensor {sensor_id}: {e}") from None
        raw = np.asarray(get("lidar"), dtype=np.float32)
        if raw.ndim != 2 or raw.shape[1] < 4:
            raise _Dropped(f"sensor lidar: expected N x 4 points, got shape {raw.shape}")
        raw = raw[:, :4]
        lidar = lidar_to_model(raw, self.prev_lidar, self.max_points, self._rng)
        self.prev_lidar = raw
        speed_data = get("speed")
        speed = float(speed_data["speed"] if isinstance(speed_data, dict) else speed_data)
        if not math.isfinite(speed):
            raise _Dropped(f"sensor speed: not finite ({speed})")
        position = None
        gps = input_data.get("gps")
        if gps is not None and gps[1] is not None and len(gps[1]) >= 2:
            lat, lon = float(gps[1][0]), float(gps[1][1])
            if math.isfinite(lat) and math.isfinite(lon):
                position = gps_to_metres(lat, lon)
        return Frame(cameras=cams, lidar=lidar, speed=max(0.0, speed),
                     timestamp=float(timestamp)), position

    def _instruction(self, position) -> tuple[str | None, str | None]:
        """(kind, text to send with this frame): the route's instruction when its kind changed
        (a new instruction clears the model's frame cache, so it is not resent each tick);
        text None when nothing changed. No route or no position: "follow the road"."""
        if not self._route or position is None:
            kind, iid = "follow_road", instruction_set.id_for("follow_road")
        else:
            kind, iid, self.route_index = route_instruction(self._route, position,
                                                            self.route_index)
        if kind == self.instruction_kind or (position is None and self.instruction_kind):
            return self.instruction_kind, None
        args = {}
        if instruction_set.get(iid).args:
            args["x"] = _route_distance_arg(self._route, position, self.route_index, kind)
        return kind, instruction_set.render(iid, **args)

    def _step(self, frame: Frame, instruction: str | None):
        if self.session_id is None:
            text = instruction or self.instruction or ""
            self.session_id = self.client.create_session(
                text, vehicle_id=self.config.vehicle_id).session_id
            self.instruction = text
            instruction = None
        self.frame_index = max(self.frame_index + 1, self.tick)
        r = self.client.step(self.session_id, self.frame_index, frame, instruction=instruction)
        if instruction is not None:
            self.instruction = instruction
        return r


class _Dropped(Exception):
    """A sensor missing from (or unusable in) this tick's input_data."""
