"""A tiny dataset written in LMDrive's layout (random images and points, two routes)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from vldrive.config import VLDriveConfig

N_FRAMES = 30
V = 0.2            # metres per dataset frame (2 m/s at 10 Hz)
THETA_A = 0.7      # route A drives straight along this (non-trivial) heading


def _straight(theta0):
    t = np.arange(N_FRAMES)
    return (3.0 + V * t * math.cos(theta0), -5.0 + V * t * math.sin(theta0),
            np.full(N_FRAMES, theta0))


def _left_turn():
    # CARLA yaw: a left turn DEcreases θ; positions integrate the heading (cos θ, sin θ).
    theta = -0.05 * np.arange(N_FRAMES)
    x = np.concatenate([[0.0], np.cumsum(V * np.cos(theta[:-1]))])
    y = np.concatenate([[0.0], np.cumsum(V * np.sin(theta[:-1]))])
    return x, y, theta


def _write_route(root, name, traj, cfg, seed):
    rdir = root / name
    (rdir / "rgb_full").mkdir(parents=True)
    (rdir / "lidar").mkdir()
    sn = cfg.sensors
    rng = np.random.default_rng(seed)
    gx, gy, th = traj
    meas = []
    for f in range(N_FRAMES):
        img = rng.integers(0, 256, (4 * sn.front_height, sn.front_width, 3), dtype=np.uint8)
        Image.fromarray(img).save(rdir / "rgb_full" / f"{f:04d}.jpg", quality=80)
        pts = np.stack([rng.uniform(-20, 30, 300), rng.uniform(-25, 25, 300),
                        rng.uniform(-2, 1, 300), rng.uniform(0, 1, 300)], 1)
        np.save(rdir / "lidar" / f"{f:04d}.npy", pts.astype(np.float32))
        meas.append({"gps_x": float(gx[f]), "gps_y": float(gy[f]), "theta": float(th[f]),
                     "speed": 2.0, "x_command": 0.0, "y_command": 0.0, "throttle": 0.5,
                     "steer": 0.0, "brake": 0.0})
    (rdir / "measurements_all.json").write_text(json.dumps(meas))


def _nav(route, s, e, text, bad=False):
    return json.dumps({"route_path": route, "town_id": 1, "weather_id": 0, "start_frame": s,
                       "end_frame": e, "instruction": text, "instruction_id": 38,
                       "instruction_args": [], "route_frames": N_FRAMES, "bad_case": bad})


def write_dataset(root, cfg):
    """Routes a (straight, two entries, two notices) and b (left turn, one good entry and one
    bad case) of N_FRAMES frames each, in cfg's sensor sizes, under ``root``."""
    _write_route(root, "routes/a", _straight(THETA_A), cfg, 1)
    _write_route(root, "routes/b", _left_turn(), cfg, 2)
    (root / "dataset_index.txt").write_text(f"routes/a {N_FRAMES}\nroutes/b/ {N_FRAMES}\n")
    (root / "navigation_instruction_list.txt").write_text("\n".join([
        _nav("routes/a", 0, 29, "Follow the road."),
        _nav("routes/a", 4, 12, "Keep going."),
        _nav("routes/b", 0, 29, "Turn left at the intersection."),
        _nav("routes/b", 2, 9, "A bad clip.", bad=True),
    ]) + "\n")
    (root / "notice_instruction_list.json").write_text(json.dumps({
        "routes/a": [{"frame_id": 10, "instruction_id": 50, "instruction_args": []},
                     {"frame_id": 7, "instruction_id": 51, "instruction_args": [],
                      "instruction": "Mind the bike."}],
    }))
    return root


# Shared fixtures: a test module imports them (`from dataset_helpers import cfg, root`)


@pytest.fixture(scope="module")
def cfg():
    return VLDriveConfig.from_name("vldrive-tiny")


@pytest.fixture(scope="module")
def root(tmp_path_factory, cfg):
    return write_dataset(tmp_path_factory.mktemp("lmdrive"), cfg)
