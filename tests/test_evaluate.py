"""`vldrive eval` (vldrive/evaluate.py): held-out seeds, split lengths (the long split's
extended routes), the junction outcome read off driven trajectories, the suite against the
in-process server on a random-weight vldrive-tiny checkpoint, and the command line."""
import importlib
import json
import math
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from sim.drive import VehicleSim, drive_expert
from sim.scenarios import DEFAULT_ROUTE_M, EXTENDABLE, make_scenario
from apps import evaluate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    import torch

    from vldrive.checkpoint import save_checkpoint
    from vldrive.config import VLDriveConfig
    from vldrive.model import VLDrive
    from vldrive.tokenizer import default_tokenizer
    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("ckpt") / "vldrive-tiny"
    save_checkpoint(VLDrive(VLDriveConfig.from_name("vldrive-tiny")).eval(), d,
                    default_tokenizer())
    return str(d)


def _cli_main():
    """apps.cli.main, with stand-ins for sibling subcommand modules that do not import
    (they are written concurrently; eval does not need them)."""
    for name in ("apps.data.collect", "apps.train"):
        try:
            importlib.import_module(name)
        except Exception:
            stub = types.ModuleType(name)
            stub.add_arguments = lambda p: None
            stub.run = lambda args: 0
            sys.modules[name] = stub
    from apps.cli import main
    return main


# --- seeds and splits ------------------------------------------------------------------------

def test_route_seeds_are_held_out():
    s0 = evaluate.route_seeds(0, 4)
    assert s0 == [100000, 100001, 100002, 100003] and min(s0) > 9999   # training: 0 … 9999
    assert evaluate.route_seeds(2, 3) == [102000, 102001, 102002]
    assert not set(evaluate.route_seeds(1, 1000)) & set(evaluate.route_seeds(0, 1000))
    with pytest.raises(ValueError, match="routes"):
        evaluate.route_seeds(0, 1001)
    pairs = evaluate.split_routes(evaluate.SPLITS["tiny"])
    assert len(pairs) == 16 and len(evaluate.split_routes(evaluate.SPLITS["short"])) == 18
    assert len(evaluate.split_routes(evaluate.SPLITS["long"])) == 8
    assert evaluate.split_routes(evaluate.SPLITS["long"], routes=1, scenarios="racetrack") == [
        ("racetrack-follow", 100000)]


def test_long_split_routes_are_long_and_the_expert_completes_one():
    sp = evaluate.SPLITS["long"]
    lengths = evaluate.verify_split_lengths(sp, evaluate.split_routes(sp, routes=1))
    assert set(lengths) == set(EXTENDABLE)
    assert all(500.0 < L <= 600.0 for v in lengths.values() for L in v), lengths
    # a scenario that cannot be extended is named
    with pytest.raises(ValueError, match="intersection-left seed 100000.*cannot be extended"):
        evaluate.verify_split_lengths(sp, [("intersection-left", 100000)])
    # the expert drives a whole long highway route (≈ 500 ticks at 12 m/s)
    sim = VehicleSim("highway-follow", 100000, None, route_m=sp.route_m)
    assert sim.route.length > 500.0
    drive_expert(sim, None, controller=None)
    r = sim.result()
    assert r.reason == "completed" and r.rc == 100.0 and r.collisions == 0, r.to_dict()


def test_extended_scenarios_keep_the_default_and_loop_the_racetrack():
    for name in EXTENDABLE:
        d = make_scenario(name, 3)
        assert 200.0 < d.route.length <= DEFAULT_ROUTE_M and "route_m" not in d.info
        assert make_scenario(name, 3, route_m=100.0).route.length == pytest.approx(100.0, abs=2.5)
        long = make_scenario(name, 3, route_m=600.0)
        assert 590.0 <= long.route.length <= 600.0 and long.info["route_m"] == 600.0
        steps = np.diff(long.route.s)
        assert np.all(steps < 1.05)                      # no jump at a lane joint / the lap
        assert long.misleading[-1].s1 == pytest.approx(long.route.length, abs=1.0)
        assert all(e.s < long.route.length for e in long.events)
    # the racetrack laps: the end comes back past the start (a 348 / 382 m lap)
    rt = make_scenario("racetrack-follow", 3, route_m=600.0)
    p = rt.route.points
    assert np.min(np.linalg.norm(p[300:] - p[0], axis=1)) < 1.5
    # highway traffic scales with the route; other scenarios only truncate
    hw = make_scenario("highway-follow", 3, route_m=600.0)
    assert len(hw.env.road.vehicles) > len(make_scenario("highway-follow", 3).env.road.vehicles)
    assert make_scenario("roundabout-exit-3", 3, route_m=600.0).route.length < 210.0
    assert make_scenario("highway-lane-left", 3, route_m=600.0).route.length < 221.0


