"""`vldrive collect` (vldrive/data/collect.py): the expert's routes in LMDrive's layout, read
back by apps.data.lmdrive. Short routes (route_m 20–45 m) and vldrive-tiny's camera sizes
keep this file at a few seconds per collected route."""
from __future__ import annotations

import filecmp
import inspect
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from sim.drive import TickRecord, future_waypoints
from vldrive.config import VLDriveConfig
from apps.data import collect as collect_app
from apps.data.lmdrive import (LMDriveClipDataset, ego_targets, read_index, read_measurements,
                                  read_navigation, read_notices)

PRESET = "vldrive-tiny"
# highway-lane-left seed 3: the lane-change instruction comes at 29.7 m (two segments in 45 m);
# intersection-left seed 1: a notice at ~24 m of a 30 m route
HIGHWAY = ("highway-lane-left", 3, 45.0)
JUNCTION = ("intersection-left", 1, 30.0)
NOISE = 2.0


@pytest.fixture(scope="module")
def cfg():
    return VLDriveConfig.from_name(PRESET)


@pytest.fixture(scope="module")
def spec():
    return collect_app.resolve_sensor_spec(PRESET)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, spec):
    root = tmp_path_factory.mktemp("collect")
    sums = [collect_app.collect(root, name, routes=1, seed=seed, sensor_spec=spec, noise=NOISE,
                      route_m=m, progress=False) for name, seed, m in (HIGHWAY, JUNCTION)]
    return root, sums


def _route(name, seed):
    return collect_app.route_path(name, seed)


def _meas(root, route):
    with open(os.path.join(root, route, "measurements_all.json")) as f:
        return json.load(f)


def _tree(root):
    out = {}
    for dp, _, fns in os.walk(root):
        for fn in fns:
            p = os.path.join(dp, fn)
            out[os.path.relpath(p, root)] = p
    return out


def test_layout_and_reader(dataset, cfg):
    root, sums = dataset
    assert all(s["routes"] == 1 and s["frames"] > 25 for s in sums)
    index = read_index(os.path.join(root, "dataset_index.txt"))
    hw, jn = _route(*HIGHWAY[:2]), _route(*JUNCTION[:2])
    assert list(index) == sorted([hw, jn])
    assert hw == "highway-lane-left/seed00003"
    sn = cfg.sensors
    for route, n in index.items():
        rdir = os.path.join(root, route)
        assert sorted(os.listdir(os.path.join(rdir, "rgb_full"))) == [f"{i:04d}.jpg"
                                                                       for i in range(n)]
        assert len(os.listdir(os.path.join(rdir, "lidar"))) == n
        with Image.open(os.path.join(rdir, "rgb_full", "0000.jpg")) as im:
            assert im.size == (sn.front_width, 4 * sn.front_height) and im.format == "JPEG"
        pts = np.load(os.path.join(rdir, "lidar", "0000.npy"))
        assert pts.dtype == np.float16 and pts.ndim == 2 and pts.shape[1] == 4 and len(pts) > 100
        m = _meas(root, route)
        assert len(m) == n
        for d in m:
            for k in ("gps_x", "gps_y", "theta", "speed", "x_command", "y_command", "throttle",
                      "steer", "brake", "expert_steer", "expert_throttle", "expert_brake",
                      "perturbed", "s", "instruction_id"):
                assert k in d, k
            assert np.asarray(d["waypoints"]).shape == (5, 2)
            assert d["brake"] == d["expert_brake"]          # never a brake override
        # x_command is a route point ~20 m ahead (less near the end of the route)
        d0 = m[0]
        ahead = np.hypot(d0["x_command"] - d0["gps_x"], d0["y_command"] - d0["gps_y"])
        assert 15.0 < ahead < 25.0

    ds = LMDriveClipDataset(str(root), cfg)
    assert len(ds) == 3                                  # 2 highway segments + 1 junction
    items = [ds[i] for i in range(len(ds))]
    for it in items:
        T = len(it["frame_ids"])
        assert it["inputs"]["rgb_front"].shape[0] == T and it["waypoints"].shape == (T, 5, 2)
        assert it["end_labels"][-1] == 1 and it["instruction"]
    junction = [it for it in items if it["route"] == jn][0]
    assert junction["notices"], "the junction route's notice should reach the clip"


