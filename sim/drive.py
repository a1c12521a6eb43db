"""Closed-loop driving on highway-env: :class:`VehicleSim` (one vehicle on one route) and
:func:`run_routes` (drive many routes against a VLDrive server, or with the expert).

The loop (10 Hz: one tick = one model step = two 20 Hz highway-env simulation steps)::

    sim = VehicleSim("intersection-left", seed=0, sensor_spec=client.model_info().sensor_spec)
    sid = client.create_session(sim.instruction).session_id
    while not sim.done:
        frame = sim.frame()                          # cameras, LiDAR, speed of this tick
        instruction, notice = sim.pending_text()     # what the navigator says now (or None)
        r = client.step(sid, sim.step_index, frame, instruction=instruction, notice=notice)
        sim.apply(r.steer, r.throttle, r.brake, waypoints=r.waypoints)
    result = sim.result()                            # RC / IS / DS, infractions, reason

Control mapping (server → highway-env ``ContinuousAction`` = [acceleration, steering], set up
by ``sim.scenarios`` with acceleration range ±8 m/s² and steering range ±π/4 rad):

* ``steering angle = steer × π/4`` (positive = right, as in CARLA and LMDrive's controller;
  highway-env's heading grows clockwise on screen, i.e. to the right), so LMDrive's controller
  output (|steer| ≤ 0.8) gives at most 36° of front-wheel angle on the 5 m kinematic bicycle;
* ``brake`` (a bool) → −6 m/s²; otherwise ``acceleration = 4 m/s² × throttle − (0.3 + 0.0025·v²)``
  (engine force minus rolling resistance and drag: throttle 0.75 gives +3 m/s² from rest, coasting
  slows down gently, top speed ≈ 33 m/s);
* the acceleration is bounded below by −v/0.1 s, so braking stops the car instead of reversing.

Collisions: highway-env stops a crashed vehicle for good. Here each new contact is scored once
(vehicle 0.60, obstacle 0.65), the other party is removed from the road and the ego carries on,
as the CARLA leaderboard does. NPCs that crash into each other are removed too (they would block
the road for ever).

Navigator: the scenario's script (``sim.scenarios``) is spoken when the ego's route progress
reaches each event; ``instructions="empty"`` never speaks (the instruction is ""),
``"misleading"`` also injects impossible instructions (LMDrive's evaluation: p = 0.2 per
instruction segment, each held 2 s, then the true instruction is repeated; every misleading
route gets at least one). ``notices=True`` adds the scenario's scheduled notice and an
"abrupt stop" notice when the vehicle ahead brakes hard (at most once per 80 ticks).
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sim.expert import Expert, ExpertAction, to_model_frame
from sim.scenarios import DT, HIGHWAY_LANE_M, SCENARIOS, Route, expand, make_scenario
from sim.scoring import RouteResult, RouteScorer, summarise
from sim.sensors import Cameras, Lidar, WorldMap, camera_sizes, object_boxes
from wire import instructions as instruction_set

try:                                   # the SDK's Frame (sim/client.py); a stand-in without it
    from sim.client import Frame
except ImportError:                    # pragma: no cover
    @dataclass
    class Frame:                       # type: ignore[no-redef]
        cameras: dict
        lidar: Any
        speed: float
        timestamp: float = 0.0

__all__ = ["VehicleSim", "run_routes", "drive_model", "drive_expert", "DriveReport",
           "TickRecord", "control_to_action", "future_waypoints", "SCENARIOS",
           "THROTTLE_ACCEL", "BRAKE_DECEL", "ACCEL_RANGE"]

THROTTLE_ACCEL = 4.0      # m/s² per unit throttle
BRAKE_DECEL = 6.0         # m/s² when brake is set
ACCEL_RANGE = 8.0         # ContinuousAction acceleration range ±8 m/s² (sim.scenarios)
MISLEAD_TICKS = 20        # a misleading instruction is held 2 s
NOTICE_GAP = 80           # ticks between two dynamic notices
LANE_SETTLE_M = 1.0       # lane_relative: the car is in a lane when its centre is this close …
LANE_SETTLE_RAD = 0.15    # … and its heading this close to the road's (highway: heading 0)


def control_to_action(steer: float, throttle: float, brake: bool, speed: float) -> np.ndarray:
    """Server controls → highway-env ContinuousAction [acceleration, steering] in [−1, 1]."""
    v = max(float(speed), 0.0)
    if brake:
        a = -BRAKE_DECEL
    else:
        a = THROTTLE_ACCEL * float(np.clip(throttle, 0.0, 1.0)) - (0.3 + 0.0025 * v * v)
    a = max(a, -v / DT)
    return np.array([np.clip(a / ACCEL_RANGE, -1.0, 1.0), np.clip(steer, -1.0, 1.0)],
                    dtype=np.float64)


@dataclass
class TickRecord:
    step: int
    x: float
    y: float
    heading: float
    speed: float
    s: float
    steer: float
    throttle: float
    brake: bool
    instruction: str | None = None        # text sent with this tick (None: unchanged)
    notice: str | None = None
    waypoints: np.ndarray | None = None   # the driver's waypoints (model frame), if any
    expert_waypoints: np.ndarray | None = None


def future_waypoints(history: list[TickRecord], i: int, horizon: int = 5,
                     every: int = 5) -> np.ndarray | None:
    """The *driven* future of tick ``i`` as training targets: ego positions at ticks
    i+5, i+10, …, i+25 (0.5 s apart) in tick i's model frame; None near the end."""
    last = i + horizon * every
    if last >= len(history):
        return None
    h = history[i]
    pts = np.array([[history[i + k * every].x, history[i + k * every].y]
                    for k in range(1, horizon + 1)])
    return to_model_frame(pts, (h.x, h.y), h.heading)


