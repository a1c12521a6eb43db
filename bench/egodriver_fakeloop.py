"""The shipped model (checkpoints/vldrive-mini, fp32) driven through AlpaSim's egodriver
contract by carla-driver-interface's CARLA-free runtime (testing.FakeLoop: a straight two-lane
road, pinhole cameras rendered from geometry, the ego following the returned plan exactly),
over real gRPC against an in-process server. Writes bench/results/egodriver_fakeloop.md.

    python bench/egodriver_fakeloop.py [--steps 200]

tests/test_egodriver.py runs `run` too (the done-criterion: >= 200 steps without an error).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHECKPOINT = os.path.join(ROOT, "checkpoints", "vldrive-mini")
RESULT = os.path.join(ROOT, "bench", "results", "egodriver_fakeloop.md")


def rig(scale: int = 2):
    """LMDrive's four cameras (front at 1.3 m / 2.3 m up, the others yawed ±60° and 180°,
    100° FOV) at `scale` times the model's native size (2: the server's resize is exercised;
    1: cheaper rendering, what the test uses)."""
    from carla_driver_interface.testing import FakeCamera
    fw, fh, sw, sh = 400 * scale, 300 * scale, 200 * scale, 150 * scale
    return [FakeCamera("camera_front", fw, fh, 100.0, x=1.3, z=2.3),
            FakeCamera("camera_left", sw, sh, 100.0, x=1.3, z=2.3, yaw_left_deg=60.0),
            FakeCamera("camera_right", sw, sh, 100.0, x=1.3, z=2.3, yaw_left_deg=-60.0),
            FakeCamera("camera_rear", sw, sh, 100.0, x=-1.3, z=2.3, yaw_left_deg=180.0)]


def run(steps: int = 200, initial_speed_mps: float = 5.0, scale: int = 2) -> dict:
    from carla_driver_interface.testing import FakeLoop

    from service.engine import Engine
    from service.grpc_server import build_server
    from service.metrics import Metrics
    from service.settings import ServerSettings
    from vldrive.checkpoint import load_checkpoint

    s = ServerSettings(checkpoint=CHECKPOINT, dtype="fp32", warmup=False, workers=1).validate()
    model, tok = load_checkpoint(CHECKPOINT, dtype="fp32")
    eng = Engine(model, tok, s, Metrics()).start()
    server, port, _ = build_server(eng, "127.0.0.1:0")
    server.start()
    try:
        t0 = time.monotonic()
        with FakeLoop(f"127.0.0.1:{port}", rig(scale), initial_speed_mps=initial_speed_mps) as loop:
            res = loop.run(steps)
        wall = time.monotonic() - t0
    finally:
        server.stop(0)
        eng.stop()
    lat = [float(v) for v in res.lateral_offsets_m]
    return {"steps": res.steps, "wall_s": wall, "lateral": lat,
            "speeds": [float(v) for v in res.speeds_mps],
            "terminated": res.terminated_by_policy}


def report(r: dict) -> str:
    lat, sp = r["lateral"], r["speeds"]
    absl = [abs(v) for v in lat]
    rows = "\n".join(f"| {k} | {k * 0.1:.1f} | {lat[k]:+.3f} | {sp[k]:.2f} |"
                     for k in range(0, len(lat), 20))
    return f"""# Egodriver FakeLoop: the shipped model through AlpaSim's contract

`python bench/egodriver_fakeloop.py` — checkpoints/vldrive-mini (fp32), served over real gRPC
(`egodriver.EgodriverService`), driven by carla-driver-interface 2.3.1's `testing.FakeLoop`:
a straight two-lane road, four pinhole cameras in LMDrive's rig (at twice the model's native sizes) rendered from geometry (grey
road, white markings, sky), 10 Hz, the ego following the returned plan exactly, start 5 m/s
in the centre of its lane. No LiDAR (the contract has none: the model's no-points path). The
instruction is the route's: "Keep going straight for 90 meters." (wire.navigation).

- steps: {r['steps']} without an error ({r['wall_s']:.1f} s wall on this 2-core machine,
  shared with other jobs; policy terminated: {r['terminated']})
- lateral offset (m, + = left of the lane centre): final {lat[-1]:+.3f}, mean |·|
  {statistics.fmean(absl):.3f}, max |·| {max(absl):.3f}; the lane is 3.5 m wide, so it leaves
  its lane beyond ±1.75 m
- speed (m/s): mean {statistics.fmean(sp):.2f}, final {sp[-1]:.2f}

| step | t (s) | lateral (m) | speed (m/s) |
|---|---|---|---|
{rows}

Domain shift: the model was trained on our highway-env simulator's camera images; FakeLoop's
flat-shaded road (no vehicles, different colours, horizon, field of view and mounting) is
out of its training distribution, so these offsets measure the contract and the frame
conversion end to end, not the model's lane keeping in its own domain
(bench/results/closed_loop.md).
"""


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    a = ap.parse_args(argv)
    r = run(a.steps)
    text = report(r)
    with open(RESULT, "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    sys.path.insert(0, ROOT)
    main()
