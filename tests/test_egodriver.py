"""AlpaSim's egodriver contract (service/egodriver.py) over real gRPC against an in-process
server: every rpc, the camera mapping and refusal, stale / missing images, the plan's frame
conversion, route → instruction (wire/navigation.py), auth, metrics, and a FakeLoop run
(carla-driver-interface's CARLA-free runtime) driving the shipped model >= 200 steps."""
import io
import json
import math
import os
import time

import grpc
import numpy as np
import pytest
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from PIL import Image

from service.egodriver import map_cameras, plan_poses
from service.grpc_server import build_server
from wire import navigation
from wire.egodriver import common_pb2, egodriver_pb2 as eg, egodriver_pb2_grpc, sensorsim_pb2

from bench_helpers import load_bench
from service_helpers import make_engine

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VIEW_YAW = {"camera_front": 0.0, "camera_left": 60.0, "camera_right": -60.0, "camera_rear": 180.0}


def _yaw_pose(yaw_deg: float, optical: bool = True) -> common_pb2.Pose:
    """A camera looking along yaw in the rig: its optical frame (x right, y down, z forward)
    or, optical=False, its body frame (x forward, y left, z up)."""
    from scipy.spatial.transform import Rotation
    r = Rotation.from_euler("z", yaw_deg, degrees=True)
    if optical:
        r = r * Rotation.from_matrix([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    x, y, z, w = r.as_quat()
    return common_pb2.Pose(quat=common_pb2.Quat(w=w, x=x, y=y, z=z))


def camera(logical_id, yaw=None, w=64, h=48):
    c = sensorsim_pb2.AvailableCamerasReturn.AvailableCamera(logical_id=logical_id)
    c.intrinsics.logical_id = logical_id
    c.intrinsics.resolution_w, c.intrinsics.resolution_h = w, h
    yaw = VIEW_YAW.get(logical_id) if yaw is None else yaw
    if yaw is not None:
        c.rig_to_camera.CopyFrom(_yaw_pose(yaw))
    return c


def start_request(uuid, cams=tuple(VIEW_YAW)):
    r = eg.DriveSessionRequest(session_uuid=uuid, random_seed=1)
    r.debug_info.scene_id = "test"
    r.rollout_spec.vehicle.available_cameras.extend(
        c if isinstance(c, sensorsim_pb2.AvailableCamerasReturn.AvailableCamera) else camera(c)
        for c in cams)
    return r


def jpeg(seed, w=64, h=48):
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG")
    return buf.getvalue()


def ego_pose(x=0.0, y=0.0, yaw=0.0):
    return common_pb2.Pose(vec=common_pb2.Vec3(x=x, y=y, z=0.0),
                           quat=common_pb2.Quat(w=math.cos(yaw / 2), z=math.sin(yaw / 2)))


def observe(stub, uuid, t_us, pose=None, speed=3.0, cams=tuple(VIEW_YAW), route=None, md=()):
    e = eg.RolloutEgoTrajectory(session_uuid=uuid)
    e.trajectory.poses.add(pose=pose or ego_pose(), timestamp_us=t_us)
    e.dynamic_states.add(linear_velocity=common_pb2.Vec3(x=speed))
    stub.submit_egomotion_observation(e, metadata=md)
    pts = route if route is not None else [(x, 0.0) for x in range(0, 100, 2)]
    stub.submit_route(eg.RouteRequest(session_uuid=uuid, route=eg.Route(
        timestamp_us=t_us, waypoints=[common_pb2.Vec3(x=x, y=y) for x, y in pts])), metadata=md)
    for i, lid in enumerate(cams):
        img = eg.RolloutCameraImage(session_uuid=uuid)
        img.camera_image.logical_id = lid
        img.camera_image.frame_start_us = img.camera_image.frame_end_us = t_us
        img.camera_image.image_bytes = jpeg(t_us + i)
        stub.submit_image_observation(img, metadata=md)


def debug(resp):
    return json.loads(resp.debug_info.unstructured_debug_info)


@pytest.fixture(scope="module")
def stack():
    eng = make_engine(max_batch=4)
    server, port, _ = build_server(eng, "127.0.0.1:0")
    server.start()
    chan = grpc.insecure_channel(f"127.0.0.1:{port}")
    yield eng, egodriver_pb2_grpc.EgodriverServiceStub(chan), chan
    chan.close()
    server.stop(0)
    eng.stop()


# ---------------------------------------------------------------------------- the contract
def test_descriptors_are_carla_driver_interfaces_byte_for_byte():
    # both register alpasim_grpc/v0/*.proto in one descriptor pool: only identical files can
    from carla_driver_interface._proto import common_pb2 as C, egodriver_pb2 as E, \
        sensorsim_pb2 as S
    for ours, theirs in ((common_pb2, C), (sensorsim_pb2, S), (eg, E)):
        assert ours.DESCRIPTOR.name == theirs.DESCRIPTOR.name
        assert ours.DESCRIPTOR.serialized_pb == theirs.DESCRIPTOR.serialized_pb
    svc = eg.DESCRIPTOR.services_by_name["EgodriverService"]
    assert svc.full_name == "egodriver.EgodriverService"
    assert eg.DriveResponse.DESCRIPTOR.fields_by_name["terminate_session"].number == 4
    assert eg.RolloutCameraImage.CameraImage.DESCRIPTOR.fields_by_name["logical_id"].number == 5


def test_reflection_lists_egodriver_next_to_policy(stack):
    *_, chan = stack
    refl = reflection_pb2_grpc.ServerReflectionStub(chan)
    resp = next(refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        list_services="")])))
    names = {s.name for s in resp.list_services_response.service}
    assert {"vldrive.v1.Policy", "egodriver.EgodriverService"} <= names