class VehicleSim:
    """One simulated vehicle on one route (see the module docstring)."""

    def __init__(self, scenario: str, seed: int = 0, sensor_spec: dict | None = None, *,
                 instructions: str = "normal", notices: bool = False,
                 misleading_p: float = 0.2, lidar: Lidar | None = None,
                 route_m: float | None = None, lane_relative: bool = False):
        if instructions not in ("normal", "empty", "misleading"):
            raise ValueError(f"instructions: must be normal, empty or misleading, "
                             f"got {instructions!r}")
        self.scenario = scenario
        self.seed = int(seed)
        self.mode = instructions
        self.notices_enabled = bool(notices)
        self.misleading_p = float(misleading_p)
        self.sc = make_scenario(scenario, seed, route_m=route_m)
        self.env = self.sc.env
        self.route = self.sc.route
        self.scorer = RouteScorer(self.route)
        self.expert = Expert(self.route, self.sc.cruise_speed,
                             zones=self.sc.info.get("zones", ()))
        # lane_relative (data collection): on a follow-the-lane highway route the expert
        # follows the lane the car OCCUPIES, so a car pushed across a lane line by the DART
        # noise is labelled "keep this lane", not "change back": "follow the lane" means the
        # lane the camera sees the car in. (The scorer keeps the route: it is parallel.)
        self.lane_relative = bool(lane_relative) and self._follows_lanes()
        self._expert_lane = self.sc.info.get("lane")
        self.sensor_spec = sensor_spec
        self._lidar = lidar
        self._world: WorldMap | None = None
        self._cameras: Cameras | None = None
        self._colors: dict = {}                    # object -> palette index (object_boxes)
        self._frame_cache: tuple[int, Frame] | None = None
        self._rng = np.random.default_rng([self.seed, SCENARIOS.index(scenario), 99])
        self._lanes = [ln for to in self.env.road.network.graph.values()
                       for ls in to.values() for ln in ls]
        self.step_index = 0
        self.history: list[TickRecord] = []
        self.spoken: list[dict] = []               # every text the navigator said, with tick
        self.last_expert: ExpertAction | None = None
        self.timing = {"sim_s": 0.0, "render_s": 0.0, "lidar_s": 0.0, "ticks": 0, "frames": 0}
        # keyed by the objects (identity hashing), never id(): a removed car's id can be reused
        # by a later one, whose contact would then go uncounted
        self._contacts: set = set()
        # navigator state
        self._next_event = 0
        self._true_text = ""
        self.instruction = ""
        self.instruction_id: int | None = None
        self._pending: tuple[str | None, str | None] = (None, None)
        self._mislead_plan = self._plan_misleading() if instructions == "misleading" else []
        self._mislead_until: int | None = None
        self._notice_plan = list(self.sc.notices) if notices else []
        self._last_dynamic_notice = -NOTICE_GAP
        self._lead_speed: dict = {}                # lead vehicle -> its speed a tick ago
        self._navigate(initial=True)

    # --- sensors ---------------------------------------------------------------------------
    @property
    def world(self) -> WorldMap:
        if self._world is None:
            self._world = WorldMap.for_route(self.env.road.network, self.route.points,
                                             seed=self.seed)
        return self._world

    @property
    def ego(self):
        return self.env.vehicle

    @property
    def done(self) -> bool:
        return self.scorer.done

    @property
    def steps(self) -> int:
        return self.step_index

    def frame(self) -> Frame:
        """The sensors of the current state (cached within a tick)."""
        if self._frame_cache is not None and self._frame_cache[0] == self.step_index:
            return self._frame_cache[1]
        if self._cameras is None:
            self._cameras = Cameras(camera_sizes(self.sensor_spec))
        if self._lidar is None:
            self._lidar = Lidar()
        ego = self.ego
        world = self.world
        boxes = object_boxes(ego, self.env.road.vehicles, self.env.road.objects, self._colors)
        t0 = time.perf_counter()
        cams = self._cameras.render(world, ego.position, float(ego.heading), boxes)
        t1 = time.perf_counter()
        pts = self._lidar.scan(world, ego.position, float(ego.heading), boxes)
        t2 = time.perf_counter()
        self.timing["render_s"] += t1 - t0
        self.timing["lidar_s"] += t2 - t1
        self.timing["frames"] += 1
        fr = Frame(cameras=cams, lidar=pts, speed=float(max(ego.speed, 0.0)),
                   timestamp=round(self.step_index * DT, 6))
        self._frame_cache = (self.step_index, fr)
        return fr

    # --- navigator -------------------------------------------------------------------------
    def pending_text(self) -> tuple[str | None, str | None]:
        """(new instruction, notice) the navigator gives at this tick, None where nothing new.
        The same within a tick; cleared by :meth:`apply`. The first instruction is not
        pending: it is ``self.instruction`` at construction (pass it to create_session)."""
        return self._pending

    def _plan_misleading(self) -> list[tuple[float, int]]:
        sc = self.sc
        segments = []
        for k, ev in enumerate(sc.events):
            end = sc.events[k + 1].s if k + 1 < len(sc.events) else self.route.length
            segments.append((ev.s, end))
        plan = []

        def draw(seg):
            for w in sc.misleading:
                lo, hi = max(seg[0] + 3.0, w.s0), min(seg[1] - 3.0, w.s1)
                if hi > lo and w.ids:
                    return float(self._rng.uniform(lo, hi)), int(self._rng.choice(w.ids))
            return None

        for seg in segments:
            if self._rng.uniform() < self.misleading_p:
                d = draw(seg)
                if d:
                    plan.append(d)
        if not plan:                                   # every misleading route tests it once
            for seg in sorted(segments, key=lambda g: g[0] - g[1]):
                d = draw(seg)
                if d:
                    plan.append(d)
                    break
        return sorted(plan)

    def _say(self, text: str, iid: int | None, kind: str) -> None:
        self.instruction = text
        self.instruction_id = iid
        self.spoken.append({"step": self.step_index, "s": round(self.scorer.progress, 2),
                            "kind": kind, "id": iid, "text": text})

    def _navigate(self, initial: bool = False) -> None:
        s = self.scorer.progress
        instr: str | None = None
        notice: str | None = None
        if self.mode != "empty":
            fired = None
            while (self._next_event < len(self.sc.events)
                   and self.sc.events[self._next_event].s <= s + 1e-9):
                fired = self.sc.events[self._next_event]
                self._next_event += 1
            if fired is not None:
                text = fired.text(s)
                self._true_text = text
                self._mislead_until = None
                self._say(text, fired.instruction_id(), "navigation")
                instr = None if initial else text
            elif self._mislead_until is not None and self.step_index >= self._mislead_until:
                self._mislead_until = None
                self._say(self._true_text, self._true_id(), "restore")
                instr = self._true_text
            elif (self._mislead_plan and self._mislead_plan[0][0] <= s
                  and self._mislead_until is None and not initial):
                _, iid = self._mislead_plan.pop(0)
                ins = instruction_set.get(iid)
                text = (instruction_set.render(iid, rng=self._rng, x=float(self._rng.uniform(20, 60)))
                        if ins.args else instruction_set.render(iid, rng=self._rng))
                self._mislead_until = self.step_index + MISLEAD_TICKS
                self._say(text, iid, "misleading")
                instr = text
        if self.notices_enabled:
            if self._notice_plan and self._notice_plan[0][0] <= s:
                _, nid = self._notice_plan.pop(0)
                notice = instruction_set.render(nid, rng=self._rng)
            elif self._abrupt_stop_ahead() and \
                    self.step_index - self._last_dynamic_notice >= NOTICE_GAP:
                notice = instruction_set.render(52, rng=self._rng)
            if notice is not None:
                self._last_dynamic_notice = self.step_index
                self.spoken.append({"step": self.step_index, "s": round(s, 2),
                                    "kind": "notice", "text": notice})
        self._pending = (instr, notice)

    def manoeuvre_windows(self) -> list[tuple[float, float]]:
        """Route-progress spans (m) where the car is mid-manoeuvre: crossing an intersection,
        on a roundabout's ring until its exit, changing lanes. An end-of-instruction firing in
        one of them drops the LM's visual context while the car still needs it."""
        i = self.sc.info
        if "s_junction" in i:
            return [(float(i["s_junction"]), float(i["s_exit"]))]
        if "s_ring" in i:
            return [(float(i["s_ring"]), float(i["s_exit"]))]
        if "s_lane_change" in i:
            return [(float(i["s_lane_change"]),
                     float(i["s_lane_change"]) + float(i["lane_change_length"]))]
        return []

    def instruction_end_m(self) -> float:
        """Metres of route until the instruction now in force is done (the navigator's next
        instruction, or the route's end)."""
        s = self.scorer.progress
        nxt = self.sc.events[self._next_event].s if self._next_event < len(self.sc.events) \
            else self.route.length
        return max(0.0, float(nxt) - s)

    def _true_id(self) -> int | None:
        k = self._next_event - 1
        return self.sc.events[k].instruction_id() if k >= 0 else None

    def _abrupt_stop_ahead(self) -> bool:
        ego = self.ego
        F = np.array([math.cos(ego.heading), math.sin(ego.heading)])
        found = False
        speeds = {}
        for v in self.env.road.vehicles:
            if v is ego:
                continue
            d = v.position - ego.position
            fwd, lat = float(d @ F), float(abs(d[0] * F[1] - d[1] * F[0]))
            if 0 < fwd < 25 and lat < 2.5:
                prev = self._lead_speed.get(v)
                if prev is not None and (prev - v.speed) / DT > 3.0:
                    found = True
                speeds[v] = float(v.speed)
        self._lead_speed = speeds
        return found

    # --- the expert ------------------------------------------------------------------------
    def _follows_lanes(self) -> bool:
        """A highway route that only follows its lane (no lane change instructed)."""
        return self.sc.group == "highway" and "s_lane_change" not in self.sc.info \
            and "lanes" in self.sc.info

    def occupied_lane(self) -> int | None:
        """The highway lane the ego's centre is in (lanes are 4 m wide, lane k at y = 4k), or
        None off the highway."""
        if self.sc.group != "highway" or "lanes" not in self.sc.info:
            return None
        k = int(round(float(self.ego.position[1]) / HIGHWAY_LANE_M))
        return min(max(k, 0), int(self.sc.info["lanes"]) - 1)

    def _retarget_expert(self) -> None:
        """Move the expert to the occupied lane once the car has SETTLED in it (centre within
        LANE_SETTLE_M of the lane's centre line, heading within LANE_SETTLE_RAD of the road's):
        a car only crossing a line is brought back, as before. Switching at the line itself
        cascaded: at a steep heading the expert overshot into the next lane, switched again,
        and left the road."""
        lane = self.occupied_lane()
        if lane is None or lane == self._expert_lane:
            return
        ego = self.ego
        if abs(float(ego.position[1]) - lane * HIGHWAY_LANE_M) > LANE_SETTLE_M or \
                abs(math.remainder(float(ego.heading), 2 * math.pi)) > LANE_SETTLE_RAD:
            return
        shift = (lane - int(self.sc.info["lane"])) * HIGHWAY_LANE_M
        pts = self.route.points + np.array([0.0, shift])
        old = self.expert
        self.expert = Expert(Route(pts, smooth=0.0), self.sc.cruise_speed,
                             zones=self.sc.info.get("zones", ()))
        self.expert._i = old._i                       # the speed loop goes on as it was
        self._expert_lane = lane

    def others(self) -> list:
        """Every other road user and object: what the expert plans around."""
        return [v for v in self.env.road.vehicles if v is not self.ego] + \
            list(self.env.road.objects)

    def expert_action(self) -> tuple[float, float, bool]:
        """The reference driver's (steer, throttle, brake) for the current state; its planned
        waypoints (model frame) are in ``self.last_expert.waypoints``. With ``lane_relative``
        its route is first moved to the lane the car occupies (``self.expert.route``)."""
        if self.lane_relative:
            self._retarget_expert()
        self.last_expert = self.expert.act(self.ego, self.others())
        a = self.last_expert
        return a.steer, a.throttle, a.brake

    # --- stepping --------------------------------------------------------------------------
    def apply(self, steer: float, throttle: float, brake: bool, waypoints=None) -> None:
        """Apply one tick of control (10 Hz) and advance the simulation and the navigator."""
        if self.done:
            raise RuntimeError("route is over: check sim.done before apply()")
        vals = [float(steer), float(throttle)]
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("steer / throttle: must be finite")
        ego = self.ego
        wp = None if waypoints is None else np.asarray(waypoints, dtype=np.float64).copy()
        ewp = None
        if self.last_expert is not None and self.history is not None:
            ewp = self.last_expert.waypoints
        self.history.append(TickRecord(
            step=self.step_index, x=float(ego.position[0]), y=float(ego.position[1]),
            heading=float(ego.heading), speed=float(ego.speed), s=float(self.scorer.progress),
            steer=float(np.clip(steer, -1, 1)), throttle=float(np.clip(throttle, 0, 1)),
            brake=bool(brake), instruction=self._pending[0], notice=self._pending[1],
            waypoints=wp, expert_waypoints=ewp))
        self.last_expert = None
        action = control_to_action(steer, throttle, bool(brake), ego.speed)
        t0 = time.perf_counter()
        self.env.step(action)
        collisions = self._collisions()
        on_lane = self._on_lane()
        self.timing["sim_s"] += time.perf_counter() - t0
        self.timing["ticks"] += 1
        self.step_index += 1
        self.scorer.update(self.ego.position, float(self.ego.speed), on_lane, collisions)
        self._navigate()

    def stop(self, reason: str = "max_steps") -> None:
        self.scorer.stop(reason)

    def _collisions(self) -> list[tuple[str, str]]:
        from highway_env import utils
        from highway_env.vehicle.kinematics import Vehicle as _V
        road = self.env.road
        ego = self.ego
        out = []
        if ego.crashed:
            partners = []
            for o in list(road.vehicles) + list(road.objects):
                if o is ego:
                    continue
                if np.linalg.norm(o.position - ego.position) > (ego.diagonal + o.diagonal) / 2 + 1:
                    continue
                hit = utils.are_polygons_intersecting(ego.polygon(), o.polygon(),
                                                      np.zeros(2), np.zeros(2))[0]
                if hit or getattr(o, "crashed", False) or getattr(o, "hit", False):
                    partners.append(o)
            for o in partners:
                static = not isinstance(o, _V)
                if o not in self._contacts:
                    self._contacts.add(o)
                    out.append(("collision_static" if static else "collision_vehicle",
                                type(o).__name__))
                if static:
                    road.objects.remove(o)
                else:
                    road.vehicles.remove(o)
            ego.crashed = False
            ego.impact = None
        # NPCs that crashed into each other would block the road for ever
        road.vehicles = [v for v in road.vehicles if v is ego or not v.crashed]
        return out

    def _on_lane(self) -> bool:
        return self.on_lane_at(self.ego.position, float(self.ego.heading))

    def on_lane_at(self, position, heading: float) -> bool:
        """On a lane (centre within half the lane width + 0.3 m) that runs within 90° of
        ``heading``: the scorer's off-lane test."""
        p = np.asarray(position, dtype=np.float64)
        for lane in self._lanes:
            lon, lat = lane.local_coordinates(p)
            if -1.0 <= lon <= lane.length + 1.0 and abs(lat) <= lane.width_at(lon) / 2 + 0.3:
                d = (float(heading) - float(lane.heading_at(lon)) + math.pi) % (2 * math.pi)
                if abs(d - math.pi) < math.pi / 2:
                    return True
        return False

    def result(self) -> RouteResult:
        n = max(self.timing["ticks"], 1)
        f = max(self.timing["frames"], 1)
        extra = {"instructions_mode": self.mode, "spoken": self.spoken,
                 "timing_ms": {"sim_step": round(1000 * self.timing["sim_s"] / n, 3),
                               "render": round(1000 * self.timing["render_s"] / f, 3),
                               "lidar": round(1000 * self.timing["lidar_s"] / f, 3)}}
        return self.scorer.result(self.scenario, self.seed, extra)