def test_navigation_and_notice_lists(dataset):
    root, _ = dataset
    index = read_index(os.path.join(root, "dataset_index.txt"))
    nav = read_navigation(os.path.join(root, "navigation_instruction_list.txt"))
    by_route: dict[str, list] = {}
    for e in nav:
        by_route.setdefault(e["route_path"], []).append(e)
        assert e["town_id"] == e["route_path"].split("/")[0] and e["weather_id"] == 0
        assert e["route_frames"] == index[e["route_path"]]
        assert isinstance(e["instruction_id"], int) and e["bad_case"] is False
        if e["instruction_args"]:
            assert str(e["instruction_args"][0]) in e["instruction"]
    for route, es in by_route.items():          # contiguous segments covering the route
        assert es[0]["start_frame"] == 0 and es[-1]["end_frame"] == index[route] - 1
        for a, b in zip(es, es[1:]):
            assert b["start_frame"] == a["end_frame"] + 1
        m = _meas(root, route)
        for e in es:                            # the instruction in force on each frame
            assert {m[f]["instruction_id"] for f in range(e["start_frame"], e["end_frame"] + 1)
                    } == {e["instruction_id"]}
    hw = by_route[_route(*HIGHWAY[:2])]
    assert len(hw) == 2 and hw[1]["instruction_id"] in (34, 36)          # lane change left
    assert hw[0]["instruction_args"] == [30]                # "Keep going straight for 30 meters."
    raw = json.load(open(os.path.join(root, "notice_instruction_list.json")))
    assert list(raw) == [_route(*JUNCTION[:2])]
    (n0,) = raw[_route(*JUNCTION[:2])]
    assert set(n0) == {"frame_id", "instruction_id", "instruction_args", "instruction"}
    assert 50 <= n0["instruction_id"] <= 59
    assert read_notices(os.path.join(root, "notice_instruction_list.json"))[
        _route(*JUNCTION[:2])] == [(n0["frame_id"], n0["instruction"])]


def test_reader_targets_equal_driven_future_waypoints(dataset, cfg):
    """gps = highway-env (x, y), theta = heading: the reader's CARLA-convention targets are
    exactly sim.drive.future_waypoints of the driven trajectory."""
    root, _ = dataset
    checked = 0
    for route in read_index(os.path.join(root, "dataset_index.txt")):
        m = _meas(root, route)
        g = read_measurements(os.path.join(root, route, "measurements_all.json"))
        hist = [TickRecord(step=i, x=d["gps_x"], y=d["gps_y"], heading=d["theta"],
                           speed=d["speed"], s=d["s"], steer=d["steer"],
                           throttle=d["throttle"], brake=bool(d["brake"]))
                for i, d in enumerate(m)]
        n = len(m)
        lateral = 0.0
        for f in range(n):
            t, valid = ego_targets(g["gps_x"], g["gps_y"], g["theta"], f, n)
            fw = future_waypoints(hist, f)
            if fw is None:
                assert not valid.all()
                continue
            assert valid.all()
            np.testing.assert_allclose(t, fw, atol=1e-5)
            lateral = max(lateral, float(np.abs(fw[:, 0]).max()))
            checked += 1
            # the expert's plan points the same way as where the car really went
            e = np.asarray(m[f]["waypoints"])
            assert np.abs(e - fw).max() < 5.0
            if abs(fw[-1, 0]) > 0.5 and abs(e[-1, 0]) > 0.5:
                assert np.sign(fw[-1, 0]) == np.sign(e[-1, 0])
        assert lateral > 0.3          # a real lateral motion was compared, not only straight
    assert checked > 20
    # … and through the dataset item itself (a reader that can use the recorded expert
    # waypoints as targets is asked for the driven ones here, and checked on the recorded ones)
    has_targets = "targets" in inspect.signature(LMDriveClipDataset).parameters
    ds = LMDriveClipDataset(str(root), cfg, **({"targets": "driven"} if has_targets else {}))
    it = ds[0]
    m = _meas(root, it["route"])
    hist = [TickRecord(i, d["gps_x"], d["gps_y"], d["theta"], d["speed"], d["s"], 0, 0, False)
            for i, d in enumerate(m)]
    for j, f in enumerate(it["frame_ids"].tolist()):
        fw = future_waypoints(hist, f)
        if fw is not None:
            np.testing.assert_allclose(it["waypoints"][j].numpy(), fw, atol=1e-5)
    if has_targets:
        it = LMDriveClipDataset(str(root), cfg, targets="auto")[0]
        want = np.array([m[f]["waypoints"] for f in it["frame_ids"].tolist()], np.float32)
        np.testing.assert_array_equal(it["waypoints"].numpy(), want)