def test_get_version_and_contract_revision(stack):
    from carla_driver_interface.contract import negotiate
    from carla_driver_interface.protocol import EgodriverServiceStub
    _, stub, chan = stack
    v = stub.get_version(common_pb2.Empty())
    assert v.version_id.startswith("vldrive-vldrive-tiny")
    assert (v.grpc_api_version.major, v.grpc_api_version.minor) == (0, 55)
    _, revision = negotiate(EgodriverServiceStub(chan))
    assert revision == 2


def test_session_lifecycle_every_rpc(stack):
    eng, stub, _ = stack
    live = len(eng.store)
    stub.start_session(start_request("life"))
    assert len(eng.store) == live + 1                      # one engine session behind it
    with pytest.raises(grpc.RpcError) as e:
        stub.start_session(start_request("life"))
    assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    gt = eg.GroundTruthRequest(session_uuid="life")
    gt.ground_truth.trajectory.poses.add(timestamp_us=0)
    stub.submit_recording_ground_truth(gt)                 # accepted, ignored
    observe(stub, "life", 0)
    r = stub.drive(eg.DriveRequest(session_uuid="life", time_now_us=0, time_query_us=100_000))
    assert len(r.trajectory.poses) == 6 and not r.terminate_session
    d = debug(r)
    assert {"steer", "throttle", "brake", "kept_tokens"} <= set(d) and d["kept_tokens"] > 0
    assert d["speed_mps"] == pytest.approx(3.0)
    observe(stub, "life", 100_000)
    r = stub.drive(eg.DriveRequest(session_uuid="life", time_now_us=100_000))
    assert debug(r)["frame_index"] == 2
    stub.close_session(eg.DriveSessionCloseRequest(session_uuid="life"))
    assert len(eng.store) == live
    for call, req in ((stub.drive, eg.DriveRequest(session_uuid="life")),
                      (stub.close_session, eg.DriveSessionCloseRequest(session_uuid="life")),
                      (stub.submit_route, eg.RouteRequest(session_uuid="life"))):
        with pytest.raises(grpc.RpcError) as e:
            call(req)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
    got = {(s.labels["route"], s.labels["code"]) for m in eng.metrics.requests.collect()
           for s in m.samples if s.labels.get("transport") == "egodriver"}
    assert {("drive", "OK"), ("start_session", "FAILED_PRECONDITION"), ("drive", "NOT_FOUND"),
            ("submit_recording_ground_truth", "OK")} <= got


