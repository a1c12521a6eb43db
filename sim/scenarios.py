"""Closed-loop scenarios on highway-env: environment, route and navigator script.

Every scenario is a highway-env environment configured for continuous control at 10 Hz, plus

* a **route**: a dense polyline (1 m spacing, world coordinates) along the lanes the ego must
  follow, built from the road network (``road.network.shortest_path`` for the intersection and
  the roundabout, the ego's lane chain for the racetrack, straight lanes with a cosine lane change
  for the highway) and lightly smoothed where highway-env's lanes do not join exactly;
* a **navigator script**: the instructions a navigator would give along that route, as
  :class:`NavEvent` (route position → instruction kind, optionally with a "[x] meters"
  distance to the manoeuvre), phrased with ``wire.instructions.render`` and a paraphrase
  drawn from the route's seed;
* optional **notices** (``notice_*`` ids) at route positions, and the **misleading windows**:
  route intervals where a given instruction is impossible (a lane change where there is no
  same-direction lane on that side, a turn where no junction is ahead), from which the opt-in
  misleading mode draws LMDrive-style distractors.

World coordinates are highway-env's: metres, ``x`` right and ``y`` *down* on the screen, heading
measured from +x towards +y, so a positive heading change (and a positive steering angle) is a
turn to the right, as in CARLA.

Scenarios (``SCENARIOS``; group names expand with :func:`expand`):

=======================  ==================  ==============================================
name                     env                 route
=======================  ==================  ==============================================
intersection-left        intersection-v0     south approach → turn left  (destination o1)
intersection-straight    intersection-v0     south approach → straight   (destination o2)
intersection-right       intersection-v0     south approach → turn right (destination o3)
highway-follow           highway-v0          keep the lane for ~220 m in moderate traffic [x]
highway-lane-left        highway-v0          one lane change to the left on the navigator's cue
highway-lane-right       highway-v0          one lane change to the right
racetrack-follow         racetrack-v0        follow the ego's lane around the track (~220 m) [x]
roundabout-exit-1/2/3    roundabout-v0       enter from the south, leave at exit 1 (east),
                                             2 (north) or 3 (west), then 40 m of exit road
=======================  ==================  ==============================================

[x] extendable (``EXTENDABLE``): ``make_scenario(name, seed, route_m=M)`` with M above the
default length (``DEFAULT_ROUTE_M``, 220 m) builds an M-metre route instead of cutting the
default one.
highway-v0's road is a 10 km straight, so the lane simply goes on, and the traffic is scaled to
the route (the default's 12 vehicles span ~360 m ahead of the ego: a longer route gets more at
the same density). racetrack-v0's lane chain ``a → b → … → i → a`` is a closed loop (348 m on
lane 0, 382 m on lane 1), so a longer route laps the track; its IDM traffic laps with it. Every
other scenario (and a route_m at or below the default) only truncates.

roundabout-v0 fails at reset with a continuous action (its ``lane_change_reward`` evaluates
``action in [0, 2]`` on an ndarray); :func:`make_env` patches ``_rewards`` so a continuous action
counts as no lane change. highway-env only; no torch.
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

from wire import instructions as instruction_set  # noqa: E402  (torch-free)

__all__ = [
    "SCENARIOS", "GROUPS", "expand", "Route", "NavEvent", "MisleadWindow", "Scenario",
    "make_scenario", "make_env", "SIM_HZ", "POLICY_HZ", "DT", "EXTENDABLE", "DEFAULT_ROUTE_M",
    "HIGHWAY_LANE_M", "Sibling", "siblings",
]

HIGHWAY_LANE_M = 4.0  # highway-v0's lane width (StraightLane.DEFAULT_WIDTH): lane k at y = 4k
SIM_HZ = 20          # highway-env simulation frequency
POLICY_HZ = 10       # one tick = one model step (LMDrive runs its model at 10 Hz)
DT = 1.0 / POLICY_HZ

SCENARIOS = (
    "intersection-left", "intersection-straight", "intersection-right",
    "highway-follow", "highway-lane-left", "highway-lane-right",
    "racetrack-follow",
    "roundabout-exit-1", "roundabout-exit-2", "roundabout-exit-3",
)
GROUPS = {
    "intersection": tuple(s for s in SCENARIOS if s.startswith("intersection")),
    "highway": tuple(s for s in SCENARIOS if s.startswith("highway")),
    "racetrack": ("racetrack-follow",),
    "roundabout": tuple(s for s in SCENARIOS if s.startswith("roundabout")),
    "all": SCENARIOS,
}


def expand(names) -> list[str]:
    """Scenario and group names (a list or a comma-separated string) → scenario names, in
    order, without duplicates. Unknown names raise ValueError."""
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    out: list[str] = []
    for n in names:
        n = n.strip()
        if n in GROUPS:
            items = GROUPS[n]
        elif n in SCENARIOS:
            items = (n,)
        else:
            raise ValueError(f"scenario: unknown scenario or group {n!r} "
                             f"(known: {', '.join(SCENARIOS + tuple(GROUPS))})")
        out.extend(i for i in items if i not in out)
    return out


# --- routes ----------------------------------------------------------------------------------

def _resample(points: np.ndarray, ds: float) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    p = p[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    n = max(int(math.floor(s[-1] / ds)), 1)
    t = np.linspace(0.0, n * ds, n + 1)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def _smooth(points: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along the polyline (index space); the ends are padded by linear
    extrapolation so they stay in place."""
    if sigma <= 0 or len(points) < 5:
        return points
    r = int(math.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    head = points[0] + (points[0] - points[1]) * np.arange(r, 0, -1)[:, None]
    tail = points[-1] + (points[-1] - points[-2]) * np.arange(1, r + 1)[:, None]
    padded = np.concatenate([head, points, tail])
    return np.stack([np.convolve(padded[:, i], k, mode="valid") for i in range(2)], axis=1)


class Route:
    """A polyline route at ``ds`` (1 m) spacing with arc length, heading and curvature.

    ``project(p, hint)`` finds the nearest route position near ``hint`` (an index), so a route
    that passes the same place twice (a loop) is tracked along its own order.
    """

    def __init__(self, points, ds: float = 1.0, smooth: float = 1.5):
        p = _resample(np.asarray(points, dtype=np.float64), ds)
        p = _resample(_smooth(p, smooth / ds), ds)
        self.ds = ds
        self.points = p
        d = np.diff(p, axis=0)
        seg = np.linalg.norm(d, axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])
        tang = np.gradient(p, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
        self.tangent = tang
        self.heading = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
        kappa = np.gradient(self.heading, self.s) if len(p) > 2 else np.zeros(len(p))
        self.curvature = _smooth(np.stack([kappa, kappa], 1), 2.0)[:, 0] if len(p) > 5 else kappa

    def __len__(self) -> int:
        return len(self.points)

    def truncated(self, length: float) -> "Route":
        """The first ``length`` metres of this route (at least two points)."""
        n = max(2, min(len(self.points), int(math.floor(length / self.ds)) + 1))
        return Route(self.points[:n], ds=self.ds, smooth=0.0)

    def index_at(self, s: float) -> int:
        return int(np.clip(round(s / self.ds), 0, len(self.points) - 1))

    def point_at(self, s: float) -> np.ndarray:
        s = float(np.clip(s, 0.0, self.length))
        return np.array([np.interp(s, self.s, self.points[:, 0]),
                         np.interp(s, self.s, self.points[:, 1])])

    def points_at(self, s) -> np.ndarray:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, 0]),
                         np.interp(s, self.s, self.points[:, 1])], axis=-1)

    def heading_at(self, s: float) -> float:
        return float(np.interp(np.clip(s, 0.0, self.length), self.s, self.heading))

    def project(self, p, hint: int | None = None, back: int = 10, ahead: int = 40):
        """→ (s, signed lateral offset (right of the route positive), distance, index).
        With ``hint`` only indices in [hint-back, hint+ahead] are searched."""
        p = np.asarray(p, dtype=np.float64)
        if hint is None:
            lo, hi = 0, len(self.points)
        else:
            lo, hi = max(0, hint - back), min(len(self.points), hint + ahead + 1)
        pts = self.points[lo:hi]
        d2 = np.sum((pts - p) ** 2, axis=1)
        i = lo + int(np.argmin(d2))
        best = (self.s[i], self.points[i], self.tangent[i])
        best_d = float(np.sqrt(d2[i - lo]))
        for j in (i - 1, i):                       # refine on the two adjacent segments
            if j < 0 or j + 1 >= len(self.points):
                continue
            a, b = self.points[j], self.points[j + 1]
            ab = b - a
            L2 = float(ab @ ab)
            if L2 < 1e-12:
                continue
            t = float(np.clip((p - a) @ ab / L2, 0.0, 1.0))
            q = a + t * ab
            dq = float(np.linalg.norm(p - q))
            if dq < best_d - 1e-12:
                best_d = dq
                best = (self.s[j] + t * (self.s[j + 1] - self.s[j]), q, ab / math.sqrt(L2))
        s, q, tg = best
        right = np.array([-tg[1], tg[0]])
        lateral = float((p - q) @ right)
        return float(s), lateral, best_d, i


