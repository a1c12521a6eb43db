"""sim/scoring.py: LMDrive's RC / IS / DS and the route-ending rules, on hand-made routes."""
import math

import numpy as np
import pytest

from sim.scenarios import Route
from sim.scoring import (PENALTIES, RouteScorer, blocked_for, off_lane_factor, summarise,
                         timeout_for)


def _straight(length=100.0):
    return Route(np.stack([np.arange(0.0, length + 1), np.zeros(int(length) + 1)], 1), smooth=0)


def _loop(radius=20.0, laps=1.0):
    # a circle driven `laps` times: the route passes the same place twice when laps > 1
    a = np.arange(0.0, 2 * math.pi * laps, 1.0 / radius)
    return Route(np.stack([radius * np.cos(a), radius * np.sin(a)], 1), smooth=0)


def test_rule_constants():
    assert timeout_for(0.0) == 5.0 and timeout_for(250.0) == pytest.approx(205.0)
    assert blocked_for(10.0) == 30.0 and blocked_for(5000.0) == 180.0
    assert blocked_for(500.0) == pytest.approx(90.0)
    assert off_lane_factor(0.0) == 1.0 and off_lane_factor(150.0) == 0.0
    assert off_lane_factor(25.0) == pytest.approx(0.75)


def test_progress_on_a_loop_follows_the_route_order():
    # 1.5 laps: after one lap the ego is back where it started; the hint keeps the scorer on
    # the second pass instead of snapping back to s ≈ 0
    route = _loop(laps=1.5)
    sc = RouteScorer(route, timeout_s=1e6, blocked_s=1e6)
    for s in np.arange(1.0, route.length * 0.9, 1.0):
        sc.update(route.point_at(s), 10.0)
    assert not sc.done
    assert sc.progress == pytest.approx(route.length * 0.9, abs=2.0)
    assert 85.0 < sc.rc < 91.0


def test_progress_never_goes_back_and_only_counts_near_the_route():
    sc = RouteScorer(_straight(100.0))
    sc.update((30.0, 0.0), 5.0)
    sc.update((10.0, 0.0), 5.0)                         # reversing does not undo progress
    assert sc.progress == pytest.approx(30.0)
    sc.update((60.0, 10.0), 5.0)                        # 10 m off the route: not tracked
    assert sc.progress == pytest.approx(30.0) and not sc.done
    sc.update((60.0, 5.0), 5.0)                         # within 6 m again
    assert sc.progress == pytest.approx(60.0)


def test_completion_tolerance_and_rc_100():
    sc = RouteScorer(_straight(100.0), completion_tol=2.0)
    assert sc.update((97.0, 0.0), 5.0) is None
    assert sc.update((98.5, 0.0), 5.0) == "completed"
    assert sc.result("x", 0).rc == 100.0


def test_a_finished_route_ignores_later_ticks():
    sc = RouteScorer(_straight(20.0))
    sc.update((19.0, 0.0), 5.0)
    assert sc.done and sc.reason == "completed"
    steps = sc.steps
    assert sc.update((0.0, 50.0), 0.0, collisions=[("collision_vehicle", "car")]) == "completed"
    sc.stop("max_steps")
    r = sc.result("x", 0)
    assert (r.reason, r.steps, r.infractions) == ("completed", steps, [])


def test_stop_from_outside_and_penalties_multiply():
    sc = RouteScorer(_straight(100.0))
    sc.update((10.0, 0.0), 5.0, collisions=[("collision_vehicle", "a"), ("collision_vehicle", "b")])
    sc.update((11.0, 0.0), 5.0, collisions=[("collision_static", "cone")])
    sc.stop("max_steps")
    r = sc.result("highway-follow", 7, extra={"driver": "expert"})
    assert r.reason == "max_steps" and r.collisions == 3
    assert r.is_ == pytest.approx(PENALTIES["collision_vehicle"] ** 2
                                  * PENALTIES["collision_static"])
    assert r.ds == pytest.approx(r.rc * r.is_) and r.rc == pytest.approx(11.0)
    d = r.to_dict()
    assert (d["scenario"], d["seed"], d["driver"], d["collisions"]) == ("highway-follow", 7,
                                                                        "expert", 3)
    assert [i["kind"] for i in d["infractions"]] == ["collision_vehicle"] * 2 + ["collision_static"]


def test_unknown_infraction_is_refused():
    sc = RouteScorer(_straight(10.0))
    with pytest.raises(ValueError, match="kind: unknown infraction 'speeding'"):
        sc.add_infraction("speeding", (0.0, 0.0))
    assert sc.infractions == []


def test_summarise_averages_routes():
    assert summarise([])["routes"] == 0
    results = []
    for off in (0.0, 50.0):
        sc = RouteScorer(_straight(20.0))
        for k in range(1, 21):
            sc.update((float(k), 0.0), 5.0, on_lane=not (k <= off / 5))
        results.append(sc.result("x", 0))
    s = summarise(results)
    assert s["routes"] == 2 and s["completed"] == 2 and s["rc"] == 100.0
    assert s["is"] == pytest.approx(np.mean([r.is_ for r in results]))
    assert s["ds"] == pytest.approx(np.mean([r.ds for r in results]))
    assert results[1].off_lane_pct > 0 and s["off_lane_pct"] > 0