# ---------------------------------------------------------------------------- cameras
def test_vehicle_without_a_rear_camera_is_refused_naming_it(stack):
    _, stub, _ = stack
    with pytest.raises(grpc.RpcError) as e:
        stub.start_session(start_request("norear", cams=("camera_front", "camera_left",
                                                         "camera_right")))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "rear" in e.value.details() and "available_cameras" in e.value.details()


def test_camera_mapping_by_name_then_by_yaw():
    names = [camera(n, yaw=0.0) for n in ("camera_front_wide_120fov", "camera_cross_left_120fov",
                                          "camera_cross_right_120fov", "camera_rear_tele_30fov",
                                          "camera_front_tele_30fov")]
    m = map_cameras(names)
    assert m["left"] == "camera_cross_left_120fov" and m["rear"] == "camera_rear_tele_30fov"
    assert m["front"] in ("camera_front_wide_120fov", "camera_front_tele_30fov")
    unnamed = [camera(f"cam{i}", yaw=y) for i, y in enumerate((175.0, -55.0, 3.0, 62.0))]
    assert map_cameras(unnamed) == {"front": "cam2", "left": "cam3", "right": "cam1",
                                    "rear": "cam0"}
    # revision 1: rig_to_camera is the camera body frame
    body = []
    for i, y in enumerate((0.0, 60.0, -60.0, 180.0)):
        c = camera(f"c{i}")
        c.rig_to_camera.CopyFrom(_yaw_pose(y, optical=False))
        body.append(c)
    assert map_cameras(body, revision=1) == {"front": "c0", "left": "c1", "right": "c2",
                                             "rear": "c3"}


# ---------------------------------------------------------------------------- images
def test_stale_and_missing_images_fail_naming_the_camera(stack):
    _, stub, _ = stack
    stub.start_session(start_request("stale"))
    try:
        observe(stub, "stale", 0)
        with pytest.raises(grpc.RpcError) as e:          # 600 ms later, nothing newer
            stub.drive(eg.DriveRequest(session_uuid="stale", time_now_us=600_000))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "camera_front" in e.value.details() and "ms" in e.value.details()
        observe(stub, "stale", 1_000_000, cams=("camera_front", "camera_left", "camera_right"))
        with pytest.raises(grpc.RpcError) as e:          # the rear camera's image is old
            stub.drive(eg.DriveRequest(session_uuid="stale", time_now_us=1_000_000))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "camera_rear" in e.value.details()
        observe(stub, "stale", 1_100_000)
        stub.drive(eg.DriveRequest(session_uuid="stale", time_now_us=1_100_000))   # fresh: ok
    finally:
        stub.close_session(eg.DriveSessionCloseRequest(session_uuid="stale"))
    stub.start_session(start_request("missing"))
    try:                                                 # the rear camera never sent one
        observe(stub, "missing", 0, cams=("camera_front", "camera_left", "camera_right"))
        with pytest.raises(grpc.RpcError) as e:
            stub.drive(eg.DriveRequest(session_uuid="missing", time_now_us=0))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "camera_rear" in e.value.details() and "no image" in e.value.details()
    finally:
        stub.close_session(eg.DriveSessionCloseRequest(session_uuid="missing"))


def test_images_of_any_size_are_resized_to_the_native_sizes(stack):
    eng, stub, _ = stack
    stub.start_session(start_request("sizes"))
    try:
        observe(stub, "sizes", 0)                        # 64 x 48 JPEGs
        stub.drive(eg.DriveRequest(session_uuid="sizes", time_now_us=0))
    finally:
        stub.close_session(eg.DriveSessionCloseRequest(session_uuid="sizes"))