def lane_points(lane, s0: float = 0.0, s1: float | None = None, step: float = 1.0) -> np.ndarray:
    s1 = lane.length if s1 is None else min(s1, lane.length)
    n = max(int(math.ceil((s1 - s0) / step)), 1)
    return np.array([lane.position(s, 0.0) for s in np.linspace(s0, s1, n + 1)])


def _chain(pieces: list[np.ndarray]) -> np.ndarray:
    """Concatenate lane polylines; each next piece starts at its point closest to the current
    end (highway-env's roundabout lanes overlap or leave gaps at their joints)."""
    out = [pieces[0]]
    for piece in pieces[1:]:
        end = out[-1][-1]
        half = max(len(piece) // 2, 1)
        k = int(np.argmin(np.sum((piece[:half] - end) ** 2, axis=1)))
        out.append(piece[k:])
    return np.concatenate(out)


# --- navigator script ------------------------------------------------------------------------

@dataclass
class NavEvent:
    """The navigator says ``kind`` when the ego's route position reaches ``s``; with
    ``distance=True`` the "[x] meters" variant is used, x = ``target_s`` − current position."""
    s: float
    kind: str
    distance: bool = False
    target_s: float | None = None
    paraphrase: int = 0

    def instruction_id(self) -> int:
        return instruction_set.id_for(self.kind, distance=self.distance)

    def text(self, s_now: float) -> str:
        iid = self.instruction_id()
        if instruction_set.get(iid).args:
            x = max(1.0, (self.target_s if self.target_s is not None else s_now) - s_now)
            return instruction_set.render(iid, self.paraphrase, x=x)
        return instruction_set.render(iid, self.paraphrase)


@dataclass
class MisleadWindow:
    """Route interval [s0, s1) in which every id of ``ids`` is impossible (misleading)."""
    s0: float
    s1: float
    ids: tuple[int, ...]


@dataclass
class Scenario:
    """One built route: the live environment plus its script (see the module docstring)."""
    name: str
    group: str
    seed: int
    env: Any                                   # highway-env AbstractEnv (unwrapped)
    route: Route
    events: list[NavEvent]
    notices: list[tuple[float, int]] = field(default_factory=list)
    misleading: list[MisleadWindow] = field(default_factory=list)
    cruise_speed: float = 8.0
    info: dict = field(default_factory=dict)   # scenario-specific facts (junction s, lanes, …;
    #                                            "zones": [(s_in, s_out)] where the ego yields)

    @property
    def ego(self):
        return self.env.vehicle


# --- environments ----------------------------------------------------------------------------

def _base_config() -> dict:
    return {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True,
                   "acceleration_range": [-8.0, 8.0],
                   "steering_range": [-math.pi / 4, math.pi / 4],
                   "speed_range": [0.0, 40.0]},
        "observation": {"type": "Kinematics", "vehicles_count": 5},
        "simulation_frequency": SIM_HZ,
        "policy_frequency": POLICY_HZ,
        "offscreen_rendering": True,
        "duration": 100000,
        "offroad_terminal": False,
        "terminate_off_road": False,
    }