def test_noise_perturbs_applied_control(dataset):
    root, sums = dataset
    total = 0
    for s in sums:
        (r,) = s["route_results"]
        m = _meas(root, r["route"])
        pert = [i for i, d in enumerate(m) if d["perturbed"]]
        total += len(pert)
        assert r["perturbed_frames"] == len(pert)
        assert all(i >= collect_app.NOISE_WARMUP_TICKS for i in pert)
        assert all(m[i]["s"] < r["length_m"] - collect_app.NOISE_END_M for i in pert)
        for i in pert:
            assert m[i]["steer"] != m[i]["expert_steer"]
            assert abs(m[i]["steer"] - m[i]["expert_steer"]) <= collect_app.NOISE_STEER[1] + 1e-6
        for d in m:
            if not d["perturbed"]:
                assert (d["steer"], d["throttle"]) == (d["expert_steer"], d["expert_throttle"])
    assert total > 0
    # without noise nothing is perturbed (checked on the accumulation routes below too)


def test_lane_pose_against_the_route(dataset, cfg):
    """lane_offset / lane_heading = the ego's pose against the route's centre line, checked
    against a brute-force projection onto the route sampled every 2 cm; the reader and the
    frame store hand them on as ``lane``."""
    import math

    from sim.scenarios import make_scenario
    from apps.data.frames import build_frame_store
    root, sums = dataset
    moved = 0.0
    for (name, seed, m), s in zip((HIGHWAY, JUNCTION), sums):
        route = make_scenario(name, seed, route_m=m).route
        dense_s = np.arange(0.0, route.length, 0.02)
        dense = route.points_at(dense_s)                                # (D, 2)
        meas = _meas(root, _route(name, seed))
        for d in meas:
            p = np.array([d["gps_x"], d["gps_y"]])
            j = int(np.argmin(((dense - p) ** 2).sum(1)))
            dist = float(np.linalg.norm(dense[j] - p))
            h = route.heading_at(dense_s[j])
            right = np.array([-math.sin(h), math.cos(h)])
            assert abs(abs(d["lane_offset"]) - dist) < 0.03
            if dist > 0.05:       # the sign: right of the centre line is positive
                assert math.copysign(1.0, d["lane_offset"]) == math.copysign(1.0, (p - dense[j]) @ right)
            dh = (d["theta"] - h + math.pi) % (2 * math.pi) - math.pi
            assert abs(d["lane_heading"] - dh) < 0.02
            moved = max(moved, abs(d["lane_offset"]))
        lane = read_measurements(os.path.join(root, _route(name, seed),
                                              "measurements_all.json"))["lane"]
        np.testing.assert_allclose(lane, [[d["lane_offset"], d["lane_heading"]] for d in meas],
                                   atol=1e-6)
    assert moved > 0.2          # the noise took the car off the centre line
    store = build_frame_store(str(root), cfg, out=str(root / ".store-lane"), progress=False)
    for r in store.routes:
        meas = _meas(root, r.name)
        np.testing.assert_allclose(np.asarray(r.lane),
                                   [[d["lane_offset"], d["lane_heading"]] for d in meas[:r.n]],
                                   atol=1e-6)