# ---------------------------------------------------------------------------- the plan
def test_plan_poses_known_waypoints_exact_local_poses():
    # ego at (10, 5) heading +90 deg (north); LMDrive waypoints: (x right, y = -forward)
    wps = [(0.0, -2.0), (1.0, -4.0), (1.0, -4.0)]
    poses = plan_poses(wps, ego_pose(10.0, 5.0, math.pi / 2), 7_000_000)
    assert [p.timestamp_us for p in poses] == [7_000_000, 7_500_000, 8_000_000, 8_500_000]
    xy = [v for p in poses for v in (p.pose.vec.x, p.pose.vec.y)]
    # rig (forward, left) = (-y, -x): (2, 0), (4, -1) → rotated by 90 deg: (0, 2), (1, 4)
    assert xy == pytest.approx([10.0, 5.0, 10.0, 7.0, 11.0, 9.0, 11.0, 9.0], abs=1e-5)
    yaw = [2 * math.atan2(p.pose.quat.z, p.pose.quat.w) for p in poses]
    assert yaw[0] == pytest.approx(math.pi / 2)
    assert yaw[1] == pytest.approx(math.pi / 2)                 # straight north
    assert yaw[2] == pytest.approx(math.atan2(2.0, 1.0))        # (10,7) → (11,9)
    assert yaw[3] == pytest.approx(yaw[2])                      # no motion: heading kept


def test_drive_returns_the_models_waypoints_in_the_local_frame(stack):
    _, stub, _ = stack
    stub.start_session(start_request("frame"))
    try:
        pose = ego_pose(-3.0, 12.0, -0.7)
        observe(stub, "frame", 2_000_000, pose=pose)
        r = stub.drive(eg.DriveRequest(session_uuid="frame", time_now_us=2_000_000))
        wps = debug(r)["waypoints"]
        assert len(wps) == len(r.trajectory.poses) - 1 >= 1
        first = r.trajectory.poses[0]
        assert (first.pose.vec.x, first.pose.vec.y) == pytest.approx((-3.0, 12.0))
        for k, ((wx, wy), p) in enumerate(zip(wps, r.trajectory.poses[1:]), start=1):
            f, l = -wy, -wx
            ex = -3.0 + f * math.cos(-0.7) - l * math.sin(-0.7)
            ey = 12.0 + f * math.sin(-0.7) + l * math.cos(-0.7)
            assert (p.pose.vec.x, p.pose.vec.y) == pytest.approx((ex, ey), abs=1e-4)
            assert p.timestamp_us == 2_000_000 + k * 500_000
    finally:
        stub.close_session(eg.DriveSessionCloseRequest(session_uuid="frame"))


# ---------------------------------------------------------------------------- instructions
def _turn(at, side, r=8.0):
    pts = [(float(x), 0.0) for x in range(0, int(at))]
    for k in range(1, 20):
        a = k / 19 * math.pi / 2
        pts.append((at + r * math.sin(a), side * r * (1 - math.cos(a))))
    return pts + [(at + r, side * (r + k)) for k in range(1, 40)]


def test_route_to_instruction_cases():
    straight = [(float(x), 0.0) for x in range(0, 100, 2)]
    assert navigation.classify(straight) == ("keep_straight", 90)
    assert navigation.classify(_turn(40, 1)) == ("intersection_left", 40)
    assert navigation.classify(_turn(60, -1)) == ("intersection_right", 60)
    assert navigation.classify(_turn(4, 1)) == ("intersection_left", None)
    curve = [(300 * math.sin(s / 300), 300 * (1 - math.cos(s / 300))) for s in range(100)]
    assert navigation.classify(curve) == ("follow_road", 90)
    # points behind the ego are skipped; an unreadable route is None
    assert navigation.classify([(-5.0, 0.0)] + straight) == ("keep_straight", 90)
    assert navigation.classify([(1.0, 1.0)]) is None
    assert navigation.instruction_for("intersection_left", 40).text == \
        "At the intersection in 40 meters, turn left."


