"""Closed-loop simulator (sim/): scenarios, sensors, expert, scoring, the drive loop against an
in-process gRPC server on the tiny preset, and a torch-free import."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim.drive import VehicleSim, control_to_action, future_waypoints, run_routes
from sim.scenarios import Route, SCENARIOS, expand, make_scenario
from sim.scoring import PENALTIES, RouteScorer, blocked_for, timeout_for
from sim.sensors import LIDAR_MOUNT, Lidar, object_boxes
from vldrive.config import VLDriveConfig, sensor_spec

ROOT = Path(__file__).resolve().parents[1]
TINY_SPEC = sensor_spec(VLDriveConfig.from_name("vldrive-tiny"))


# --- scoring ---------------------------------------------------------------------------------

def _straight(length=100.0):
    return Route(np.stack([np.arange(0.0, length + 1), np.zeros(int(length) + 1)], 1), smooth=0)


def test_scoring_collisions_off_lane_and_completion():
    sc = RouteScorer(_straight(100.0))
    for k in range(1, 101):                               # 1 m per tick, 10 of them off-lane
        col = [("collision_vehicle", "car")] if k == 20 else []
        col += [("collision_static", "cone")] if k == 40 else []
        sc.update((float(k), 0.0), 10.0, on_lane=not (50 <= k < 60), collisions=col)
        if sc.done:
            break
    r = sc.result("x", 0)
    assert r.reason == "completed" and r.rc == 100.0
    assert r.off_lane_pct == pytest.approx(10.0)
    assert r.is_ == pytest.approx(PENALTIES["collision_vehicle"] * PENALTIES["collision_static"]
                                  * 0.9)
    assert r.ds == pytest.approx(r.rc * r.is_)
    assert [i.kind for i in r.infractions] == ["collision_vehicle", "collision_static", "off_lane"]


def test_off_lane_from_the_simulator():
    sim = VehicleSim("highway-follow", 1)
    for i in range(40):                                   # swerve off the road and come back
        st, th, br = sim.expert_action()
        sim.apply(-0.2 if 5 < i < 25 else st, th, br)
    while not sim.done:
        sim.apply(*sim.expert_action())
    r = sim.result()
    assert r.reason == "completed" and 1.0 < r.off_lane_pct < 20.0
    assert r.is_ == pytest.approx(1 - r.off_lane_pct / 100) and r.infractions[-1].kind == "off_lane"


def test_scoring_timeout_blocked_deviation():
    assert timeout_for(100.0) == pytest.approx(85.0)
    assert 30.0 <= blocked_for(100.0) <= 180.0
    sc = RouteScorer(_straight(20.0), blocked_s=1000.0)    # timeout = 21 s = 210 ticks
    for k in range(300):
        if sc.update((5.0, 0.0), 0.5):
            break
    assert sc.reason == "timeout" and sc.steps == 210
    assert sc.result("x", 0).rc == pytest.approx(25.0)
    sc = RouteScorer(_straight(100.0), blocked_s=2.0)
    for k in range(100):
        if sc.update((3.0, 0.0), 0.05):
            break
    assert sc.reason == "blocked" and sc.steps == 20
    sc = RouteScorer(_straight(100.0))
    sc.update((10.0, 1.0), 5.0)
    assert sc.update((12.0, 31.0), 5.0) == "route_deviation"
    assert sc.result("x", 0).rc == pytest.approx(10.0)


# --- scenarios, control, sensors -------------------------------------------------------------

def test_scenarios_expand_and_script():
    assert expand("all") == list(SCENARIOS) and len(SCENARIOS) == 10
    assert expand(["intersection", "highway-follow"])[:3] == ["intersection-left",
                                                              "intersection-straight",
                                                              "intersection-right"]
    with pytest.raises(ValueError):
        expand("nowhere")
    sc = make_scenario("intersection-left", 3)
    assert 60 < sc.route.length < 140
    assert sc.events[0].s == 0.0 and "left" in sc.events[0].text(0.0).lower()
    a, b = make_scenario("roundabout-exit-2", 1), make_scenario("roundabout-exit-2", 1)
    assert np.array_equal(a.route.points, b.route.points)
    assert [e.text(0) for e in a.events] == [e.text(0) for e in b.events]


def test_control_mapping_signs():
    a = control_to_action(0.5, 0.0, False, 5.0)
    assert a[1] == 0.5 and a[0] < 0                       # coasting slows down a little
    assert control_to_action(0.0, 0.75, False, 0.0)[0] == pytest.approx(3.0 / 8.0 - 0.3 / 8.0)
    assert control_to_action(0.0, 0.0, True, 0.2)[0] == pytest.approx(-0.2 / 0.1 / 8.0)
    sim = VehicleSim("highway-follow", 0)
    h0, p0 = float(sim.ego.heading), sim.ego.position.copy()
    for _ in range(10):
        sim.apply(0.3, 0.3, False)                        # positive steer = right turn
    d = sim.ego.position - p0
    right = -d[0] * math.sin(h0) + d[1] * math.cos(h0)
    assert sim.ego.heading > h0 and right > 0
    for _ in range(40):
        sim.apply(0.0, 0.0, True)
    assert sim.ego.speed == pytest.approx(0.0, abs=1e-6)  # braking stops, never reverses


def test_views_sizes_not_blank_and_deterministic():
    sims = [VehicleSim("intersection-right", 2, TINY_SPEC) for _ in range(2)]
    frames = [s.frame() for s in sims]
    cams = frames[0].cameras
    for name, c in TINY_SPEC["cameras"].items():
        assert cams[name].shape == (c["height"], c["width"], 3) and cams[name].dtype == np.uint8
        assert cams[name].std() > 5
        assert np.array_equal(cams[name], frames[1].cameras[name])
    views = list(cams.values())
    assert not np.array_equal(views[1], views[2]) and not np.array_equal(views[1], views[3])
    full = VehicleSim("intersection-right", 2).frame().cameras       # LMDrive's native sizes
    assert full["front"].shape == (600, 800, 3) and full["rear"].shape == (300, 400, 3)
    assert not np.array_equal(full["front"][300:], full["front"][300:, ::-1])
    pts = frames[0].lidar
    assert pts.dtype == np.float32 and pts.shape[1] == 4 and 1000 < len(pts) <= 40000
    assert np.array_equal(pts, frames[1].lidar)


def test_lidar_vehicle_ten_metres_ahead():
    sim = VehicleSim("highway-follow", 0, TINY_SPEC)
    ego = sim.ego
    road = sim.env.road
    road.vehicles = [ego]
    F = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    other = type(ego)(road, ego.position + (LIDAR_MOUNT[0] + 10.0 + 2.5) * F, ego.heading, 0.0)
    road.vehicles.append(other)                           # its rear face 10 m ahead of the LiDAR
    pts = sim.frame().lidar
    ahead = pts[(np.abs(pts[:, 1]) < 0.8) & (pts[:, 0] > 0) & (pts[:, 2] > -2.2)]
    assert len(ahead) > 5
    assert np.min(ahead[:, 0]) == pytest.approx(10.0, abs=0.15)      # x = forward
    behind = pts[(np.abs(pts[:, 1]) < 0.8) & (pts[:, 0] < 0) & (pts[:, 2] > -2.2)]
    assert len(behind) == 0                               # nothing there
    ground = pts[pts[:, 2] < -2.45]                       # road surface 2.5 m below the LiDAR
    assert len(ground) > 1000 and np.allclose(ground[:, 2], -2.5, atol=0.01)
    assert np.sum(np.isclose(pts[:, 2], -2.35, atol=0.01)) > 100    # off-road (kerb height)
    assert np.sum(np.isclose(pts[:, 2], -2.425, atol=0.01)) > 10    # kerb faces: road edges
    # the same box straight from the ray caster, at 20 m to the right (+y)
    lid = Lidar()
    ego.heading = 0.0
    other.position = ego.position + np.array([LIDAR_MOUNT[0], 20.0 + 1.0])
    boxes = object_boxes(ego, [other])
    p = lid.scan(sim.world, ego.position, 0.0, boxes)
    side = p[(np.abs(p[:, 0]) < 0.5) & (p[:, 2] > -2.2)]
    assert np.min(side[:, 1]) == pytest.approx(20.0, abs=0.15)


def test_cars_spawned_after_others_left_get_their_own_colour():
    """A car that leaves (removed from the road, freed) and one spawned after it: CPython hands
    the new car the freed address, so keying the colours by ``id()`` gave it the old car's
    colour, and whether it did depended on the process's allocation history (the same route
    rendered other colours in another collect worker). Each car gets the next palette colour."""
    from sim.sensors import _PALETTE
    sim = VehicleSim("highway-follow", 0, TINY_SPEC)
    ego, road = sim.ego, sim.env.road
    F = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    colors = {}
    for k in range(len(_PALETTE) + 2):
        car = type(ego)(road, ego.position + 15.0 * F, ego.heading, 0.0)
        boxes = object_boxes(ego, [ego, car], colors=colors)
        assert np.array_equal(boxes.color[0], _PALETTE[k % len(_PALETTE)]), k
        del car, boxes                                   # the car leaves: its address is free


def test_every_contact_with_a_new_car_counts():
    """The collision check remembers its partners (a contact counts once) and takes each off
    the road; a car spawned after that gets the freed address from CPython, so with the
    partners remembered by ``id()`` its contact went uncounted (a missed infraction, and only
    in processes whose allocations happened to line up). Every new car's contact counts."""
    sim = VehicleSim("highway-follow", 0, TINY_SPEC)
    ego, road = sim.ego, sim.env.road
    for k in range(4):
        car = type(ego)(road, ego.position.copy(), ego.heading, 0.0)
        road.vehicles.append(car)
        ego.crashed = True
        assert sim._collisions() == [("collision_vehicle", type(car).__name__)], k
        assert car not in road.vehicles and not ego.crashed   # the partner is taken away
        del car