# --- junction outcome ------------------------------------------------------------------------

def _expert_drive(name, seed=100000):
    sim = VehicleSim(name, seed, None)
    drive_expert(sim, None, controller=None)
    assert sim.result().reason == "completed"
    return sim


def test_turn_classifier_on_the_experts_drives():
    positions = {}
    for direction in ("left", "straight", "right"):
        sim = _expert_drive(f"intersection-{direction}")
        j = evaluate.junction_outcome(sim)
        assert j == {"kind": "turn", "instructed": direction, "taken": direction, "match": True}
        positions[direction] = [(h.x, h.y) for h in sim.history]
        # stopped before the junction: it never cleared it
        s_j = sim.sc.info["s_junction"]
        before = [(h.x, h.y) for h in sim.history if h.s < s_j - 5.0]
        assert len(before) > 10 and evaluate.classify_turn(sim.sc, before) == "none"
        assert evaluate.junction_outcome(sim, before)["match"] is False
        # still inside the junction at the end
        inside = [(h.x, h.y) for h in sim.history if h.s < s_j + 6.0]
        assert evaluate.classify_turn(sim.sc, inside) == "none"
    # the same junction geometry: a left drive on the right-turn route is a mismatch
    sc = make_scenario("intersection-right", 100000)
    assert evaluate.classify_turn(sc, positions["left"]) == "left"
    assert evaluate.classify_turn(sc, positions["straight"]) == "straight"
    # a trajectory that stops short (the model standing still) never clears it either
    assert evaluate.classify_turn(sc, [tuple(sc.route.points[0])] * 50) == "none"


def test_exit_classifier_on_the_experts_drives():
    sim = _expert_drive("roundabout-exit-1")
    assert evaluate.junction_outcome(sim) == {"kind": "exit", "instructed": 1, "taken": 1,
                                       "match": True}
    sc3 = make_scenario("roundabout-exit-3", 100000)
    sc2 = make_scenario("roundabout-exit-2", 100000)
    # the exit-3 route's own polyline leaves by exit 3, exit-2's by exit 2
    assert evaluate.classify_exit(sc3, sc3.route.points) == 3
    assert evaluate.classify_exit(sc2, sc2.route.points) == 2
    assert evaluate.classify_exit(sc3, sim.sc.route.points) == 1
    ring = int(np.argmax(np.linalg.norm(sc3.route.points, axis=1) < 26.0))
    assert evaluate.classify_exit(sc3, sc3.route.points[:ring + 20]) is None     # still on the ring
    assert evaluate.classify_exit(sc3, sc3.route.points[:10]) is None            # never entered


# --- the suite against the in-process server -------------------------------------------------