def test_instruction_changes_only_with_the_routes_meaning():
    nav = navigation.Navigator()
    first = nav.update(_turn(60, 1))
    assert first.kind == "intersection_left" and first.distance_m == 60
    for at in (55, 48, 40, 31, 20, 12):            # the same turn, nearer: nothing new
        assert nav.update(_turn(at, 1)) is None
    near = nav.update(_turn(6, 1))                  # the distance drops out: new meaning
    assert near.distance_m is None
    assert nav.update(_turn(3, 1)) is None
    again = nav.update(_turn(70, 1))                # the next left turn: a new manoeuvre
    assert again.distance_m == 70
    assert nav.update([(float(x), 0.0) for x in range(0, 100, 2)]).kind == "keep_straight"


def test_route_instruction_reaches_the_session_and_text_wins(stack):
    eng, stub, _ = stack
    stub.start_session(start_request("instr"))
    try:
        observe(stub, "instr", 0)
        r = stub.drive(eg.DriveRequest(session_uuid="instr", time_now_us=0))
        assert debug(r)["instruction"] == "Keep going straight for 90 meters."
        observe(stub, "instr", 100_000, route=_turn(40, -1))
        r = stub.drive(eg.DriveRequest(session_uuid="instr", time_now_us=100_000))
        assert debug(r)["instruction"] == "At the intersection in 40 meters, turn right."
        md = (("x-vldrive-instruction", "Turn left at the next intersection."),)
        observe(stub, "instr", 200_000, md=md)
        r = stub.drive(eg.DriveRequest(session_uuid="instr", time_now_us=200_000))
        assert debug(r)["instruction"] == "Turn left at the next intersection."
        observe(stub, "instr", 300_000, route=_turn(30, 1))   # the text still wins
        r = stub.drive(eg.DriveRequest(session_uuid="instr", time_now_us=300_000))
        assert debug(r)["instruction"] == "Turn left at the next intersection."
    finally:
        stub.close_session(eg.DriveSessionCloseRequest(session_uuid="instr"))


# ---------------------------------------------------------------------------- auth
def test_api_key_and_owner():
    eng = make_engine(api_key="k1")
    server, port, _ = build_server(eng, "127.0.0.1:0")
    server.start()
    try:
        with grpc.insecure_channel(f"127.0.0.1:{port}") as ch:
            stub = egodriver_pb2_grpc.EgodriverServiceStub(ch)
            with pytest.raises(grpc.RpcError) as e:
                stub.start_session(start_request("a"))
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            stub.start_session(start_request("a"), metadata=(("x-api-key", "k1"),))
            with pytest.raises(grpc.RpcError) as e:
                stub.close_session(eg.DriveSessionCloseRequest(session_uuid="a"),
                                   metadata=(("x-api-key", "wrong"),))
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            stub.close_session(eg.DriveSessionCloseRequest(session_uuid="a"),
                               metadata=(("authorization", "Bearer k1"),))
    finally:
        server.stop(0)
        eng.stop()


# ---------------------------------------------------------------------------- FakeLoop
def test_fakeloop_drives_the_shipped_model_200_steps():
    """The done-criterion: carla-driver-interface's runtime drives the shipped model (fp32)
    >= 200 steps on its straight road without an error (bench/egodriver_fakeloop.py reports
    the offsets in bench/results/egodriver_fakeloop.md)."""
    if not os.path.isfile(os.path.join(ROOT, "checkpoints", "vldrive-mini", "config.json")):
        pytest.skip("no shipped model (make model)")
    bench = load_bench("egodriver_fakeloop")
    t0 = time.monotonic()
    r = bench.run(200, scale=1)
    print(f"FakeLoop 200 steps: {time.monotonic() - t0:.1f} s; final lateral "
          f"{r['lateral'][-1]:+.2f} m")
    assert r["steps"] == 200 and not r["terminated"]
    assert len(r["lateral"]) == 200 and all(math.isfinite(v) for v in r["lateral"])
    assert all(0.0 <= v < 40.0 for v in r["speeds"])