# --- many routes -----------------------------------------------------------------------------

@dataclass
class DriveReport:
    results: list[RouteResult]
    driver: str = "model"
    instructions: str = "normal"
    meta: dict = field(default_factory=dict)

    def by_scenario(self) -> dict[str, dict]:
        names = []
        for r in self.results:
            if r.scenario not in names:
                names.append(r.scenario)
        return {n: summarise([r for r in self.results if r.scenario == n]) for n in names}

    def summary(self) -> dict:
        return summarise(self.results)

    def table(self) -> str:
        head = (f"{'scenario':<24}{'routes':>7}{'RC':>8}{'IS':>8}{'DS':>8}{'done':>8}"
                f"{'coll':>6}{'off%':>7}")
        lines = [head, "-" * len(head)]

        def row(name, s):
            return (f"{name:<24}{s['routes']:>7}{s['rc']:>8.1f}{s['is']:>8.3f}{s['ds']:>8.1f}"
                    f"{str(s['completed']) + '/' + str(s['routes']):>8}{s['collisions']:>6}"
                    f"{s.get('off_lane_pct', 0.0):>7.2f}")
        for name, s in self.by_scenario().items():
            lines.append(row(name, s))
        lines.append("-" * len(head))
        lines.append(row("overall", self.summary()))
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {"driver": self.driver, "instructions": self.instructions, "meta": self.meta,
                "summary": self.summary(), "scenarios": self.by_scenario(),
                "routes": [r.to_dict() for r in self.results]}