# --- the expert and the navigator ------------------------------------------------------------

@pytest.mark.parametrize("name", ["intersection-left", "intersection-right", "highway-lane-left"])
def test_expert_completes(name):
    rep = run_routes(None, [name], routes=1, seed=0, driver="expert", progress=False)
    r = rep.results[0]
    assert r.reason == "completed" and r.rc == 100.0 and r.ds >= 60.0, r.to_dict()


def test_navigator_misleading_empty_notices_and_labels():
    sim = VehicleSim("intersection-left", 1, instructions="misleading", notices=True)
    assert sim.instruction and sim.pending_text()[0] is None
    said = {}
    while not sim.done:
        instr, notice = sim.pending_text()
        if instr:
            said.setdefault("instr", []).append((sim.step_index, instr))
        if notice:
            said.setdefault("notice", []).append(notice)
        sim.apply(*sim.expert_action(), waypoints=sim.last_expert.waypoints)
    kinds = [s["kind"] for s in sim.spoken]
    assert "misleading" in kinds and "restore" in kinds and kinds[0] == "navigation"
    k = kinds.index("misleading")
    mis, res = sim.spoken[k], sim.spoken[kinds.index("restore")]
    assert res["step"] - mis["step"] == 20 and sim.spoken[k]["id"] is not None
    from wire.instructions import is_misleading_candidate
    assert is_misleading_candidate(mis["id"])
    assert said.get("notice")
    # driven-future labels: 5 points, 0.5 s apart, forward = −y
    wp = future_waypoints(sim.history, 10)
    assert wp.shape == (5, 2) and np.all(np.diff(-wp[:, 1]) >= -1e-6)
    assert sim.last_expert is None and sim.history[10].expert_waypoints.shape == (5, 2)
    empty = VehicleSim("intersection-left", 1, instructions="empty")
    assert empty.instruction == ""
    for _ in range(80):
        empty.apply(*empty.expert_action())
        assert empty.pending_text() == (None, None)