def _roundabout_rewards(self, action):
    # highway-env's version evaluates `action in [0, 2]`, which fails for an ndarray action
    return {"collision_reward": float(self.vehicle.crashed), "high_speed_reward": 0.0,
            "lane_change_reward": 0.0, "on_road_reward": float(self.vehicle.on_road)}


_PRISTINE: dict | None = None


def reset_behaviour_constants() -> None:
    """Restore the class-level constants of highway-env's behaviour models.

    ``IntersectionEnv._make_vehicles`` sets ``DISTANCE_WANTED``, ``COMFORT_ACC_MAX`` and
    ``COMFORT_ACC_MIN`` on the IDMVehicle CLASS, so every later highway / racetrack /
    roundabout route in the same process drives slightly different traffic: a route's bytes
    would depend on what ran before it in that process (the order of scenarios, which worker
    got which route). :func:`make_env` calls this before building every environment. The pristine values come from a private, fresh execution of the module's
    source, so they are right even if an intersection ran before this module was imported."""
    global _PRISTINE
    import importlib
    import importlib.util
    name = "highway_env.vehicle.behavior"
    real = importlib.import_module(name)
    if _PRISTINE is None:
        spec = importlib.util.find_spec(name)
        fresh = importlib.util.module_from_spec(spec)      # not registered in sys.modules
        spec.loader.exec_module(fresh)
        _PRISTINE = {}
        for cname, fcls in vars(fresh).items():
            rcls = getattr(real, cname, None)
            if isinstance(fcls, type) and isinstance(rcls, type) \
                    and fcls.__module__ == fresh.__name__:
                _PRISTINE[cname] = {k: v for k, v in vars(fcls).items()
                                    if k.isupper() and isinstance(v, (int, float, tuple, str))}
    for cname, attrs in _PRISTINE.items():
        cls = getattr(real, cname)
        for k, v in attrs.items():
            if vars(cls).get(k, object()) != v:
                setattr(cls, k, v)