def drive_model(client, sim: VehicleSim, max_steps: int | None = None, on_tick=None) -> dict:
    """Drive ``sim``'s route to its end with the server behind ``client`` (an SDK ``Client``):
    one session, one step per tick with the navigator's texts, the answer's controls applied
    (``on_tick(sim, answer)``, if given, sees each answer before its controls are applied).
    A server error ends the route (reason ``error``). → per-route extras (session id,
    end_fired count and where each firing was — step, route progress, metres left of the
    instruction, mid-manoeuvre or not —, the server's mean step times, the error if any)."""
    info = client.create_session(sim.instruction)
    sid = info.session_id
    stats = {"model_ms": [], "total_ms": [], "end_fired": 0, "fired_at": [], "error": None}
    try:
        while not sim.done:
            if max_steps is not None and sim.step_index >= max_steps:
                sim.stop("max_steps")
                break
            fr = sim.frame()
            instr, notice = sim.pending_text()
            try:
                r = client.step(sid, sim.step_index, fr, instruction=instr, notice=notice)
            except Exception as e:   # a server error ends this route, the run goes on
                stats["error"] = f"{type(e).__name__}: {e}"
                sim.stop("error")
                break
            stats["model_ms"].append(float(r.model_ms))
            stats["total_ms"].append(float(r.total_ms))
            if r.end_fired:
                stats["end_fired"] += 1
                prog = sim.scorer.progress
                stats["fired_at"].append({
                    "step": sim.step_index, "s": round(prog, 2),
                    "to_end_m": round(sim.instruction_end_m(), 2),
                    "mid_manoeuvre": any(a <= prog <= b for a, b in sim.manoeuvre_windows())})
            if on_tick is not None:
                on_tick(sim, r)
            sim.apply(r.steer, r.throttle, r.brake, waypoints=r.waypoints)
    finally:
        try:
            client.close_session(sid)
        except Exception:
            pass
    out = {"session_id": sid, "end_fired": stats["end_fired"], "end_fired_at": stats["fired_at"]}
    if stats["total_ms"]:
        out["server_total_ms_mean"] = round(float(np.mean(stats["total_ms"])), 3)
        out["server_model_ms_mean"] = round(float(np.mean(stats["model_ms"])), 3)
    if stats["error"]:
        out["error"] = stats["error"]
    return out


