"""sim/scenarios.py: every scenario builds deterministically, its script makes sense along its
route, and route lengths / truncation / extension behave as documented."""
import numpy as np
import pytest

from sim.scenarios import (DEFAULT_ROUTE_M, EXTENDABLE, GROUPS, SCENARIOS, Route, expand,
                           make_scenario)
from wire import instructions as instruction_set


def test_expand_groups_order_and_errors():
    assert expand("roundabout,intersection-left,roundabout-exit-2") == [
        "roundabout-exit-1", "roundabout-exit-2", "roundabout-exit-3", "intersection-left"]
    assert expand(" highway , racetrack ") == list(GROUPS["highway"]) + ["racetrack-follow"]
    with pytest.raises(ValueError, match="scenario: unknown scenario or group 'moon'"):
        expand(["highway", "moon"])
    with pytest.raises(ValueError, match="scenario: unknown scenario 'moon'"):
        make_scenario("moon")


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_is_deterministic_and_its_script_is_on_the_route(name):
    a, b = make_scenario(name, 5), make_scenario(name, 5)
    assert np.array_equal(a.route.points, b.route.points)
    assert [(e.s, e.kind, e.paraphrase) for e in a.events] == \
        [(e.s, e.kind, e.paraphrase) for e in b.events]
    assert [v.position.tolist() for v in a.env.road.vehicles] == \
        [v.position.tolist() for v in b.env.road.vehicles]
    # the script: the first instruction at the start, events in route order, on the route,
    # each one renderable from the instruction language
    s = [e.s for e in a.events]
    assert s[0] == 0.0 and s == sorted(s) and s[-1] < a.route.length
    for e in a.events:
        assert e.text(e.s).strip() and instruction_set.get(e.instruction_id()).paraphrases
    # the ego starts on its route, heading along it
    _, _, dist, idx = a.route.project(a.ego.position)
    assert dist < 3.0 and idx < 10
    heading = a.route.heading_at(0.0)
    assert abs(np.angle(np.exp(1j * (a.ego.heading - heading)))) < 0.3
    # zones where the ego yields lie on the route
    for s_in, s_out in a.info.get("zones", []):
        assert 0.0 <= s_in < s_out <= a.route.length + 1e-6


def test_seeds_differ():
    a, b = make_scenario("intersection-left", 1), make_scenario("intersection-left", 2)
    traffic = lambda sc: [tuple(np.round(v.position, 3)) for v in sc.env.road.vehicles[1:]]
    assert traffic(a) != traffic(b)


def test_roundabout_exits_are_successive():
    lengths = [make_scenario(f"roundabout-exit-{k}", 0).route.length for k in (1, 2, 3)]
    assert lengths[0] < lengths[1] < lengths[2]
    first = [make_scenario(f"roundabout-exit-{k}", 0).events[0].kind for k in (1, 2, 3)]
    assert first == ["roundabout_exit_1", "roundabout_exit_2", "roundabout_exit_3"]


def test_truncation_and_extension():
    full = make_scenario("roundabout-exit-3", 0)
    cut = make_scenario("roundabout-exit-3", 0, route_m=50.0)
    # Route resamples at 1 m and drops the last partial metre (each time it is built), so a
    # cut route is up to 2 m shorter than asked
    assert 48.0 - 1e-6 <= cut.route.length <= 50.0
    assert np.allclose(cut.route.points, full.route.points[:len(cut.route.points)], atol=0.01)
    for name in EXTENDABLE:
        long = make_scenario(name, 0, route_m=DEFAULT_ROUTE_M * 3)
        assert long.route.length > DEFAULT_ROUTE_M * 2.5
        assert long.info["route_m"] == DEFAULT_ROUTE_M * 3


def test_route_geometry():
    # a quarter circle of radius 20: length, heading and curvature as geometry says
    a = np.linspace(0.0, np.pi / 2, 200)
    r = Route(np.stack([20 * np.cos(a), 20 * np.sin(a)], 1), smooth=0)
    assert np.pi * 10 - 2.0 <= r.length <= np.pi * 10            # the partial metre dropped
    assert np.median(r.curvature[5:-5]) == pytest.approx(1 / 20, rel=0.05)
    s, lateral, dist, _ = r.project((21.0, 0.5))          # outside the (left-turning) arc
    assert dist == pytest.approx(np.hypot(21.0, 0.5) - 20.0, abs=0.05)
    # right of the route is positive in highway-env's frame (y points down): driving +y from
    # (20, 0) its right is -x, so a point outside the arc is on the left
    assert lateral == pytest.approx(-dist, abs=0.05)
    assert r.project((19.0, 0.5))[1] > 0
    t = r.truncated(10.0)
    assert 8.0 - 1e-6 <= t.length <= 10.0
