"""LMDrive / CARLA-leaderboard route scoring for the closed-loop simulator.

Per route (LMDrive's LangAuto rules, ``reference/lmdrive.md``):

* **RC** (route completion) = % of the route length progressed along the route (the furthest
  route position reached while within 6 m of the route); 100 when the end is reached (within
  ``completion_tol`` m).
* **IS** (infraction score) = product of penalties: vehicle collision **0.60**, static object /
  obstacle collision **0.65** (pedestrian 0.50, red light 0.70 and stop sign 0.80 are defined
  for completeness; highway-env has neither pedestrians nor signals), and the off-lane factor
  ``1 − %off/100`` where %off = 100 × metres driven off the lanes / route length (off a lane =
  on no lane, or only on lanes running against the ego's heading; applied once, at the end).
* **DS** = RC × IS (0–100).

A route ends on completion, on **timeout** (0.8 s per route metre + 5 s of simulated time), when
**blocked** (speed < 0.1 m/s for ``blocked_for(length)`` = 180 s per km, clipped to [30, 180] s:
LMDrive's 180 s scaled to these short routes, at least 30 s so that waiting for a gap at a busy
junction is not "blocked"), or on **deviating** more than 30 m from the
route. A collision does not end the route (CARLA carries on); the simulator counts each contact
with an object once.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from sim.scenarios import DT, Route

__all__ = ["PENALTIES", "Infraction", "RouteResult", "RouteScorer", "timeout_for",
           "blocked_for", "off_lane_factor", "summarise"]

PENALTIES = {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65,
             "red_light": 0.70, "stop_sign": 0.80}
DEVIATION_M = 30.0


def timeout_for(length_m: float) -> float:
    """Simulated seconds allowed for a route of ``length_m`` metres (LMDrive: 0.8 s/m + 5 s)."""
    return 0.8 * float(length_m) + 5.0


def blocked_for(length_m: float) -> float:
    """Seconds below 0.1 m/s that end the route: LMDrive's 180 s, scaled as 180 s per km of
    route and clipped to [30, 180] s."""
    return float(np.clip(0.18 * float(length_m), 30.0, 180.0))


def off_lane_factor(off_pct: float) -> float:
    return float(np.clip(1.0 - off_pct / 100.0, 0.0, 1.0))


@dataclass
class Infraction:
    kind: str                      # a PENALTIES key or "off_lane"
    step: int
    t: float
    position: tuple[float, float]
    penalty: float                 # the factor it multiplies IS by
    detail: str = ""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["position"] = [round(float(v), 3) for v in self.position]
        return d


@dataclass
class RouteResult:
    scenario: str
    seed: int
    rc: float
    is_: float
    ds: float
    infractions: list[Infraction]
    length_m: float
    steps: int
    reason: str                    # completed | timeout | blocked | route_deviation | max_steps
    duration_s: float = 0.0
    off_lane_pct: float = 0.0
    mean_speed: float = 0.0
    extra: dict = field(default_factory=dict)

    @property
    def collisions(self) -> int:
        return sum(1 for i in self.infractions if i.kind.startswith("collision"))

    def to_dict(self) -> dict:
        return {"scenario": self.scenario, "seed": self.seed, "rc": round(self.rc, 3),
                "is": round(self.is_, 4), "ds": round(self.ds, 3),
                "length_m": round(self.length_m, 2), "steps": self.steps, "reason": self.reason,
                "duration_s": round(self.duration_s, 2),
                "off_lane_pct": round(self.off_lane_pct, 3),
                "mean_speed": round(self.mean_speed, 3), "collisions": self.collisions,
                "infractions": [i.to_dict() for i in self.infractions], **self.extra}


class RouteScorer:
    """Feed it one tick at a time (:meth:`update`); ``done`` / ``reason`` say when and why the
    route ended; :meth:`result` gives the :class:`RouteResult`."""

    def __init__(self, route: Route, *, dt: float = DT, timeout_s: float | None = None,
                 blocked_s: float | None = None, deviation_m: float = DEVIATION_M,
                 completion_tol: float = 2.0, track_m: float = 6.0):
        self.route = route
        self.length = route.length
        self.dt = float(dt)
        self.timeout_s = timeout_for(self.length) if timeout_s is None else float(timeout_s)
        self.blocked_s = blocked_for(self.length) if blocked_s is None else float(blocked_s)
        self.deviation_m = float(deviation_m)
        self.completion_tol = float(completion_tol)
        self.track_m = float(track_m)
        self.progress = 0.0
        self.steps = 0
        self.t = 0.0
        self.infractions: list[Infraction] = []
        self.off_lane_m = 0.0
        self.driven_m = 0.0
        self.stopped_s = 0.0
        self.done = False
        self.reason = ""
        self._hint = 0
        self._last = None
        self._speed_sum = 0.0

    def add_infraction(self, kind: str, position, detail: str = "") -> Infraction:
        if kind not in PENALTIES:
            raise ValueError(f"kind: unknown infraction {kind!r}")
        inf = Infraction(kind, self.steps, round(self.t, 3), tuple(map(float, position)),
                         PENALTIES[kind], detail)
        self.infractions.append(inf)
        return inf

    def update(self, position, speed: float, on_lane: bool = True,
               collisions: list[tuple[str, str]] = ()) -> str | None:
        """One tick after the simulator stepped: the ego's position and speed, whether it is on
        a lane, and the new collisions ``[(kind, detail)]``. → the end reason or None."""
        if self.done:
            return self.reason
        p = np.array(position, dtype=np.float64)        # a copy: simulators move it in place
        self.steps += 1
        self.t = self.steps * self.dt
        self._speed_sum += float(speed)
        if self._last is not None:
            step = float(np.linalg.norm(p - self._last))
            self.driven_m += step
            if not on_lane:
                self.off_lane_m += step
        self._last = p
        for kind, detail in collisions:
            self.add_infraction(kind, p, detail)
        s, _, dist, idx = self.route.project(p, hint=self._hint)
        if dist > self.track_m:                           # lost the window? search everywhere
            s2, _, d2, i2 = self.route.project(p)
            if d2 < dist:
                s, dist, idx = s2, d2, i2
        if dist <= self.track_m:
            self._hint = idx
            self.progress = max(self.progress, s)
        self.stopped_s = self.stopped_s + self.dt if speed < 0.1 else 0.0
        if self.progress >= self.length - self.completion_tol:
            self._end("completed")
        elif dist > self.deviation_m:
            self._end("route_deviation")
        elif self.t >= self.timeout_s:
            self._end("timeout")
        elif self.stopped_s >= self.blocked_s:
            self._end("blocked")
        return self.reason or None

    def stop(self, reason: str = "max_steps") -> None:
        """End the route from outside (e.g. a step budget)."""
        if not self.done:
            self._end(reason)

    def _end(self, reason: str) -> None:
        self.done = True
        self.reason = reason

    @property
    def off_lane_pct(self) -> float:
        return float(min(100.0, 100.0 * self.off_lane_m / max(self.length, 1e-6)))

    @property
    def rc(self) -> float:
        if self.reason == "completed":
            return 100.0
        return float(np.clip(100.0 * self.progress / max(self.length, 1e-6), 0.0, 100.0))

    @property
    def is_(self) -> float:
        v = math.prod(i.penalty for i in self.infractions) if self.infractions else 1.0
        return float(v * off_lane_factor(self.off_lane_pct))

    def result(self, scenario: str, seed: int, extra: dict | None = None) -> RouteResult:
        infs = list(self.infractions)
        if self.off_lane_pct > 0:
            infs.append(Infraction("off_lane", self.steps, round(self.t, 3),
                                   tuple(map(float, self._last if self._last is not None
                                             else (0.0, 0.0))),
                                   off_lane_factor(self.off_lane_pct),
                                   f"{self.off_lane_pct:.2f}% of the route off the lanes"))
        rc, is_ = self.rc, self.is_
        return RouteResult(scenario=scenario, seed=int(seed), rc=rc, is_=is_, ds=rc * is_,
                           infractions=infs, length_m=self.length, steps=self.steps,
                           reason=self.reason or "running", duration_s=self.t,
                           off_lane_pct=self.off_lane_pct,
                           mean_speed=self._speed_sum / max(self.steps, 1),
                           extra=dict(extra or {}))


def summarise(results: list[RouteResult]) -> dict:
    """Mean RC / IS / DS (and counts) over routes, as LMDrive averages them."""
    if not results:
        return {"routes": 0, "rc": 0.0, "is": 0.0, "ds": 0.0, "completed": 0, "collisions": 0}
    return {"routes": len(results),
            "rc": float(np.mean([r.rc for r in results])),
            "is": float(np.mean([r.is_ for r in results])),
            "ds": float(np.mean([r.ds for r in results])),
            "completed": sum(r.reason == "completed" for r in results),
            "collisions": sum(r.collisions for r in results),
            "off_lane_pct": float(np.mean([r.off_lane_pct for r in results]))}