def test_run_routes_pairs_and_per_route_hook(tmp_path):
    """The run loop's hooks (what `vldrive eval` drives through): explicit (scenario, seed)
    pairs in order, `on_route` seeing the driven VehicleSim before its PNG with its dict
    merged into the route's extras last, `meta` merged into the report's."""
    seen = []

    def on_route(sim, res):
        seen.append((sim.scenario, sim.seed, len(sim.history), res.steps))
        return {"hook": len(seen), "driver": "renamed"}

    pairs = [("roundabout-exit-1", 5), ("intersection-left", 3)]
    rep = run_routes(None, None, driver="expert", pairs=pairs, max_steps=6, progress=False,
                     on_route=on_route, meta={"eval_driver": "x"}, report_dir=tmp_path)
    assert seen == [("roundabout-exit-1", 5, 6, 6), ("intersection-left", 3, 6, 6)]
    assert [(r.scenario, r.seed) for r in rep.results] == pairs
    assert [r.extra["hook"] for r in rep.results] == [1, 2]
    assert {r.extra["driver"] for r in rep.results} == {"renamed"}
    assert rep.meta["eval_driver"] == "x" and rep.meta["seeds"] == [3, 5]
    assert rep.meta["scenarios"] == ["roundabout-exit-1", "intersection-left"]
    doc = json.loads((tmp_path / "report.json").read_text())
    assert [r["hook"] for r in doc["routes"]] == [1, 2]
    assert (tmp_path / "intersection-left_seed3.png").is_file()
    with pytest.raises(ValueError, match="pairs: unknown scenario.*nowhere"):
        run_routes(None, None, driver="expert", pairs=[("nowhere", 0)])


# --- against the server ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def grpc_client():
    import torch
    torch.set_num_threads(1)
    from service.grpc_server import build_server, set_serving
    from service_helpers import make_engine
    from sim.client import Client
    eng = make_engine(max_wait_ms=1.0)
    server, port, hs = build_server(eng, "127.0.0.1:0")
    server.start()
    set_serving(hs, True)
    client = Client(f"127.0.0.1:{port}", transport="grpc")
    yield client
    client.close()
    server.stop(0)
    eng.stop()


