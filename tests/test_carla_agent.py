"""sim/carla_agent.py: the CARLA leaderboard agent, with real `carla` types and synthesised
leaderboard `input_data` dicts, against a real server (the tiny preset over REST and gRPC);
a dropped sensor and a server that is down brake and say why."""
import logging
import math
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

carla = pytest.importorskip("carla", reason="the carla wheel (test extra) is not installed")

from sim import carla_agent as ca                                            # noqa: E402
from sim.client import Client                                                # noqa: E402
from wire import instructions as instruction_set                             # noqa: E402

from service_helpers import arrays                                           # noqa: E402
from test_sim_client import servers                                          # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class Opt:
    """A stand-in with the leaderboard RoadOption's shape (an enum member: `.name`)."""
    def __init__(self, name):
        self.name = name


def gnss(x: float, y: float) -> np.ndarray:
    """A GNSS reading ([lat, lon, alt]) at metres (x, y) of the agent's route frame."""
    return np.array([x / ca.GPS_SCALE[0], y / ca.GPS_SCALE[1], 0.0])


def plan(points):
    """[((x, y), option name)] → the leaderboard's global_plan_gps, global_plan_world_coord."""
    gps = [({"lat": x / ca.GPS_SCALE[0], "lon": y / ca.GPS_SCALE[1], "z": 0.0}, Opt(o))
           for (x, y), o in points]
    world = [(carla.Transform(carla.Location(x=x, y=y, z=0.0)), Opt(o)) for (x, y), o in points]
    return gps, world


# a straight road north (x grows) with a left turn at 60 m
ROUTE = [((float(d), 0.0), "LEFT" if d == 60 else "LANEFOLLOW") for d in range(0, 101, 2)]