def test_reproducible(dataset, spec, tmp_path):
    root, _ = dataset
    name, seed, m = HIGHWAY
    collect_app.collect(tmp_path, name, routes=1, seed=seed, sensor_spec=spec, noise=NOISE, route_m=m,
              progress=False)
    route = _route(name, seed)
    a, b = _tree(os.path.join(root, route)), _tree(os.path.join(tmp_path, route))
    assert sorted(a) == sorted(b) and len(a) > 10
    diff = [k for k in a if not filecmp.cmp(a[k], b[k], shallow=False)]
    assert diff == []
    lines = lambda p, r: [ln for ln in open(p) if r in ln]   # noqa: E731
    for fn in ("dataset_index.txt", "navigation_instruction_list.txt"):
        assert lines(os.path.join(root, fn), route) == lines(os.path.join(tmp_path, fn), route)


def test_accumulate_and_recollect(spec, tmp_path):
    kw = dict(routes=1, sensor_spec=spec, noise=0.0, route_m=20.0, progress=False)
    # a route we did not write (e.g. real LMDrive data) is kept through our rebuilds
    foreign = tmp_path / "town01" / "route_0"
    foreign.mkdir(parents=True)
    (tmp_path / "dataset_index.txt").write_text("town01/route_0 7\n")
    (tmp_path / "navigation_instruction_list.txt").write_text(json.dumps(
        {"route_path": "town01/route_0", "start_frame": 0, "end_frame": 6,
         "instruction": "Turn left."}) + "\n")
    s0 = collect_app.collect(tmp_path, "highway-follow", seed=0, **kw)
    s1 = collect_app.collect(tmp_path, "highway-follow", seed=1, **kw)
    assert s0["perturbed_frames"] == s1["perturbed_frames"] == 0
    index = read_index(tmp_path / "dataset_index.txt")
    assert list(index) == ["town01/route_0", "highway-follow/seed00000",
                           "highway-follow/seed00001"]
    nav_before = (tmp_path / "navigation_instruction_list.txt").read_text()
    meas_before = (tmp_path / "highway-follow/seed00001/measurements_all.json").read_bytes()
    collect_app.collect(tmp_path, "highway-follow", seed=1, **kw)            # the same route again
    assert (tmp_path / "dataset_index.txt").read_text().splitlines() == [
        "town01/route_0 7", "highway-follow/seed00000 " + str(index["highway-follow/seed00000"]),
        "highway-follow/seed00001 " + str(index["highway-follow/seed00001"])]
    assert (tmp_path / "navigation_instruction_list.txt").read_text() == nav_before
    assert len(nav_before.splitlines()) == 3
    assert (tmp_path / "highway-follow/seed00001/measurements_all.json").read_bytes() \
        == meas_before
    # no temporary directories are left behind
    assert sorted(os.listdir(tmp_path / "highway-follow")) == ["seed00000", "seed00001"]
    # a re-collect with a shorter route rewrites that route (no stale frames)
    collect_app.collect(tmp_path, "highway-follow", seed=1, **{**kw, "route_m": None}, max_steps=5)
    assert read_index(tmp_path / "dataset_index.txt")["highway-follow/seed00001"] == 5
    assert len(os.listdir(tmp_path / "highway-follow/seed00001/rgb_full")) == 5


def test_workers_match_single_process(spec, tmp_path):
    kw = dict(routes=2, seed=0, sensor_spec=spec, noise=NOISE, route_m=20.0, max_steps=12,
              progress=False)
    collect_app.collect(tmp_path / "one", "highway-follow", workers=1, **kw)
    s = collect_app.collect(tmp_path / "two", "highway-follow", workers=2, **kw)
    assert s["routes"] == 2 and s["workers"] == 2
    a, b = _tree(tmp_path / "one"), _tree(tmp_path / "two")
    assert sorted(a) == sorted(b)
    assert [k for k in a if not filecmp.cmp(a[k], b[k], shallow=False)] == []


