"""The reference driver: pure pursuit on the route + a speed plan + a PI speed controller.

``Expert(route, cruise_speed).act(ego, others)`` returns an :class:`ExpertAction` with the
server's control convention (``steer`` ∈ [−1, 1], positive = right; ``throttle`` ∈ [0, 0.75];
``brake`` a bool) and the expert's own future **waypoints in the model frame** (5 points,
0.5 s apart, x right, forward = −y: LMDrive's waypoint head's frame), which are the training
targets the planner intends; the simulator can also label the *driven* future (see
``sim.drive.future_waypoints``).

* Lateral: pure pursuit from the rear axle of highway-env's kinematic bicycle (wheelbase =
  ``Vehicle.LENGTH`` = 5 m, steering = ``steer × π/4``), look-ahead 4–12 m growing with speed.
* Speed plan: the cruise speed, capped by the route curvature ahead (lateral acceleration
  ≤ 2 m/s², reached with ≤ 2 m/s² of braking) and by every object whose present or predicted
  position (constant velocity, 0–2 s) lies in the corridor of the route ahead (±2.4 m): the
  speed from which the ego can stop (3 m/s²) short of it, or follow it (a lead vehicle moving
  along the route keeps its speed with a 3 m + 0.8 s gap).
* Yield zones (the junction of an intersection, the merge into a roundabout; the scenario's
  ``info["zones"]``): before entering, the ego predicts every other vehicle along its own
  route (constant speed along its lanes, 0–7 s; a vehicle slower than 3 m/s is assumed to
  possibly pull away at 2.5 m/s², since highway-env's yielding cars stop and go) and, if one
  will be in the zone
  while the ego would be (its entry time − 0.5 s to its exit time + 1 s), stops 1.5 m before
  the zone. Inside a zone it is committed: only objects actually in its corridor slow it
  (and highway-env's priority vehicles do not yield to it: the major road has the right of
  way at the intersection).
* Longitudinal: throttle = drag feed-forward + PI on the speed error (clipped to [0, 0.75]);
  brake when the ego is more than 0.6 m/s over the plan or the plan is a stop.

numpy only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.scenarios import DT, Route

__all__ = ["Expert", "ExpertAction", "to_model_frame", "WHEELBASE", "MAX_STEER_RAD"]

WHEELBASE = 5.0                  # highway-env Vehicle.LENGTH (bicycle with lf = lr = L/2)
MAX_STEER_RAD = math.pi / 4      # the ContinuousAction steering range used by sim.scenarios
LAT_ACC = 2.0                    # m/s², comfortable lateral acceleration in curves
DECEL = 2.0                      # m/s², comfortable braking towards a curve
STOP_DECEL = 3.0                 # m/s², braking for objects in the path
CORRIDOR = 2.4                   # m, half-width of the route corridor an object must be in


def to_model_frame(points, pos, heading: float) -> np.ndarray:
    """World points (N, 2) → model frame (x right, y backward: forward = −y)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(pos, dtype=np.float64)
    ch, sh = math.cos(heading), math.sin(heading)
    fwd = d[..., 0] * ch + d[..., 1] * sh
    right = -d[..., 0] * sh + d[..., 1] * ch
    return np.stack([right, -fwd], axis=-1)


@dataclass
class ExpertAction:
    steer: float
    throttle: float
    brake: bool
    target_speed: float
    waypoints: np.ndarray         # (5, 2) model frame, 0.5 s apart
    s: float                      # the ego's route position


START_ACC = 2.5                  # m/s², how a stopped / slow vehicle may pull away
SLOW = 3.0                       # m/s, below this a vehicle is assumed to possibly pull away


def _travel(speed: float, times: np.ndarray) -> np.ndarray:
    """Distance covered at ``times``: constant speed, or for a slow vehicle (one that may be
    about to pull away: highway-env's yielding cars stop and go every 0.5 s) accelerating at
    START_ACC up to 9 m/s."""
    if speed >= SLOW:
        return speed * times
    vmax = 9.0
    t_acc = (vmax - speed) / START_ACC
    acc = speed * times + 0.5 * START_ACC * times ** 2
    cruise = speed * t_acc + 0.5 * START_ACC * t_acc ** 2 + vmax * (times - t_acc)
    return np.where(times <= t_acc, acc, cruise)


def _predict_along_route(o, times: np.ndarray) -> np.ndarray | None:
    """Positions of a highway-env vehicle at ``times`` along its lane and planned route
    (:func:`_travel`; highway-env's own ``predict_trajectory_constant_speed`` jumps for the tick
    in which the vehicle changes lane: it measures the position on the new lane but walks the
    route from the old one). None without a lane."""
    lane = getattr(o, "lane", None)
    li = getattr(o, "lane_index", None)
    if lane is None or li is None:
        return None
    try:
        net = o.road.network
        lon = float(lane.local_coordinates(o.position)[0])
        lanes = [lane]
        route = list(getattr(o, "route", None) or [])
        k = next((i for i, r in enumerate(route) if r[:2] == li[:2]), None)
        if k is not None:
            for a, b, idx in route[k + 1:k + 4]:
                lanes.append(net.get_lane((a, b, idx if idx is not None else 0)))
        d = lon + _travel(float(o.speed), times)
        out = np.empty((len(times), 2))
        for j, dj in enumerate(d):
            for ln in lanes:
                if dj <= ln.length or ln is lanes[-1]:
                    out[j] = ln.position(dj, 0.0)
                    break
                dj -= ln.length
        return out
    except Exception:
        return None