def test_closed_loop_against_server(grpc_client, tmp_path):
    # the route cut to 12 m: it ends by itself within its timeout (0.8 s/m · 12 m + 5 s)
    rep = run_routes(grpc_client, ["intersection-left"], routes=1, seed=0, route_m=12.0,
                     report_dir=tmp_path, progress=False, notices=True)
    r = rep.results[0]
    assert r.reason in ("completed", "timeout", "blocked", "route_deviation")
    assert 0 < r.steps <= 146 and r.length_m == pytest.approx(12.0)
    assert 0.0 <= r.rc <= 100.0 and 0.0 < r.is_ <= 1.0 and r.ds == pytest.approx(r.rc * r.is_)
    assert "error" not in r.extra and r.extra["server_total_ms_mean"] > 0
    table = rep.table()
    assert "intersection-left" in table and "overall" in table
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["summary"]["routes"] == 1 and doc["routes"][0]["scenario"] == "intersection-left"
    assert (tmp_path / "intersection-left_seed0.png").stat().st_size > 10_000
    json.dumps(rep.to_json(), default=str)


def test_sim_imports_without_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "import sim.scenarios, sim.sensors, sim.expert, sim.scoring, sim.drive, sim.bev\n"
            "s = sim.drive.VehicleSim('racetrack-follow', 0, None)\n"
            "s.apply(*s.expert_action()); f = s.frame()\n"
            "assert 'torch' not in [m.split('.')[0] for m in sys.modules if sys.modules[m]]\n"
            "print(f.cameras['front'].shape)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "(600, 800, 3)" in out.stdout


# --- where an end-of-instruction firing lands ------------------------------------------------

def test_manoeuvre_windows_and_metres_left_of_the_instruction():
    left = VehicleSim("intersection-left", 3)
    (a, b), = left.manoeuvre_windows()
    assert (a, b) == (left.sc.info["s_junction"], left.sc.info["s_exit"]) and 0 < a < b
    ring = VehicleSim("roundabout-exit-2", 3)
    (a, b), = ring.manoeuvre_windows()
    assert (a, b) == (ring.sc.info["s_ring"], ring.sc.info["s_exit"]) and 0 < a < b
    lc = VehicleSim("highway-lane-left", 3)
    (a, b), = lc.manoeuvre_windows()
    assert b - a == pytest.approx(lc.sc.info["lane_change_length"]) and a > 0
    assert VehicleSim("racetrack-follow", 3).manoeuvre_windows() == []
    # at the start: the first instruction holds until the navigator's next event
    nxt = left.sc.events[1].s if len(left.sc.events) > 1 else left.route.length
    assert left.instruction_end_m() == pytest.approx(nxt - left.scorer.progress)
    for _ in range(30):                     # the expert drives on: fewer metres left
        left.apply(*left.expert_action())
    assert left.instruction_end_m() < nxt - 5.0


def _ego_to_lane(sim, lane):
    sim.ego.position[1] = lane * 4.0
    sim.ego.heading = 0.0


def test_lane_relative_expert_keeps_the_lane_the_car_occupies():
    """Collection labels a follow-the-lane highway route against the lane the car is in: a car
    pushed into the next lane is told to keep it (waypoints straight ahead), where the route's
    own expert steers it back across the line."""
    a = VehicleSim("highway-follow", 7, lane_relative=True)
    b = VehicleSim("highway-follow", 7)
    lane = a.sc.info["lane"]
    other = lane + 1 if lane < a.sc.info["lanes"] - 1 else lane - 1
    # only crossing the line (just over it, heading across): still brought back
    a.ego.position[1] = 0.45 * lane * 4.0 + 0.55 * other * 4.0
    a.ego.heading = 0.3 * (other - lane)
    a.expert_action()
    assert a.occupied_lane() == other and a._expert_lane == lane and a.expert.route is a.route
    for sim in (a, b):
        _ego_to_lane(sim, other)
        sim.expert_action()
    assert a.occupied_lane() == other and a._expert_lane == other
    assert np.allclose(a.expert.route.points[:, 1], other * 4.0)
    assert np.allclose(b.expert.route.points[:, 1], lane * 4.0)          # unchanged
    lat_a = float(a.last_expert.waypoints[-1][0])      # model frame: x right
    lat_b = float(b.last_expert.waypoints[-1][0])
    assert abs(lat_a) < 0.3 and abs(lat_b) > 1.0
    assert a.route is a.scorer.route                   # the scorer keeps the route
    # a lane-change route keeps its instructed lanes
    lc = VehicleSim("highway-lane-left", 7, lane_relative=True)
    assert not lc.lane_relative
    _ego_to_lane(lc, max(lc.sc.info["lane"] - 1, 0))
    lc.expert_action()
    assert lc.expert.route is lc.route