@pytest.fixture
def cli_main():
    from apps.cli import main
    return main


def test_cli(cli_main, tmp_path, capsys):
    out = tmp_path / "ds"
    rc = cli_main(["collect", "--out", str(out), "--scenarios", "highway-follow",
                   "--preset", PRESET, "--route-m", "20", "--max-steps", "8", "--seed", "4"])
    assert rc == 0
    assert (out / "dataset_index.txt").read_text() == "highway-follow/seed00004 8\n"
    err = capsys.readouterr().err
    assert "[collect] 1 routes, 8 frames" in err and "MB written" in err

    assert cli_main(["collect", "--out", str(out), "--scenarios", "intersection,nowhere"]) == 2
    err = capsys.readouterr().err
    assert "--scenarios" in err and "'nowhere'" in err and "intersection-left" in err
    for argv, flag in ((["--routes", "0"], "--routes"), (["--noise", "-1"], "--noise"),
                       (["--workers", "0"], "--workers"), (["--quality", "0"], "--quality"),
                       (["--route-m", "0"], "--route-m"), (["--preset", "nope"], "--preset"),
                       (["--checkpoint", str(tmp_path / "none")], "--checkpoint")):
        assert cli_main(["collect", "--out", str(out), "--scenarios", "highway-follow",
                         *argv]) == 2, argv
        assert flag in capsys.readouterr().err, argv