def drive_expert(sim: VehicleSim, max_steps: int | None = None, controller=None) -> dict:
    """Drive ``sim``'s route with the simulator's expert; with ``controller`` (anything with
    ``.step(waypoints, speed)`` → ``.steer`` / ``.throttle`` / ``.brake``, e.g.
    ``vldrive.control.Controller``) the expert's waypoints go through it instead of the
    expert's own controls. → per-route extras (none)."""
    ctl = controller
    while not sim.done:
        if max_steps is not None and sim.step_index >= max_steps:
            sim.stop("max_steps")
            break
        steer, throttle, brake = sim.expert_action()
        wp = sim.last_expert.waypoints
        if ctl is not None:      # the expert's waypoints through LMDrive's controller
            c = ctl.step(wp, max(float(sim.ego.speed), 0.0))
            steer, throttle, brake = c.steer, c.throttle, c.brake
        sim.apply(steer, throttle, brake, waypoints=wp)
    return {}


def run_routes(client, scenarios, routes: int = 1, seed: int = 0, driver: str = "model",
               instructions: str = "normal", report_dir: Path | str | None = None,
               progress: bool = True, max_steps: int | None = None, notices: bool = False,
               sensor_spec: dict | None = None, route_m: float | None = None,
               controller_factory=None, *, pairs=None, on_route=None,
               meta: dict | None = None) -> DriveReport:
    """Drive ``routes`` routes (seeds ``seed``, ``seed+1``, …) of every scenario.

    ``scenarios``: names or group names (list or comma-separated); or ``pairs``, a list of
    (scenario, route seed) to drive instead, in that order. ``driver``: ``"model"``
    (the server behind ``client``, an SDK ``Client``), ``"expert"`` (no server; ``client`` may
    be None) or ``"expert-controller"`` (the expert's waypoints through LMDrive's controller,
    checking the waypoint frame and the control mapping without a server; the controller comes
    from ``controller_factory()``, e.g. ``vldrive.control.Controller`` in the layer above). With
    ``report_dir`` a bird's-eye PNG per route and ``report.json`` are written there.
    ``max_steps`` ends a route after that many ticks (reason ``max_steps``); ``route_m`` cuts
    every route to its first metres (quick smoke runs).

    Hooks for callers that need more per route (``vldrive eval``): ``on_route(sim, result)``
    runs once a route is driven and scored, before its PNG, with the ``VehicleSim`` still
    whole (its ``history``, its scenario); a dict it returns is merged into ``result.extra``
    last. ``meta`` is merged into the report's ``meta``.
    """
    if driver not in ("model", "expert", "expert-controller"):
        raise ValueError(f"driver: must be model, expert or expert-controller, got {driver!r}")
    if driver == "expert-controller" and controller_factory is None:
        raise ValueError("controller_factory: required for driver='expert-controller'")
    if pairs is None:
        names = expand(scenarios)
        plan = [(n, int(seed) + k) for n in names for k in range(int(routes))]
        run_meta = {"scenarios": names, "routes": int(routes), "seed": int(seed)}
    else:
        plan = [(str(n), int(s)) for n, s in pairs]
        bad = sorted({n for n, _ in plan if n not in SCENARIOS})
        if bad:                                 # before anything is driven
            raise ValueError(f"pairs: unknown scenario(s) {', '.join(bad)}")
        run_meta = {"scenarios": list(dict.fromkeys(n for n, _ in plan)),
                    "seeds": sorted({s for _, s in plan})}
    if driver == "model":
        if client is None:
            raise ValueError("client: required for driver='model'")
        if sensor_spec is None:
            sensor_spec = client.model_info().sensor_spec
    report_dir = Path(report_dir) if report_dir is not None else None
    if report_dir is not None:
        report_dir.mkdir(parents=True, exist_ok=True)
    results = []
    t_start = time.perf_counter()
    for name, rs in plan:
        t0 = time.perf_counter()
        sim = VehicleSim(name, rs, sensor_spec, instructions=instructions, notices=notices,
                         route_m=route_m)
        if driver == "model":
            extra = drive_model(client, sim, max_steps)
        else:
            extra = drive_expert(sim, max_steps, controller_factory()
                                 if driver == "expert-controller" else None)
        res = sim.result()
        res.extra.update(extra)
        res.extra["driver"] = driver
        res.extra["wall_s"] = round(time.perf_counter() - t0, 3)
        if on_route is not None:
            res.extra.update(on_route(sim, res) or {})
        if report_dir is not None:
            from sim.bev import save_route_png
            png = report_dir / f"{name}_seed{rs}.png"
            save_route_png(sim, res, png)
            res.extra["png"] = str(png)
        sim.env.close()
        results.append(res)
        if progress:
            print(f"[sim] {name} seed={rs}: RC={res.rc:.1f} IS={res.is_:.3f} "
                  f"DS={res.ds:.1f} {res.reason} steps={res.steps} "
                  f"({res.extra['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    report = DriveReport(results, driver=driver, instructions=instructions,
                         meta={**run_meta, "max_steps": max_steps, "notices": bool(notices),
                               "route_m": route_m, **(meta or {}),
                               "wall_s": round(time.perf_counter() - t_start, 3)})
    if report_dir is not None:
        (report_dir / "report.json").write_text(json.dumps(report.to_json(), indent=1,
                                                           default=_json_default))
    return report


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return str(o)