class _UnreadObservation:
    """Stands in for an environment's observation: nothing here reads highway-env's
    observations (the sensors come from sim.sensors), and building the Kinematics one
    (a pandas frame per tick) cost ~12 ms of every ~36 ms collection tick."""

    def __init__(self, space):
        self._zeros = np.zeros(space.shape, dtype=space.dtype)

    def __call__(self):
        return self._zeros


def make_env(env_id: str, config: dict):
    """Create an unwrapped highway-env environment (offscreen, no render mode) with
    ``config`` merged over the common 10 Hz continuous-control settings."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    reset_behaviour_constants()
    cfg = _base_config()
    for k, v in config.items():
        if isinstance(v, dict) and isinstance(cfg.get(k), dict):
            cfg[k] = {**cfg[k], **v}
        else:
            cfg[k] = v
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if env_id.startswith("roundabout"):
            # the constructor already resets, so the patch must be in place before it runs
            from highway_env.envs.roundabout_env import RoundaboutEnv
            cls = type("PatchedRoundaboutEnv", (RoundaboutEnv,),
                       {"_rewards": _roundabout_rewards})
            return cls(config=cfg)
        return gym.make(env_id, config=cfg).unwrapped


def _reset(env, seed: int):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=seed)
    env.observation_type.observe = _UnreadObservation(env.observation_space)


def _place_ego(env, lane_index, longitudinal: float, speed: float) -> None:
    lane = env.road.network.get_lane(lane_index)
    v = env.vehicle
    v.position = np.array(lane.position(longitudinal, 0.0), dtype=np.float64)
    v.heading = float(lane.heading_at(longitudinal))
    v.speed = float(speed)
    v.lane_index = lane_index
    v.lane = lane


def _clear_near(env, radius: float) -> None:
    ego = env.vehicle
    env.road.vehicles = [v for v in env.road.vehicles if v is ego
                         or np.linalg.norm(v.position - ego.position) >= radius]


# --- misleading pools ------------------------------------------------------------------------

_LANE_LEFT = (34, 36)
_LANE_RIGHT = (35, 37)
_TURNS = (0, 1, 2, 3)
_JUNCTION_TURNS = (4, 5, 7, 8)


def _lane_ids(left_free: bool, right_free: bool) -> tuple[int, ...]:
    """Lane changes that are impossible: towards a side without a same-direction lane."""
    return (() if left_free else _LANE_LEFT) + (() if right_free else _LANE_RIGHT)


def _after_exit(rng, route, s_exit: float, approach_end: float):
    """The navigator's "follow the road" once past a junction's exit, and the misleading
    windows of a junction route: on the approach (impossible lane changes) and after the exit
    (lane changes and turns). → (event, [MisleadWindow, MisleadWindow])."""
    follow = _ev(rng, s_exit + 3.0, _pick_kind(rng, "follow_road", "keep_straight"),
                 route.length)
    mislead = [MisleadWindow(0.0, max(approach_end, 1.0), _lane_ids(False, False)),
               MisleadWindow(s_exit + 3.0, route.length,
                             _lane_ids(False, False) + _TURNS + _JUNCTION_TURNS)]
    return follow, mislead


def _pick_kind(rng, *kinds: str) -> str:
    return kinds[int(rng.integers(len(kinds)))]


def _ev(rng, s: float, kind: str, target_s: float | None = None,
        p_distance: float = 0.5) -> NavEvent:
    has_x = len(instruction_set.ids_for(kind)) > 1 and target_s is not None
    dist = bool(has_x and rng.uniform() < p_distance)
    return NavEvent(s=s, kind=kind, distance=dist, target_s=target_s if dist else None,
                    paraphrase=int(rng.integers(instruction_set.NUM_PARAPHRASES)))


# --- builders --------------------------------------------------------------------------------

_INTERSECTION_DEST = {"left": "o1", "straight": "o2", "right": "o3"}
_INTERSECTION_EXIT_M = 40.0       # the exit road a route ends with


def _intersection_route(net, s0: float, direction: str) -> tuple[Route, float, float]:
    """The route from ``s0`` on the south approach through the junction ``direction`` and
    40 m along its exit road → (route, s of the junction entry, s of the exit)."""
    start_lane = net.get_lane(("o0", "ir0", 0))
    path = net.shortest_path("ir0", _INTERSECTION_DEST[direction])    # ['ir0', 'il<k>', 'o<k>']
    turn = net.get_lane((path[0], path[1], 0))
    exit_lane = net.get_lane((path[1], path[2], 0))
    pieces = [lane_points(start_lane, s0), lane_points(turn),
              lane_points(exit_lane, 0, _INTERSECTION_EXIT_M)]
    s_junction = start_lane.length - s0
    return Route(_chain(pieces)), s_junction, s_junction + turn.length


def _intersection_target(kind: str, s_junction: float, s_exit: float) -> float:
    """Where an intersection instruction's "[x] meters" counts to: the junction, or for
    "keep straight" the end of the route."""
    return s_exit + _INTERSECTION_EXIT_M if kind == "keep_straight" else s_junction


def _build_intersection(direction: str, seed: int, rng) -> Scenario:
    dest = _INTERSECTION_DEST[direction]
    # spawn_probability is drawn every tick (10 Hz): 0.03 is 0.3 vehicles per s (the default
    # env draws 0.6 once per second)
    env = make_env("intersection-v0", {"destination": dest, "initial_vehicle_count": 8,
                                       "spawn_probability": 0.03})
    _reset(env, seed)
    ego = env.vehicle
    net = env.road.network
    ego.speed = 0.0
    s0 = float(net.get_lane(("o0", "ir0", 0)).local_coordinates(ego.position)[0])
    route, s_junction, s_exit = _intersection_route(net, s0, direction)
    events = []
    if direction == "straight":
        kind = _pick_kind(rng, "intersection_straight", "keep_straight")
    else:
        kind = _pick_kind(rng, f"intersection_{direction}", f"turn_{direction}")
    events.append(_ev(rng, 0.0, kind, _intersection_target(kind, s_junction, s_exit)))
    follow, mislead = _after_exit(rng, route, s_exit, approach_end=s_junction - 8.0)
    events.append(follow)
    notices = [(float(rng.uniform(0.2, 0.5) * route.length), int(rng.choice([53, 52])))]
    return Scenario(name=f"intersection-{direction}", group="intersection", seed=seed, env=env,
                    route=route, events=events, notices=notices, misleading=mislead,
                    cruise_speed=7.0, info={"s_junction": s_junction, "s_exit": s_exit,
                                            "destination": dest, "s_start": s0,
                                            "zones": [(s_junction, s_exit)]})


DEFAULT_ROUTE_M = 220.0          # the nominal route length of the extendable scenarios
_HIGHWAY_VEHICLES = 12             # … their traffic spans ~360 m (about 30 m per vehicle)


def _build_highway(kind: str, seed: int, rng, length: float | None = None) -> Scenario:
    """``length`` (highway-follow only) replaces the default 220 m route."""
    lanes = 4
    if kind == "follow":
        lane = int(rng.integers(lanes))
    elif kind == "lane-left":
        lane = int(rng.integers(1, lanes))
    else:
        lane = int(rng.integers(0, lanes - 1))
    extended = length is not None and length > DEFAULT_ROUTE_M
    n_vehicles = (int(math.ceil(_HIGHWAY_VEHICLES * length / 360.0)) if extended
                  else _HIGHWAY_VEHICLES)
    env = make_env("highway-v0", {"lanes_count": lanes, "vehicles_count": n_vehicles,
                                  "vehicles_density": 0.7, "initial_lane_id": lane,
                                  "ego_spacing": 1.5})
    _reset(env, seed)
    cruise = 12.0
    ego = env.vehicle
    ego.speed = 10.0
    for v in env.road.vehicles:                       # slower, calmer traffic than the default
        if v is not ego:
            v.target_speed = float(rng.uniform(8.5, 13.5))
            v.speed = v.target_speed
    # nobody right next to the ego at the start
    env.road.vehicles = [v for v in env.road.vehicles if v is ego
                         or abs(v.position[0] - ego.position[0]) > 12.0]
    x0 = float(ego.position[0])
    width = HIGHWAY_LANE_M
    y0 = lane * width
    length = float(length) if extended else DEFAULT_ROUTE_M
    xs = np.arange(0.0, math.floor(length) + 1.0, 1.0)
    ys = np.full_like(xs, y0)
    events: list[NavEvent] = []
    mislead: list[MisleadWindow] = []
    follow_kinds = ("follow_highway", "follow_road", "keep_straight")
    info: dict = {"lanes": lanes, "lane": lane}
    if kind == "follow":
        events.append(_ev(rng, 0.0, _pick_kind(rng, *follow_kinds), length))
        mislead.append(MisleadWindow(0.0, length, _lane_ids(lane > 0, lane < lanes - 1)
                                     + _TURNS + _JUNCTION_TURNS))
    else:
        step = -1 if kind == "lane-left" else 1
        s_lc = float(rng.uniform(70.0, 110.0))        # lane change starts here …
        lc_len = 40.0                                  # … and takes this long
        t = np.clip((xs - s_lc) / lc_len, 0.0, 1.0)
        ys = y0 + step * width * (0.5 - 0.5 * np.cos(np.pi * t))
        s_announce = s_lc - float(rng.uniform(25.0, 45.0))
        direction = "left" if step < 0 else "right"
        events.append(_ev(rng, 0.0, _pick_kind(rng, *follow_kinds), s_announce))
        events.append(_ev(rng, s_announce, f"lane_change_{direction}", s_lc))
        events.append(_ev(rng, s_lc + lc_len + 5.0, _pick_kind(rng, *follow_kinds), length))
        new = lane + step
        mislead.append(MisleadWindow(0.0, s_announce, _lane_ids(lane > 0, lane < lanes - 1)
                                     + _TURNS + _JUNCTION_TURNS))
        mislead.append(MisleadWindow(s_lc + lc_len + 5.0, length,
                                     _lane_ids(new > 0, new < lanes - 1) + _TURNS
                                     + _JUNCTION_TURNS))
        info.update(s_lane_change=s_lc, lane_change_length=lc_len, target_lane=new)
    route = Route(np.stack([x0 + xs, ys], axis=1), smooth=0.0)
    notices = [(float(rng.uniform(0.2, 0.6) * length), int(rng.choice([52, 54, 55])))]
    return Scenario(name=f"highway-{kind}", group="highway", seed=seed, env=env, route=route,
                    events=events, notices=notices, misleading=mislead, cruise_speed=cruise,
                    info=info)


_RACETRACK_CYCLE = ("a", "b", "c", "d", "e", "f", "g", "h", "i")


def _build_racetrack(seed: int, rng, length: float | None = None) -> Scenario:
    """``length`` replaces the default 220 m route (the lane chain loops: laps of the track)."""
    env = make_env("racetrack-v0", {"other_vehicles": 2})
    _reset(env, seed)
    ego = env.vehicle
    ego.speed = 0.0
    net = env.road.network
    li = ego.lane_index
    lane = net.get_lane(li)
    s0 = float(lane.local_coordinates(ego.position)[0])
    length = float(length) if length is not None and length > DEFAULT_ROUTE_M \
        else DEFAULT_ROUTE_M
    pieces = [lane_points(lane, s0)]
    total = lane.length - s0
    k = _RACETRACK_CYCLE.index(li[0])
    while total < length + 5.0:
        k = (k + 1) % len(_RACETRACK_CYCLE)
        a, b = _RACETRACK_CYCLE[k], _RACETRACK_CYCLE[(k + 1) % len(_RACETRACK_CYCLE)]
        ln = net.get_lane((a, b, li[2]))
        pieces.append(lane_points(ln))
        total += ln.length
    pts = _resample(_chain(pieces), 1.0)[: int(length) + 1]
    route = Route(pts, smooth=1.0)
    _clear_near(env, 15.0)
    events = [_ev(rng, 0.0, "follow_road", route.length * 0.5)]
    events.append(_ev(rng, route.length * 0.5, "follow_road", route.length))
    # two same-direction lanes: lane 0 is the left one (towards −y at the start, +x heading)
    mislead = [MisleadWindow(0.0, route.length, _lane_ids(li[2] == 1, li[2] == 0)
                             + _JUNCTION_TURNS)]
    notices = [(float(rng.uniform(0.2, 0.6) * route.length), int(rng.choice([54, 52])))]
    return Scenario(name="racetrack-follow", group="racetrack", seed=seed, env=env, route=route,
                    events=events, notices=notices, misleading=mislead, cruise_speed=8.0,
                    info={"lane": li[2]})


_ROUNDABOUT_EXITS = {1: "exs", 2: "nxs", 3: "wxs"}
_ROUNDABOUT_ROADS = {"exs": "exr", "nxs": "nxr", "wxs": "wxr"}
_ROUNDABOUT_APPROACH = ("ser", "ses", 0)
_ROUNDABOUT_START_M = 100.0       # where the ego is placed on the approach lane


def _roundabout_route(net, exit_no: int) -> tuple[Route, float, float, float]:
    """The route from the ego's start on the south approach round the outer ring to exit
    ``exit_no`` and 40 m along its road → (route, s of the ring's start, s of the exit's end,
    the exit's sine lane length)."""
    approach = _ROUNDABOUT_APPROACH
    dest = _ROUNDABOUT_EXITS[exit_no]
    path = net.shortest_path("ser", dest)            # ser, ses, se, ex, …, <x>xs
    pieces = [lane_points(net.get_lane(approach), _ROUNDABOUT_START_M)]
    ring_start = None
    s_acc = net.get_lane(approach).length - _ROUNDABOUT_START_M
    for a, b in zip(path[:-1], path[1:]):
        if (a, b) == approach[:2]:
            continue
        lanes = net.graph[a][b]
        idx = 1 if len(lanes) > 1 else 0              # the outer ring lane
        ln = lanes[idx]
        if ring_start is None and len(lanes) > 1:
            ring_start = s_acc
        pieces.append(lane_points(ln))
        s_acc += ln.length
    exit_sine = net.get_lane((path[-2], path[-1], 0))
    road = net.get_lane((dest, _ROUNDABOUT_ROADS[dest], 0))
    pieces.append(lane_points(road, 0.0, 40.0))
    route = Route(_chain(pieces), smooth=2.0)
    # the chained pieces lose a few metres at the joints: rescale the landmarks
    scale = route.length / (s_acc + 40.0)
    return route, (ring_start or 0.0) * scale, s_acc * scale, exit_sine.length


def _build_roundabout(exit_no: int, seed: int, rng) -> Scenario:
    env = make_env("roundabout-v0", {})
    _reset(env, seed)
    net = env.road.network
    _place_ego(env, _ROUNDABOUT_APPROACH, _ROUNDABOUT_START_M, 0.0)   # 27.5 m before the entry
    _clear_near(env, 15.0)
    for v in env.road.vehicles:                      # 16 m/s on a 24 m ring is 10 m/s² sideways
        if v is not env.vehicle:
            v.target_speed = float(rng.uniform(7.0, 9.5))
            v.speed = min(float(v.speed), v.target_speed)
    route, ring_start, s_exit, exit_lane_m = _roundabout_route(net, exit_no)
    events = [_ev(rng, 0.0, f"roundabout_exit_{exit_no}")]
    follow, mislead = _after_exit(rng, route, s_exit, approach_end=ring_start - 10.0)
    events.append(follow)
    notices = [(float(rng.uniform(0.2, 0.5) * route.length), int(rng.choice([52, 54])))]
    return Scenario(name=f"roundabout-exit-{exit_no}", group="roundabout", seed=seed, env=env,
                    route=route, events=events, notices=notices, misleading=mislead,
                    cruise_speed=6.5, info={"s_ring": ring_start, "s_exit": s_exit,
                                            "exit": exit_no, "exit_lane": exit_lane_m,
                                            "zones": [(ring_start - 3.0, ring_start + 12.0)]})



# --- siblings: the other routes of a junction, in the same environment -------------------------

@dataclass
class Sibling:
    """Another route the ego could take from ``sc``'s start in ``sc``'s own environment (a
    junction's other turn, a roundabout's other exits), for counterfactual labels: the same
    state, told otherwise. ``route`` equals ``sc.route`` up to ``s_branch`` (metres) and then
    parts from it; ``event`` is the navigator's first instruction for it, phrased as
    ``sc``'s (the same paraphrase, "[x] meters" where ``sc``'s has it). A route cut by
    ``route_m`` has its siblings cut at the same length."""
    name: str
    route: Route
    zones: list
    event: NavEvent
    s_branch: float


BRANCH_TOL_M = 0.05               # two routes have parted once their points are this far apart


def _branch(a: Route, b: Route) -> float:
    n = min(len(a.points), len(b.points))
    d = np.linalg.norm(a.points[:n] - b.points[:n], axis=1)
    apart = np.flatnonzero(d > BRANCH_TOL_M)
    return float(a.s[apart[0] - 1]) if len(apart) else float(a.s[n - 1])


def siblings(sc: Scenario) -> list[Sibling]:
    """The sibling routes of a junction scenario (intersection-*, roundabout-exit-*), built on
    ``sc.env``'s road network; [] for the highway and the racetrack."""
    if sc.group not in ("intersection", "roundabout"):
        return []
    net = sc.env.road.network
    first = sc.events[0]
    out = []
    for name in GROUPS[sc.group]:
        if name == sc.name:
            continue
        if sc.group == "intersection":
            d = name.rsplit("-", 1)[1]
            route, s_junction, s_exit = _intersection_route(net, sc.info["s_start"], d)
            if first.kind.startswith("intersection_"):
                kind = f"intersection_{d}"
            else:                                     # "turn left" / "keep straight" phrasing
                kind = "keep_straight" if d == "straight" else f"turn_{d}"
            target = _intersection_target(kind, s_junction, s_exit)
            zones = [(s_junction, s_exit)]
        else:
            k = int(name.rsplit("-", 1)[1])
            route, ring_start, _, _ = _roundabout_route(net, k)
            kind, target = f"roundabout_exit_{k}", None
            zones = [(ring_start - 3.0, ring_start + 12.0)]
        cut = sc.info.get("cut_m")
        if cut is not None and cut < route.length:
            route = route.truncated(cut)
        dist = first.distance and len(instruction_set.ids_for(kind)) > 1
        ev = NavEvent(s=first.s, kind=kind, distance=dist, target_s=target if dist else None,
                      paraphrase=first.paraphrase)
        out.append(Sibling(name, route, zones, ev, _branch(sc.route, route)))
    return out



_BUILDERS: dict[str, Callable[[int, Any], Scenario]] = {
    "intersection-left": lambda seed, rng: _build_intersection("left", seed, rng),
    "intersection-straight": lambda seed, rng: _build_intersection("straight", seed, rng),
    "intersection-right": lambda seed, rng: _build_intersection("right", seed, rng),
    "highway-follow": lambda seed, rng: _build_highway("follow", seed, rng),
    "highway-lane-left": lambda seed, rng: _build_highway("lane-left", seed, rng),
    "highway-lane-right": lambda seed, rng: _build_highway("lane-right", seed, rng),
    "racetrack-follow": _build_racetrack,
    "roundabout-exit-1": lambda seed, rng: _build_roundabout(1, seed, rng),
    "roundabout-exit-2": lambda seed, rng: _build_roundabout(2, seed, rng),
    "roundabout-exit-3": lambda seed, rng: _build_roundabout(3, seed, rng),
}


# builders that can make a route longer than DEFAULT_ROUTE_M: (seed, rng, length) → Scenario
_EXTENDERS: dict[str, Callable[[int, Any, float], Scenario]] = {
    "highway-follow": lambda seed, rng, m: _build_highway("follow", seed, rng, length=m),
    "racetrack-follow": lambda seed, rng, m: _build_racetrack(seed, rng, length=m),
}
EXTENDABLE = tuple(_EXTENDERS)


def make_scenario(name: str, seed: int = 0, route_m: float | None = None) -> Scenario:
    """Build scenario ``name`` with ``seed`` (the environment's reset seed, the traffic, the
    paraphrases and every random choice of the script): deterministic. ``route_m`` cuts the
    route to its first metres (quick smoke runs; events beyond the cut never fire); for an
    ``EXTENDABLE`` scenario a ``route_m`` above ``DEFAULT_ROUTE_M`` builds a route that long
    instead (the racetrack's smoothing leaves it a few metres shorter), with its script and
    traffic scaled to it — a different route from the default one of the same seed."""
    if name not in _BUILDERS:
        raise ValueError(f"scenario: unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    rng = np.random.default_rng([int(seed), SCENARIOS.index(name)])
    if route_m is not None and route_m > DEFAULT_ROUTE_M and name in _EXTENDERS:
        sc = _EXTENDERS[name](int(seed), rng, float(route_m))
        sc.info["route_m"] = float(route_m)
    else:
        sc = _BUILDERS[name](int(seed), rng)
    if route_m is not None and route_m < sc.route.length:
        sc.route = sc.route.truncated(float(route_m))
        sc.info["cut_m"] = float(route_m)
    return sc