def test_torch_free_with_checkpoint_config(tmp_path):
    """The module (and a collect run reading a checkpoint's config.json) never imports torch:
    `vldrive serve` sets OMP_WAIT_POLICY before torch is imported."""
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "config.json").write_text(json.dumps(
        {"format": "vldrive-checkpoint", "version": 1,
         "config": VLDriveConfig.from_name(PRESET).to_dict()}))
    code = (
        "import sys; import apps.data.collect as collect_app\n"
        "assert 'torch' not in sys.modules\n"
        f"spec = collect_app.resolve_sensor_spec(checkpoint={str(ck)!r})\n"
        "assert spec['cameras']['front']['width'] == 200\n"
        f"s = collect_app.collect({str(tmp_path / 'ds')!r}, 'highway-follow', sensor_spec=spec, "
        "max_steps=3, progress=False)\n"
        "assert s['frames'] == 3\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert r.returncode == 0, r.stderr


# --- DAgger: a model behind a real server drives, the expert labels and takes over ----------

@pytest.fixture(scope="module")
def policy_server(tmp_path_factory):
    import torch

    from apps.evaluate import InProcessServer
    from vldrive.checkpoint import save_checkpoint
    from vldrive.model import VLDrive
    from vldrive.tokenizer import default_tokenizer
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("policy") / "vldrive-tiny"
    save_checkpoint(VLDrive(VLDriveConfig.from_name(PRESET)).eval(), d, default_tokenizer())
    with InProcessServer(str(d), "grpc") as srv:
        yield srv


def _steps_served(srv) -> float:
    return srv.engine.metrics.registry.get_sample_value("vldrive_step_total_ms_count") or 0.0


def test_policy_drives_and_the_expert_labels_and_takes_over(policy_server, spec, tmp_path):
    """A random-weight model drives intersection-left: it is stepped on every frame (one
    session), it drives exactly the frames whose pose is within the takeover bounds, the expert
    drives (unperturbed) from every frame that leaves them until the car is back, and every
    frame keeps the expert's plan as its label."""
    name, seed, m = JUNCTION
    pol = {"url": policy_server.url, "transport": "grpc", "takeover_m": 0.5,
           "takeover_rad": 0.1}
    before = _steps_served(policy_server)
    s = collect_app.collect(tmp_path, name, routes=1, seed=seed, sensor_spec=spec, noise=NOISE,
                            route_m=m, progress=False, policy=pol)
    meas = _meas(tmp_path, _route(name, seed))
    n = len(meas)
    assert s["frames"] == n > 20
    assert _steps_served(policy_server) - before == n          # the model saw every frame
    drivers = [f["driver"] for f in meas]
    assert s["policy_frames"] == drivers.count("policy") > 0
    assert drivers.count("expert") > 0 and s["takeovers"] >= 1
    for i, f in enumerate(meas):
        out = abs(f["lane_offset"]) > 0.5 or abs(f["lane_heading"]) > 0.1
        if f["driver"] == "policy":
            assert not out, i                                  # in bounds: the model drives
            assert not f["perturbed"], i                       # never DART-perturbed
        elif i > 0 and meas[i - 1]["driver"] == "policy":
            assert out, i                                      # a takeover has a cause
        if f["driver"] == "expert" and not f["perturbed"]:
            assert (f["steer"], f["throttle"]) == (f["expert_steer"], f["expert_throttle"]), i
        assert len(f["waypoints"]) == 5                        # the expert's plan, always
    # the model's own answers, not the expert's, on the frames it drove
    own = [f for f in meas if f["driver"] == "policy"]
    assert sum(f["steer"] != f["expert_steer"] for f in own) >= len(own) // 2
    with open(os.path.join(tmp_path, _route(name, seed), collect_app.ENTRIES_FILE)) as fh:
        rec = json.load(fh)
    assert rec["settings"]["policy"] == {"transport": "grpc", "takeover_m": 0.5,
                                         "takeover_rad": 0.1}
    assert rec["policy_frames"] == s["policy_frames"] and rec["takeovers"] == s["takeovers"]
    # an expert-only route of the same seed drives differently: the data is the model's states
    ref = collect_app.collect(tmp_path / "ref", name, routes=1, seed=seed, sensor_spec=spec,
                              noise=NOISE, route_m=m, progress=False)
    ref_meas = _meas(tmp_path / "ref", _route(name, seed))
    assert "driver" not in ref_meas[0] and ref["policy_frames"] == 0
    assert [f["gps_x"] for f in ref_meas] != [f["gps_x"] for f in meas]


def test_slip_angle_is_highway_env_direction_of_travel():
    """slip_angle(v) is the angle between a highway-env vehicle's heading and the direction its
    own kinematics move it in, for the steering it applied."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.kinematics import Vehicle
    road = Road(RoadNetwork.straight_road_network(1))
    for delta in (-0.5, -0.2, 0.0, 0.3):
        v = Vehicle(road, [0.0, 0.0], heading=0.4, speed=8.0)
        v.act({"steering": delta, "acceleration": 0.0})
        p0, h0 = np.array(v.position, dtype=float), float(v.heading)
        v.step(0.01)
        d = np.array(v.position, dtype=float) - p0
        assert np.arctan2(d[1], d[0]) - h0 == pytest.approx(collect_app.slip_angle(v), abs=1e-9)
    assert collect_app.slip_angle(object()) == 0.0          # nothing applied yet: no slip


def test_takeover_hands_back_on_a_curve():
    """The expert takes over past either bound and hands back after TAKEOVER_MIN_TICKS once
    the car is within a fifth of both, its heading taken along the direction of travel. On the
    roundabout's ring the expert holds the lane with ≈ +0.1 rad of body heading error and a
    slip angle of ≈ −0.1 rad (measured on a collected route): the body heading alone (slip 0)
    never hands back there."""
    ring = dict(lane_off=0.15, lane_dh=0.098, slip=-0.103)
    for slip, back_after in ((ring["slip"], collect_app.TAKEOVER_MIN_TICKS), (0.0, None)):
        t = collect_app.Takeover(1.5, 0.35)
        assert not t.update(0.3, 0.2, slip) and not t.expert_in_control     # in bounds
        assert t.update(1.6, 0.0) and t.expert_in_control                   # 1.6 m > 1.5 m
        ticks = 0
        while t.expert_in_control and ticks < 100:
            assert not t.update(ring["lane_off"], ring["lane_dh"], slip)
            ticks += 1
        assert (ticks if not t.expert_in_control else None) == back_after
    t = collect_app.Takeover(1.5, 0.35)
    assert t.update(0.0, -0.36)                                              # heading bound
    for _ in range(10):
        t.update(0.31, 0.0)                                                  # 0.31 m > 1.5 / 5
    assert t.expert_in_control
    t.update(0.3, 0.0)
    assert not t.expert_in_control


def test_only_the_experts_collisions_make_a_dagger_route_a_bad_case():
    """A collision marks a route's entries bad (skipped in training) only when the expert drove
    into it: on a DAgger route the model's collisions keep the route, with the expert's labels
    of the frames before them. An infraction's step counts the ticks applied, so the frame
    that drove into it is step - 1."""
    from sim.scoring import Infraction

    def hit(step, kind="collision_vehicle"):
        return Infraction(kind, step, 0.1 * step, (0.0, 0.0), 0.6)

    dagger = [{"driver": d} for d in ("policy", "policy", "expert", "expert", "policy")]
    assert collect_app.expert_collisions([hit(2)], dagger) == 0          # frame 1: the model's
    assert collect_app.expert_collisions([hit(3)], dagger) == 1          # frame 2: the expert's
    assert collect_app.expert_collisions([hit(2), hit(4), hit(5)], dagger) == 1
    assert collect_app.expert_collisions([hit(99)], dagger) == 0         # clamped to the last
    assert collect_app.expert_collisions([hit(3, "off_lane")], dagger) == 0   # not a collision
    expert = [{} for _ in range(5)]                                      # no driver: the expert's
    assert collect_app.expert_collisions([hit(1), hit(5, "collision_static")], expert) == 2
    assert collect_app.expert_collisions([hit(1)], []) == 1


def test_policy_arguments_are_checked(spec, tmp_path, cli_main, capsys):
    for pol, msg in (({}, "policy: needs the server's url"),
                     ({"url": "127.0.0.1:1", "transport": "udp"}, "policy: transport"),
                     ({"url": "127.0.0.1:1", "takeover_m": 0.0}, "policy: takeover_m"),
                     ({"url": "127.0.0.1:1", "takeover_rad": float("nan")},
                      "policy: takeover_rad")):
        with pytest.raises(ValueError, match=msg):
            collect_app.collect(tmp_path, "highway-follow", sensor_spec=spec, progress=False,
                                policy=pol)
    assert not os.listdir(tmp_path)                  # refused before anything is written
    for argv, flag in ((["--takeover-m", "0"], "--takeover-m"),
                       (["--takeover-rad", "-1"], "--takeover-rad"),
                       (["--policy-checkpoint", str(tmp_path / "none")], "--policy-checkpoint"),
                       (["--policy-threads", "0"], "--policy-threads: must be >= 1, got 0")):
        assert cli_main(["collect", "--out", str(tmp_path / "o"), "--scenarios",
                         "highway-follow", *argv]) == 2, argv
        assert flag in capsys.readouterr().err, argv


def test_policy_checkpoint_served_in_bf16_drives_and_is_recorded(policy_server, tmp_path,
                                                                 cli_main):
    """`--policy-checkpoint … --policy-dtype bf16 --policy-threads 2`: the in-process policy
    is served so (its engine's model really is bf16) and the route records how."""
    from apps import evaluate
    seen = []
    real = evaluate.InProcessServer.start

    def start(self):
        srv = real(self)
        seen.append((self.dtype, self.threads,
                     srv.engine.model.dtype))
        return srv
    name, seed = "highway-follow", 3
    evaluate.InProcessServer.start = start
    try:
        assert cli_main(["collect", "--out", str(tmp_path), "--scenarios", name, "--routes", "1",
                         "--seed", str(seed), "--max-steps", "12", "--noise", "0", "--quiet",
                         "--policy-checkpoint", policy_server.checkpoint,
                         "--policy-dtype", "bf16", "--policy-threads", "2"]) == 0
    finally:
        evaluate.InProcessServer.start = real
    import torch
    assert seen == [("bf16", 2, torch.bfloat16)]
    meas = _meas(tmp_path, _route(name, seed))
    assert len(meas) == 12 and any(f["driver"] == "policy" for f in meas)
    with open(os.path.join(tmp_path, _route(name, seed), collect_app.ENTRIES_FILE)) as fh:
        pol = json.load(fh)["settings"]["policy"]
    assert (pol["dtype"], pol["threads"], pol["checkpoint"]) == ("bf16", 2, "vldrive-tiny")


# --- merging datasets by hard links (apps.data.merge) ----------------------------------------

def test_merge_links_routes_and_their_built_caches(dataset, cfg, spec, tmp_path):
    """The merged dataset lists every route of both sources; a frame store built on it reuses
    the source's built routes (the very same files: not decoded again) and builds only the
    route no source had built; the sources are left as they were."""
    from apps.data.frames import build_frame_store
    from apps.data.merge import merge_datasets
    a, _ = dataset
    b = tmp_path / "b"
    collect_app.collect(b, "roundabout-exit-1", routes=1, seed=2, sensor_spec=spec,
                        route_m=25.0, progress=False)
    sa = build_frame_store(str(a), cfg, progress=False)
    a_index = open(os.path.join(a, "dataset_index.txt")).read()
    a_store = open(os.path.join(sa.path, "store.json")).read()
    dest = tmp_path / "merged"
    r = merge_datasets(str(dest), [str(a), str(b)])
    routes = [_route(*HIGHWAY[:2]), _route(*JUNCTION[:2]), _route("roundabout-exit-1", 2)]
    assert r["routes"] == 3
    assert sorted(read_index(os.path.join(dest, "dataset_index.txt"))) == sorted(routes)
    sd = build_frame_store(str(dest), cfg, progress=False)
    for rp in routes[:2]:                                         # built in a: linked, kept
        key = rp.replace(os.sep, "__")
        for fn in ("front.npy", "points.npy"):
            assert os.stat(os.path.join(sd.path, key, fn)).st_ino == \
                os.stat(os.path.join(sa.path, key, fn)).st_ino, (rp, fn)
    built = os.path.join(sd.path, routes[2].replace(os.sep, "__"), "front.npy")
    assert os.path.isfile(built)
    assert not os.path.exists(os.path.join(sa.path, routes[2].replace(os.sep, "__")))
    assert open(os.path.join(a, "dataset_index.txt")).read() == a_index
    assert open(os.path.join(sa.path, "store.json")).read() == a_store   # copied, not linked
    # the merged store reads the same frames as the source's
    ia, im = sa.route_no[routes[0]], sd.route_no[routes[0]]
    xa, xm = sa.batch([(ia, 3)]), sd.batch([(im, 3)])
    for k in ("front", "sides", "waypoints", "instruction_id"):
        np.testing.assert_array_equal(xa[k], xm[k])
    # merging again is a no-op; a route that differs between sources is refused by name
    assert merge_datasets(str(dest), [str(a), str(b)])["routes"] == 3
    c = tmp_path / "c"
    collect_app.collect(c, "roundabout-exit-1", routes=1, seed=2, sensor_spec=spec,
                        route_m=20.0, progress=False)
    with pytest.raises(ValueError, match=r"route roundabout-exit-1/seed00002 differs"):
        merge_datasets(str(tmp_path / "m2"), [str(b), str(c)])
    with pytest.raises(ValueError, match="is the destination"):
        merge_datasets(str(b), [str(b)])
    with pytest.raises(ValueError, match="holds no collected route"):
        merge_datasets(str(tmp_path / "m3"), [str(tmp_path / "empty")])