def test_evaluate_one_route_in_process(tiny_checkpoint, tmp_path):
    r = evaluate.evaluate(checkpoint=tiny_checkpoint, split="tiny", routes=1, max_steps=15,
                   scenarios=["intersection-left"], report_dir=tmp_path, progress=False)
    assert set(r) == {"tiny", "meta"}
    t = r["tiny"]
    assert {"expert", "model", "floor", "model_ds_over_expert", "length_m"} <= set(t)
    for d in ("expert", "model", "floor"):
        m = t[d]
        for k in ("ds", "rc", "is", "off_lane_pct", "wall_s_per_route"):
            assert isinstance(m[k], float) and math.isfinite(m[k]), (d, k)
        for k in ("routes", "completed", "collisions", "turn_routes", "exit_routes", "errors"):
            assert isinstance(m[k], int), (d, k)
        assert m["routes"] == 1 and m["turn_routes"] == 1 and m["exit_routes"] == 0
        assert m["errors"] == 0 and 0.0 <= m["rc"] <= 100.0 and 0.0 <= m["is"] <= 1.0
        assert m["turn_match"] == 0.0 and m["exit_match"] is None   # 15 ticks: no junction yet
        assert set(m["by_scenario"]) == {"intersection-left"}
    assert t["model"]["server_ms_per_step"] > 0 and "server_ms_per_step" not in t["expert"]
    fired = t["model"]
    assert 0 <= fired["end_fired_mid_manoeuvre"] <= fired["end_fired"]
    assert 0 <= fired["end_fired_near_end"] <= fired["end_fired"]
    assert isinstance(t["model_ds_over_expert"], float)
    assert 70.0 < t["length_m"][0] < 150.0
    meta = r["meta"]
    assert meta["checkpoint"] == tiny_checkpoint and meta["seed"] == 0
    assert meta["model"]["preset"] == "vldrive-tiny" and meta["wall_s"] > 0
    assert meta["threads"] == evaluate.DEFAULT_THREADS
    json.dumps(r)
    # report dir: one subdir per split/driver with the route's PNG and report.json
    for d in ("expert", "model", "floor"):
        rep = json.loads((tmp_path / "tiny" / d / "report.json").read_text())
        assert rep["routes"][0]["junction"]["taken"] == "none"
        assert rep["routes"][0]["instructions_mode"] == ("empty" if d == "floor" else "normal")
        if d != "expert":   # every firing with its place on the route
            at = rep["routes"][0]["end_fired_at"]
            assert len(at) == rep["routes"][0]["end_fired"]
            assert all({"step", "s", "to_end_m", "mid_manoeuvre"} == set(f) for f in at)
        assert (tmp_path / "tiny" / d / "intersection-left_seed100000.png").stat().st_size > 0
    assert json.loads((tmp_path / "eval.json").read_text())["tiny"]["model"]["routes"] == 1
    table = evaluate.format_table(r)
    for row in ("expert (ceiling)", "model", "floor (no instruction)", "model DS / expert DS",
                "turn"):
        assert row in table


def test_cli_eval_json_over_rest(tiny_checkpoint, capsys):
    main = _cli_main()
    rc = main(["eval", "--checkpoint", tiny_checkpoint, "--transport", "rest", "--routes", "1",
               "--max-steps", "4", "--scenarios", "roundabout-exit-1", "--no-floor",
               "--no-expert", "--json"])
    out = capsys.readouterr()
    assert rc == 0, out.err
    doc = json.loads(out.out)                          # stdout is only the JSON object
    assert set(doc) == {"tiny", "meta"} and set(doc["tiny"]) >= {"model"}
    assert "expert" not in doc["tiny"] and "floor" not in doc["tiny"]
    m = doc["tiny"]["model"]
    assert m["routes"] == 1 and m["exit_routes"] == 1 and m["exit_match"] == 0.0
    assert doc["meta"]["transport"] == "rest" and doc["tiny"]["model_ds_over_expert"] is None
    assert "[eval" in out.err                          # progress on stderr


def test_cli_missing_checkpoint_exits_2(tmp_path, monkeypatch, capsys):
    main = _cli_main()
    monkeypatch.setenv("VLDRIVE_DEFAULT_CHECKPOINT", str(tmp_path / "none"))
    assert main(["eval", "--json"]) == 2
    err = capsys.readouterr().err
    assert "make model" in err and "--checkpoint" in err
    assert main(["eval", "--checkpoint", str(tmp_path / "nope")]) == 2
    assert "make model" in capsys.readouterr().err
    # the expert alone needs no checkpoint
    with pytest.raises(ValueError, match="nothing to drive"):
        evaluate.evaluate(model=False, expert=False)


