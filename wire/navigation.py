"""Route → LMDrive-style navigation instruction, in pure Python (no numpy: wire is the layer
every side stands on — the server's egodriver front end and the client-side CARLA agent).

Input: the route ahead as waypoints in the ego's frame, ``(x forward, y left)`` in metres
(AlpaSim's rig frame; a CARLA agent converts its GPS / world route into it first). Output: one
instruction of ``wire.instructions`` (the instruction language the simulator and the model's
training data use), phrased with ``wire.instructions.render``.

How a route is read (:func:`classify`):

* The route starts at its point nearest the ego; headings are taken along it, relative to its
  own initial direction (so an ego a little off or askew of the route still reads it right).
* A **junction turn** is a heading change of at least ``turn_deg`` (45°) within
  ``turn_window_m`` (30 m) of route: ``intersection_left`` / ``intersection_right`` "in [x]
  meters", x the distance along the route to where the turn starts (where the heading has left
  the approach direction by 10°), rounded to 5 m; within ``near_m`` (10 m) the distance is
  dropped ("Turn left at the next intersection"). Left = counter-clockwise (y is left).
* Otherwise, a route that never strays more than ``straight_deg`` (10°) from its initial
  direction over ``lookahead_m`` (100 m) is ``keep_straight`` "for [x] meters", and a route that
  bends gently (a curve, no junction) is ``follow_road`` "for [x] meters", x the route's length
  (capped at ``lookahead_m``) rounded down to 10 m.

:class:`Navigator` keeps the current instruction and issues a new one only when the route's
*meaning* changes (another kind, a distance appearing / going, or a different manoeuvre: the
same turn direction again after the previous one was passed, seen as its distance growing by
more than ``new_turn_m``), never because the distance to the same manoeuvre shrank as the ego
drove on. A route the navigator cannot read (fewer than two distinct points) changes nothing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

from . import instructions

__all__ = ["NavInstruction", "classify", "Navigator"]

TURN_DEG = 45.0
TURN_WINDOW_M = 30.0
STRAIGHT_DEG = 10.0
LOOKAHEAD_M = 100.0
NEAR_M = 10.0
NEW_TURN_M = 20.0
_TURN_START_DEG = 10.0


@dataclass(frozen=True)
class NavInstruction:
    kind: str                  # a wire.instructions kind, e.g. "intersection_left"
    distance_m: int | None     # the "[x]" argument (whole metres), None for the plain variant
    instruction_id: int
    text: str

    @property
    def meaning(self) -> tuple[str, bool]:
        return (self.kind, self.distance_m is not None)


def _points(waypoints: Iterable) -> list[tuple[float, float]]:
    """(x, y) pairs from tuples / sequences or objects with .x / .y (a proto Vec3); points
    before the one nearest the ego and repeated points are dropped."""
    pts = []
    for w in waypoints:
        x, y = (float(w.x), float(w.y)) if hasattr(w, "x") else (float(w[0]), float(w[1]))
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"waypoints: not finite: ({x}, {y})")
        pts.append((x, y))
    if not pts:
        return []
    start = min(range(len(pts)), key=lambda i: math.hypot(*pts[i]))
    out = [pts[start]]
    for p in pts[start + 1:]:
        if math.hypot(p[0] - out[-1][0], p[1] - out[-1][1]) > 1e-3:
            out.append(p)
    return out


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _profile(pts: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """[(s at the segment's start, heading relative to the first segment, unwrapped)]."""
    out, s, prev, total = [], 0.0, None, 0.0
    for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
        h = math.atan2(y1 - y0, x1 - x0)
        total = 0.0 if prev is None else total + _wrap(h - prev)
        out.append((s, total))
        prev = h
        s += math.hypot(x1 - x0, y1 - y0)
    out.append((s, total))           # the route's end, same heading as its last segment
    return out


def classify(waypoints: Iterable, *, turn_deg: float = TURN_DEG,
             turn_window_m: float = TURN_WINDOW_M, straight_deg: float = STRAIGHT_DEG,
             lookahead_m: float = LOOKAHEAD_M, near_m: float = NEAR_M
             ) -> tuple[str, int | None] | None:
    """The route's (kind, distance in whole metres or None); None for an unreadable route."""
    pts = _points(waypoints)
    if len(pts) < 2:
        return None
    prof = _profile(pts)
    turn = math.radians(turn_deg)
    for i, (s_i, h_i) in enumerate(prof):
        if s_i > lookahead_m:
            break
        for s_j, h_j in prof[i + 1:]:
            if s_j - s_i > turn_window_m:
                break
            d = h_j - h_i
            if abs(d) >= turn:
                # where the heading first left the approach direction
                start = next((s for s, h in prof[i:]
                              if abs(h - h_i) >= math.radians(_TURN_START_DEG)), s_i)
                side = "left" if d > 0 else "right"
                dist = 5 * round(start / 5.0)
                return (f"intersection_{side}", None if start <= near_m else max(dist, 5))
    length = min(prof[-1][0], lookahead_m)
    dist = max(10, 10 * int(length // 10))
    within = [h for s, h in prof if s <= lookahead_m]
    straight = max(abs(h) for h in within) < math.radians(straight_deg)
    return ("keep_straight" if straight else "follow_road", dist)


def instruction_for(kind: str, distance_m: int | None, paraphrase: int = 0) -> NavInstruction:
    iid = instructions.id_for(kind, distance=distance_m is not None)
    args = {} if distance_m is None else {"x": distance_m}
    return NavInstruction(kind, distance_m, iid,
                          instructions.render(iid, paraphrase=paraphrase, **args))


class Navigator:
    """The current route instruction; :meth:`update` answers the new one when the route's
    meaning changed, else None."""

    def __init__(self, paraphrase: int = 0, new_turn_m: float = NEW_TURN_M, **classify_kw):
        self.paraphrase = paraphrase
        self.new_turn_m = new_turn_m
        self.classify_kw = classify_kw
        self.current: NavInstruction | None = None
        self._last_distance: int | None = None      # the latest reading, not the issued one

    def update(self, waypoints: Iterable) -> NavInstruction | None:
        read = classify(waypoints, **self.classify_kw)
        if read is None:
            return None
        kind, dist = read
        cur, last = self.current, self._last_distance
        self._last_distance = dist
        if cur is not None and cur.meaning == (kind, dist is not None):
            again = (kind.startswith("intersection_") and dist is not None and last is not None
                     and dist > last + self.new_turn_m)
            if not again:
                return None
        self.current = instruction_for(kind, dist, self.paraphrase)
        return self.current