def bgra(rgb: np.ndarray) -> np.ndarray:
    return np.concatenate([rgb[:, :, ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], 2)


def carla_lidar(model_pts: np.ndarray) -> np.ndarray:
    """Model-frame points (x forward, y right) → what CARLA's LiDAR at yaw −90° reports."""
    out = model_pts.copy()
    out[:, 0] = -model_pts[:, 1]
    out[:, 1] = model_pts[:, 0]
    return out


def input_data(t: int, x: float = 0.0, drop: str | None = None, speed: float = 3.0) -> dict:
    cams, pts = arrays(t)
    d = {f"rgb_{v}": (t, bgra(img)) for v, img in cams.items()}
    d["lidar"] = (t, carla_lidar(pts))
    d["speed"] = (t, {"speed": speed})
    d["gps"] = (t, gnss(x, 0.0))
    d["imu"] = (t, np.array([0, 0, 9.8, 0, 0, 0, 0.0]))
    if drop:
        del d[drop]
    return d


def write_config(tmp_path, url: str, **extra) -> str:
    d = {"url": url, "warmup_ticks": 2, "model_every": 1, "timeout_s": 5.0,
         "log_every_s": 60.0, **extra}
    lines = [f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}" for k, v in d.items()]
    p = tmp_path / "agent.toml"
    p.write_text("\n".join(lines) + "\n")
    return str(p)


def make_agent(conf: str, route=ROUTE) -> "ca.VLDriveAgent":
    agent = getattr(ca, ca.get_entry_point())()
    agent.setup(conf)
    agent.set_global_plan(*plan(route))
    return agent


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def is_full_brake(c) -> bool:
    return isinstance(c, carla.VehicleControl) and c.brake == 1.0 and c.throttle == 0.0


# ---------------------------------------------------------------------------- pure parts
def test_bgra_to_rgb_and_lidar_into_the_model_frame():
    img = np.zeros((2, 3, 4), np.uint8)
    img[0, 0] = (10, 20, 30, 255)                    # B, G, R, A
    assert ca.bgra_to_rgb(img)[0, 0].tolist() == [30, 20, 10]
    # a point 10 m ahead and 3 m to the right reads (-3, 10) from the −90°-yawed sensor
    sensor = np.array([[-3.0, 10.0, -1.0, 0.5], [0.5, 0.5, 0.0, 0.1],      # 2nd: ego, dropped
                       [np.nan, 1.0, 1.0, 1.0]], np.float32)               # non-finite: dropped
    out = ca.lidar_to_model(sensor)
    assert out.tolist() == [[10.0, 3.0, -1.0, 0.5]]
    # the previous half sweep is appended; the cap keeps at most max_points
    prev = np.array([[5.0, 5.0, 0.0, 0.2]] * 10, np.float32)
    assert len(ca.lidar_to_model(sensor, prev)) == 11
    assert len(ca.lidar_to_model(sensor, prev, max_points=4)) == 4


def test_route_instruction_names_the_next_manoeuvre_with_its_distance():
    kind, iid, i = ca.route_instruction(ROUTE, (-10.0, 0.0))   # 70 m away
    assert kind == "follow_road" and iid == instruction_set.id_for("follow_road")
    kind, iid, i = ca.route_instruction(ROUTE, (20.0, 0.5))
    assert (kind, iid, i) == ("intersection_left",
                              instruction_set.id_for("intersection_left", distance=True), 10)
    kind, iid, _ = ca.route_instruction(ROUTE, (55.0, 0.0), start=i)
    assert iid == instruction_set.id_for("intersection_left")           # close: no distance
    lane = [((0.0, 0.0), "LANEFOLLOW"), ((5.0, 0.0), "CHANGELANERIGHT")]
    assert ca.route_instruction(lane, (0.0, 0.0))[0] == "lane_change_right"
    # leaderboard RoadOption values (ints) work too
    assert ca.route_instruction([((0.0, 0.0), 4), ((30.0, 0.0), 2)], (0, 0))[0] == \
        "intersection_right"


def test_agent_module_is_torch_free_and_carla_lazy():
    code = ("import sys, sim.carla_agent as a; "
            "assert 'torch' not in sys.modules and 'vldrive' not in sys.modules; "
            "assert 'carla' not in sys.modules; print(a.get_entry_point())")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "VLDriveAgent"


def test_the_leaderboard_can_load_the_agent_by_its_file():
    # leaderboard_evaluator.py: sys.path.insert(0, dirname(--agent)); import_module(basename)
    code = ("import importlib, sys; sys.path.insert(0, sys.argv[1]); "
            "m = importlib.import_module('carla_agent'); "
            "cls = getattr(m, m.get_entry_point()); "
            "print(cls.__name__, sys.modules['sim.client'].__file__)")
    r = subprocess.run([sys.executable, "-c", code, str(ROOT / "sim")], cwd="/",
                       capture_output=True, text=True, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["VLDriveAgent", str(ROOT / "sim" / "client.py")]


# ---------------------------------------------------------------------------- against a server
@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_agent_drives_through_the_server(tmp_path, transport):
    with servers() as srv:
        url = srv.rest if transport == "rest" else srv.grpc
        agent = make_agent(write_config(tmp_path, url, transport=transport))
        spec = Client(srv.rest).model_info().sensor_spec
        # the rig: LMDrive's mounts, the server's sizes
        rig = {s["id"]: s for s in agent.sensors()}
        assert set(rig) == {"rgb_front", "rgb_left", "rgb_right", "rgb_rear", "lidar", "imu",
                            "gps", "speed"}
        for sid, view in ca.CAMERA_IDS.items():
            assert (rig[sid]["width"], rig[sid]["height"]) == (
                spec["cameras"][view]["width"], spec["cameras"][view]["height"])
            assert rig[sid]["fov"] == 100
        assert (rig["rgb_left"]["yaw"], rig["rgb_right"]["yaw"], rig["rgb_rear"]["yaw"],
                rig["rgb_rear"]["x"]) == (-60.0, 60.0, 180.0, -1.3)
        assert (rig["lidar"]["type"], rig["lidar"]["yaw"], rig["lidar"]["z"]) == (
            "sensor.lidar.ray_cast", -90.0, 2.5)
        assert rig["speed"]["type"] == "sensor.speedometer"

        controls = [agent.run_step(input_data(t, x=2.0 * t), t * 0.05) for t in range(8)]
        assert all(isinstance(c, carla.VehicleControl) for c in controls)
        assert all(is_full_brake(c) for c in controls[:2])              # LMDrive's warm-up
        sid = agent.session_id
        info = Client(srv.rest).get_session(sid)
        assert info.frames_seen == 6 and info.vehicle_id == "carla-ego"
        # the first model tick (x = 4 m) saw the left turn at 60 m, 56 m ahead; the kind has
        # not changed since, so the instruction was not resent (it clears the frame cache)
        assert agent.instruction_kind == "intersection_left"
        assert info.instruction == agent.instruction
        assert info.instruction == instruction_set.render(
            instruction_set.id_for("intersection_left", distance=True), x=56)
        r = agent.last_result
        last = controls[-1]
        assert math.isclose(last.steer, r.steer, abs_tol=1e-6)
        assert math.isclose(last.throttle, 0.0 if r.brake else r.throttle, abs_tol=1e-6)
        assert last.brake == (1.0 if r.brake else 0.0)
        agent.destroy()
        assert len(srv.engine.store) == 0                                  # session closed


def test_model_every_second_tick_repeats_the_control(tmp_path):
    with servers() as srv:
        agent = make_agent(write_config(tmp_path, srv.rest, model_every=2))
        cs = [agent.run_step(input_data(t), t * 0.05) for t in range(7)]
        assert Client(srv.rest).get_session(agent.session_id).frames_seen == 3  # ticks 2, 4, 6
        assert cs[3] is cs[2] and cs[5] is cs[4]
        agent.destroy()


def test_a_front_image_at_another_size_is_resized_to_the_spec(tmp_path):
    with servers() as srv:
        agent = make_agent(write_config(tmp_path, srv.rest, warmup_ticks=0))
        d = input_data(0)
        d["rgb_front"] = (0, np.zeros((900, 1200, 4), np.uint8))      # LMDrive's eval size
        c = agent.run_step(d, 0.0)
        assert not agent.brake_log.reasons and agent.last_result is not None, \
            agent.brake_log.reasons
        assert isinstance(c, carla.VehicleControl)
        agent.destroy()


def test_a_dropped_sensor_brakes_and_says_why_rate_limited(tmp_path, caplog):
    with servers() as srv:
        agent = make_agent(write_config(tmp_path, srv.rest, warmup_ticks=0))
        assert not is_full_brake(agent.run_step(input_data(0), 0.0)) or agent.last_result.brake
        with caplog.at_level(logging.WARNING, logger="vldrive.carla_agent"):
            c1 = agent.run_step(input_data(1, drop="rgb_left"), 0.05)
            d = input_data(2)
            d["lidar"] = (2, np.zeros((0, 4), np.float32))              # an empty sweep
            c2 = agent.run_step(d, 0.1)
        assert is_full_brake(c1) and is_full_brake(c2) and c1.steer == 0.0
        assert agent.brake_log.reasons[:2] == [
            "sensor rgb_left: no data this tick (dropped)",
            "sensor lidar: no data this tick (dropped)"]
        logged = [r.getMessage() for r in caplog.records]
        assert logged == ["braking: sensor rgb_left: no data this tick (dropped)"], logged
        # the frames with a dropped sensor never reached the server; the next full one does
        assert Client(srv.rest).get_session(agent.session_id).frames_seen == 1
        agent.run_step(input_data(3), 0.15)
        assert Client(srv.rest).get_session(agent.session_id).frames_seen == 2
        agent.destroy()


def test_a_server_that_is_down_brakes_and_says_why(tmp_path, caplog):
    url = f"http://127.0.0.1:{free_port()}"                         # nothing listens there
    with caplog.at_level(logging.WARNING, logger="vldrive.carla_agent"):
        agent = make_agent(write_config(tmp_path, url, warmup_ticks=0))
        rig = {s["id"]: s for s in agent.sensors()}                 # LMDrive's sizes
        assert (rig["rgb_front"]["width"], rig["rgb_front"]["height"]) == (800, 600)
        assert (rig["rgb_left"]["width"], rig["rgb_left"]["height"]) == (400, 300)
        cs = [agent.run_step(input_data(t), t * 0.05) for t in range(3)]
    assert all(is_full_brake(c) for c in cs)
    assert len(agent.brake_log.reasons) == 3
    assert all(r.startswith(f"server {url}: UNAVAILABLE") for r in agent.brake_log.reasons)
    msgs = [r.getMessage() for r in caplog.records]
    assert any("no model info" in m for m in msgs)
    assert sum(m.startswith("braking: server") for m in msgs) == 1          # rate-limited
    agent.destroy()


def test_a_server_that_goes_down_mid_drive_then_loses_the_session(tmp_path):
    with servers() as srv:
        agent = make_agent(write_config(tmp_path, srv.rest, warmup_ticks=0))
        agent.run_step(input_data(0), 0.0)
        first = agent.session_id
        # the server forgets the session (a restart): brake once, then a new session
        srv.engine.close_session(first, None)
        assert is_full_brake(agent.run_step(input_data(1), 0.05))
        assert "lost the session" in agent.brake_log.reasons[-1]
        agent.run_step(input_data(2), 0.1)
        assert agent.session_id not in (None, first)
        assert Client(srv.rest).get_session(agent.session_id).instruction == agent.instruction
        rest_url = srv.rest
    # the server is gone now
    assert is_full_brake(agent.run_step(input_data(3), 0.15))
    assert agent.brake_log.reasons[-1].startswith(f"server {rest_url}: UNAVAILABLE")
    agent.destroy()                                   # closing against a dead server: logged