def test_evaluate_imports_without_torch():
    code = ("import sys, apps.evaluate, apps.cli\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n"
            "assert 'sim.drive' not in sys.modules\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr


# --- vldrive drive: the expert-controller driver ---------------------------------------------

def test_expert_controller_drives_through_the_model_cores_controller():
    """drive_expert with vldrive.control.Controller: every tick's controls are what a fresh
    controller makes of the expert's waypoints at that tick's speed (not the expert's own)."""
    from vldrive.control import Controller
    sim = VehicleSim("intersection-left", 100000, None)
    drive_expert(sim, 60, controller=Controller())
    assert sim.result().reason == "max_steps" and len(sim.history) == 60
    replay = Controller()
    for h in sim.history:
        c = replay.step(h.expert_waypoints, max(h.speed, 0.0))
        assert (h.steer, h.throttle, h.brake) == (float(np.clip(c.steer, -1, 1)),
                                                  float(np.clip(c.throttle, 0, 1)), c.brake)
    own = VehicleSim("intersection-left", 100000, None)
    drive_expert(own, 60)
    assert [h.steer for h in own.history] != [h.steer for h in sim.history]


def test_cli_drive_expert_controller(tmp_path, capsys):
    """`vldrive drive --driver expert-controller`: no server, no checkpoint; the routes the
    run loop drives with the model core's controller, as run_routes does with it."""
    from vldrive.control import Controller

    from sim.drive import run_routes
    main = _cli_main()
    rc = main(["drive", "--driver", "expert-controller", "--scenario", "intersection-left",
               "--routes", "2", "--seed", "7", "--max-steps", "40", "--no-progress",
               "--report", str(tmp_path)])
    out = capsys.readouterr()
    assert rc == 0, out.err
    assert "intersection-left" in out.out and "overall" in out.out
    doc = json.loads((tmp_path / "report.json").read_text())
    assert doc["driver"] == "expert-controller" and doc["meta"]["seed"] == 7
    assert [r["driver"] for r in doc["routes"]] == ["expert-controller"] * 2
    assert [r["seed"] for r in doc["routes"]] == [7, 8]
    want = run_routes(None, ["intersection-left"], routes=2, seed=7, driver="expert-controller",
                      max_steps=40, progress=False, controller_factory=Controller)
    got = [{k: r[k] for k in ("rc", "ds", "steps", "reason")} for r in doc["routes"]]
    assert got == [{k: r.to_dict()[k] for k in ("rc", "ds", "steps", "reason")}
                   for r in want.results]
    # the torch-free vldrive-sim has no such driver; --driver model still needs a server
    from sim.cli import build_parser
    with pytest.raises(SystemExit):
        build_parser().parse_args(["drive", "--driver", "expert-controller"])
    assert main(["drive", "--driver", "model", "--scenario", "intersection-left"]) == 2
    assert "--url" in capsys.readouterr().err


def test_evaluate_misleading_mode_is_its_own_row(tiny_checkpoint, tmp_path):
    # LMDrive's misleading-instruction mode: the same model, impossible instructions injected
    r = evaluate.evaluate(checkpoint=tiny_checkpoint, split="tiny", routes=1, max_steps=40,
                          scenarios=["intersection-left"], report_dir=tmp_path, progress=False,
                          expert=False, floor=False, misleading=True)
    t = r["tiny"]
    assert set(t) >= {"model", "misleading"} and "floor" not in t
    assert r["meta"]["drivers"] == ["model", "misleading"]
    assert t["model"]["misleading_said"] == 0
    assert isinstance(t["misleading"]["misleading_said"], int)
    rep = json.loads((tmp_path / "tiny" / "misleading" / "report.json").read_text())
    route = rep["routes"][0]
    assert route["instructions_mode"] == "misleading"
    said = [x for x in route["spoken"] if x["kind"] == "misleading"]
    assert len(said) == route["misleading_said"] == t["misleading"]["misleading_said"]
    assert "turn_match" in t["misleading"] and t["misleading"]["turn_routes"] == 1
    assert "model, misleading instr." in evaluate.format_table(r)