class Expert:
    def __init__(self, route: Route, cruise_speed: float = 8.0, *, zones=()):
        self.route = route
        self.cruise = float(cruise_speed)
        self.zones = [(float(a), float(b)) for a, b in zones]
        self._zone_pts = [route.points[(route.s >= a - 3.0) & (route.s <= b + 3.0)]
                          for a, b in self.zones]
        self._hint = 0
        self._i = 0.0
        k = np.abs(route.curvature)
        self._v_curve = np.sqrt(LAT_ACC / np.maximum(k, 1e-4))
        self._v_curve = np.minimum(self._v_curve, self.cruise)
        # backward pass: the speed allowed at s so that each later curve is reached at its limit
        v = self._v_curve.copy()
        for i in range(len(v) - 2, -1, -1):
            v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * DECEL * route.ds))
        self._v_allow = v

    def reset(self) -> None:
        self._hint, self._i = 0, 0.0

    # --- speed plan ---
    def _in_zone(self, s: float) -> bool:
        return any(a - 1.0 <= s <= b for a, b in self.zones)

    def _time_to(self, d: float, v0: float) -> float:
        """Seconds to drive d metres from v0, accelerating at 2.5 m/s² up to the cruise speed."""
        if d <= 0:
            return 0.0
        a, vmax = 2.5, max(self.cruise, v0, 0.5)
        d_acc = (vmax ** 2 - v0 ** 2) / (2 * a)
        if d <= d_acc:
            return (-v0 + math.sqrt(v0 * v0 + 2 * a * d)) / a
        return (vmax - v0) / a + (d - d_acc) / vmax

    def _zone_limit(self, s: float, speed: float, others, ego_pos, F) -> float:
        limit = math.inf
        front = s + WHEELBASE / 2
        for (z0, z1), zpts in zip(self.zones, self._zone_pts):
            if front >= z0 - 0.5 or s > z1 or z0 - front > 45.0 or not len(zpts):
                continue
            stop_gap = z0 - 1.5 - front
            if speed > 1.0 and speed * speed / (2 * max(stop_gap, 1e-3)) > 6.0:
                continue                       # too late to stop short of it: go
            t_in = self._time_to(z0 - front, speed) - 0.5
            t_out = self._time_to(z1 + WHEELBASE - s, speed) + 1.0
            if self._conflict(zpts, others, s, t_in, t_out, ego_pos, F) is not None:
                limit = min(limit, math.sqrt(2 * STOP_DECEL * max(0.0, stop_gap - 0.5)))
        return limit

    _TIMES = np.arange(0.0, 7.01, 0.5)

    def _conflict(self, zpts, others, s, t_in, t_out, ego_pos, F):
        """The first object predicted in the zone while the ego would be (or None)."""
        r = self.route
        times = self._TIMES[self._TIMES <= t_out]
        for o in others:
            if not hasattr(o, "speed"):
                continue
            p0 = np.asarray(o.position, dtype=np.float64)
            d = p0 - ego_pos
            fwd = float(d @ F)
            if fwd < 0.0 and abs(float(d[0] * F[1] - d[1] * F[0])) < CORRIDOR + 0.6:
                continue                           # behind us in our lane: it follows us
            so, lat, dist, _ = r.project(p0)
            if dist < CORRIDOR and so > s:
                dh = (float(o.heading) - r.heading_at(so) + math.pi) % (2 * math.pi) - math.pi
                if abs(dh) < math.radians(30):
                    continue                       # ahead of us on our path: a lead vehicle
            reach = float(_travel(float(o.speed), np.array([t_out]))[0]) + 8.0
            if float(np.min(np.sum((zpts - p0) ** 2, 1))) > reach ** 2:
                continue
            pred = _predict_along_route(o, times)
            if pred is None:
                vel = float(o.speed) * np.array([math.cos(o.heading), math.sin(o.heading)])
                pred = p0 + times[:, None] * vel
            # 0.125 s steps between the 0.5 s predictions: a fast car crosses a zone quickly
            fine_t = np.arange(0.0, times[-1] + 1e-9, 0.125)
            fine = np.stack([np.interp(fine_t, times, pred[:, 0]),
                             np.interp(fine_t, times, pred[:, 1])], 1)
            d2 = np.min(np.sum((fine[:, None, :] - zpts[None]) ** 2, axis=2), axis=1)
            inside = d2 < (CORRIDOR + 0.8) ** 2
            if np.any(inside & (fine_t >= t_in)) or inside[0]:
                return o
        return None

    def _object_limit(self, s: float, speed: float, others, ego_pos, F) -> float:
        r = self.route
        limit = math.inf
        horizon = max(15.0, speed * 4.0 + 10.0)
        all_taus = (0.0,) if self._in_zone(s) else (0.0, 0.5, 1.0, 1.5, 2.0)
        for o in others:
            p0 = np.asarray(o.position, dtype=np.float64)
            if np.sum((p0 - ego_pos) ** 2) > (horizon + 40.0) ** 2:
                continue
            # predictions only for objects ahead of our front (one behind us is its problem)
            taus = all_taus if float((p0 - ego_pos) @ F) > WHEELBASE / 2 else (0.0,)
            vel = float(o.speed) * np.array([math.cos(o.heading), math.sin(o.heading)])
            half_len = 0.5 * float(getattr(o, "LENGTH", 5.0))
            for tau in taus:
                p = p0 + vel * tau
                so, lat, dist, _ = r.project(p, hint=self._hint, back=3,
                                             ahead=int(horizon / r.ds) + 5)
                if so <= s + 0.5 or so > s + horizon or abs(lat) > CORRIDOR \
                        or dist > CORRIDOR + 0.5:
                    continue
                gap = so - s - WHEELBASE / 2 - half_len
                tang = r.tangent[r.index_at(so)]
                v_par = float(vel @ tang) if tau == 0.0 else 0.0
                v_par = max(v_par, 0.0) if v_par > 0.5 * float(o.speed) else 0.0
                margin = 3.0 + 0.8 * speed if tau == 0.0 else 3.0
                allowed = math.sqrt(max(0.0, v_par ** 2 + 2 * STOP_DECEL * (gap - margin)))
                if tau > 0.0 and gap > 0.8 * speed * tau + 6.0:
                    continue        # the predicted point is well beyond where we will be
                limit = min(limit, allowed)
                break
        return limit

    def target_speed(self, s: float, speed: float, others, ego_pos, F) -> float:
        v = float(np.interp(s, self.route.s, self._v_allow))
        v = min(v, self._object_limit(s, speed, others, ego_pos, F))
        if self.zones:
            v = min(v, self._zone_limit(s, speed, others, ego_pos, F))
        return max(0.0, v)

    # --- control ---
    def act(self, ego, others=()) -> ExpertAction:
        r = self.route
        pos = np.asarray(ego.position, dtype=np.float64)
        h = float(ego.heading)
        v = max(float(ego.speed), 0.0)
        F = np.array([math.cos(h), math.sin(h)])
        rear = pos - 0.5 * WHEELBASE * F
        s, _, _, self._hint = r.project(pos, hint=self._hint)
        s_rear, _, _, _ = r.project(rear, hint=self._hint, back=15, ahead=15)
        ld = float(np.clip(2.5 + 0.6 * v, 4.0, 12.0))
        target = r.point_at(s_rear + ld)
        if s_rear + ld > r.length:                     # extend straight beyond the end
            target = r.points[-1] + r.tangent[-1] * (s_rear + ld - r.length)
        d = target - rear
        alpha = math.atan2(d[1], d[0]) - h
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        dist = max(float(np.hypot(*d)), 1e-3)
        delta = math.atan2(2.0 * WHEELBASE * math.sin(alpha), dist)
        steer = float(np.clip(delta / MAX_STEER_RAD, -1.0, 1.0))

        vt = self.target_speed(s, v, others, pos, F)
        err = vt - v
        self._i = float(np.clip(self._i + err * DT, -2.0, 2.0))
        ff = (0.3 + 0.0025 * v * v) / 4.0              # cancels sim.drive's drag model
        throttle = float(np.clip(ff + 0.35 * err + 0.05 * self._i, 0.0, 0.75))
        brake = bool(err < -0.6 or (vt < 0.3 and v > 0.05))
        if brake or vt < 0.05:
            throttle = 0.0
            self._i = min(self._i, 0.0)
        wps = self.plan_waypoints(s, v, vt)
        return ExpertAction(steer=steer, throttle=throttle, brake=brake, target_speed=vt,
                            waypoints=to_model_frame(wps, pos, h), s=s)

    def plan_waypoints(self, s: float, v: float, vt: float) -> np.ndarray:
        """World positions at +0.5 … +2.5 s along the route under the speed plan (accelerate
        at ≤ 2.5 m/s² towards the target, brake at ≤ 4 m/s², respect the curve limits)."""
        r = self.route
        out = []
        pos_s, speed = s, v
        for k in range(1, 26):
            cap = min(vt, float(np.interp(pos_s, r.s, self._v_allow)))
            acc = np.clip((cap - speed) / DT, -4.0, 2.5)
            speed = max(0.0, speed + acc * DT)
            pos_s += speed * DT
            if k % 5 == 0:
                out.append(pos_s)
        pts = []
        for q in out:
            if q <= r.length:
                pts.append(r.point_at(q))
            else:
                pts.append(r.points[-1] + r.tangent[-1] * (q - r.length))
        return np.array(pts)
