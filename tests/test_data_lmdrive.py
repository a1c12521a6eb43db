"""LMDriveClipDataset on a tiny dataset written in LMDrive's layout."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from wire import instructions
from apps.data.lmdrive import (LMDriveClipDataset, ego_targets, read_measurements,
                                  split_rgb_full)
from vldrive.encoder import LMDriveEncoder

from dataset_helpers import (N_FRAMES, THETA_A, V, _left_turn, _straight,  # noqa: E402,F401
                             cfg, root)


def test_clip_count_and_bad_case(root, cfg):
    assert len(LMDriveClipDataset(root, cfg)) == 3
    ds = LMDriveClipDataset(root, cfg, skip_bad_cases=False)
    assert len(ds) == 4 and ds.clip_frames(3) == [3, 5, 7, 9]
    assert [LMDriveClipDataset(root, cfg)[i]["instruction"] for i in (0, 2)] == \
        ["Follow the road.", "Turn left at the intersection."]


def test_subsampling_and_end_labels(root, cfg):
    ds = LMDriveClipDataset(root, cfg)
    assert ds.clip_frames(0) == list(range(1, 30, 2))          # ends at end_frame, stride 2
    assert ds.clip_frames(1) == [4, 6, 8, 10, 12]
    short = LMDriveClipDataset(root, cfg, max_frames=8)
    assert short.clip_frames(0) == list(range(15, 30, 2))      # the last 8 frames
    item = short[0]
    assert item["frame_ids"].tolist() == list(range(15, 30, 2))
    assert item["end_labels"].dtype == torch.int64
    assert item["end_labels"].tolist() == [0] * 7 + [1]
    assert item["waypoints"].shape == (8, 5, 2) and item["waypoints"].dtype == torch.float32
    # a target is valid iff its future frame f + 5k is within the route (frame <= 29)
    fut = item["frame_ids"][:, None] + 5 * torch.arange(1, 6)
    assert torch.equal(item["waypoint_valid"], fut <= 29)
    assert item["waypoint_valid"][0].tolist() == [True, True, False, False, False]   # frame 15
    assert not item["frame_valid"].any()
    assert LMDriveClipDataset(root, cfg)[0]["frame_valid"].tolist() == [True, True] + [False] * 13


def test_straight_waypoints_forward_is_minus_y(root, cfg):
    item = LMDriveClipDataset(root, cfg, max_frames=40)[0]
    wp, ok = item["waypoints"], item["waypoint_valid"]
    expected_y = -V * 5 * torch.arange(1, 6, dtype=torch.float32)
    assert ok.sum() > 20
    for t, k in torch.nonzero(ok).tolist():
        assert abs(float(wp[t, k, 0])) < 1e-4
        assert abs(float(wp[t, k, 1] - expected_y[k])) < 1e-4
    # clamped targets stop at the route's last position: frame 27 → all at frame 29
    assert torch.allclose(wp[-2], torch.tensor([[0.0, -2 * V]] * 5), atol=1e-4)
    # clamped: the last frame (29) has every future at 29 → all zeros
    assert torch.allclose(wp[-1], torch.zeros(5, 2), atol=1e-5)


def test_hand_built_targets():
    # at the origin facing +x (θ = 0); CARLA's +y is the vehicle's right
    gx = np.array([0.0] + [0.0] * 4 + [2.0] + [0.0] * 4 + [1.0] + [0] * 15, dtype=float)
    gy = np.array([0.0] * 5 + [0.0] + [0.0] * 4 + [-1.0] + [0] * 15, dtype=float)
    th = np.zeros(len(gx))
    wp, valid = ego_targets(gx, gy, th, 0, len(gx))
    assert valid.all()
    assert np.allclose(wp[0], [0.0, -2.0])        # 2 m straight ahead
    assert np.allclose(wp[1], [-1.0, -1.0])       # 1 m ahead, 1 m to the left
    # facing +y (θ = π/2): world +y is ahead, world +x is to the vehicle's left
    th = np.full(len(gx), math.pi / 2)
    wp, _ = ego_targets(gx, gy, th, 0, len(gx))
    assert np.allclose(wp[0], [-2.0, 0.0], atol=1e-6)
    assert np.allclose(wp[1], [-1.0, 1.0], atol=1e-6)   # behind-left
    # clamping past the route's end
    wp, valid = ego_targets(gx, gy, th, 0, 11)
    assert valid.tolist() == [True, True, False, False, False]
    assert np.allclose(wp[2:], wp[1])


def test_left_turn_sign(root, cfg):
    item = LMDriveClipDataset(root, cfg)[2]                      # route b
    wp, ok = item["waypoints"], item["frame_valid"]
    assert ok.any()
    for t in torch.nonzero(ok).flatten().tolist():
        assert (wp[t, :, 0] < 0).all()                           # left of the ego
        assert (wp[t, :, 1] < 0).all()                           # still ahead
        assert (wp[t, 1:, 0] < wp[t, :-1, 0]).all()              # curving further left
    assert ok.sum() == 2
    # a right turn (mirror image) gives x > 0
    x, y, th = _left_turn()
    wp, _ = ego_targets(x, -y, -th, 0, N_FRAMES)
    assert (wp[:, 0] > 0).all() and (wp[:, 1] < 0).all()


def test_notices_mapped_to_clip_frames(root, cfg):
    ds = LMDriveClipDataset(root, cfg)
    # clip 0 frames 1,3,..: notice at 7 → frame 7 (index 3); at 10 → before frame 11 (index 5)
    assert ds[0]["notices"] == [(3, "Mind the bike."), (5, instructions.render(50, paraphrase=0))]
    assert ds[1]["notices"] == [(2, "Mind the bike."), (3, instructions.render(50, paraphrase=0))]
    assert ds[2]["notices"] == []


def test_inputs_match_encoder(root, cfg):
    ds = LMDriveClipDataset(root, cfg)
    item = ds[1]
    inp, T = item["inputs"], 5
    e = cfg.encoder
    assert inp["rgb_front"].shape == (T, 3, e.front_size, e.front_size)
    for v in ("left", "right", "rear", "center"):
        assert inp[f"rgb_{v}"].shape == (T, 3, e.side_size, e.side_size)
    assert inp["lidar"].shape[0] == T and inp["lidar"].shape[2] == 4
    assert inp["num_points"].shape == (T, 1) and inp["velocity"].shape == (T, 1)
    assert torch.allclose(inp["velocity"], torch.full((T, 1), 2.0))
    torch.manual_seed(0)
    enc = LMDriveEncoder(e).eval()
    with torch.no_grad():
        out = enc({k: v[:1] for k, v in inp.items()})
    assert out.shape[0] == 1 and out.shape[-1] == e.d_model and torch.isfinite(out).all()
    # deterministic
    again = ds[1]["inputs"]
    for k in inp:
        assert torch.equal(inp[k], again[k])


def test_split_rgb_full_sizes(cfg):
    sn = cfg.sensors
    im = Image.new("RGB", (sn.front_width, 4 * sn.front_height))
    views = split_rgb_full(im, cfg)
    assert views["front"].shape == (sn.front_height, sn.front_width, 3)
    assert views["rear"].shape == (sn.side_height, sn.side_width, 3)
    with pytest.raises(ValueError, match="rgb_full"):
        split_rgb_full(Image.new("RGB", (10, 10)), cfg)


def test_malformed_json_line_names_file_and_line(root, cfg, tmp_path):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    nav = bad / "navigation_instruction_list.txt"
    lines = nav.read_text().splitlines()
    lines.insert(2, '{"route_path": "routes/a", "start_frame": 0,')
    nav.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"navigation_instruction_list\.txt:3: invalid JSON"):
        LMDriveClipDataset(bad, cfg)
    (bad / "dataset_index.txt").write_text("routes/a 30\nroutes/b\n")
    with pytest.raises(ValueError, match=r"dataset_index\.txt:2"):
        LMDriveClipDataset(bad, cfg)


def test_measurements_list_and_column_forms(tmp_path):
    rows = [{"gps_x": float(i), "gps_y": 0.0, "theta": 0.1, "speed": 1.0} for i in range(3)]
    (tmp_path / "list.json").write_text(json.dumps(rows))
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    (tmp_path / "cols.json").write_text(json.dumps(cols))
    a, b = read_measurements(tmp_path / "list.json"), read_measurements(tmp_path / "cols.json")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    (tmp_path / "bad.json").write_text(json.dumps(rows[:1] + [{"gps_x": 1.0}]))
    with pytest.raises(ValueError, match=r"bad\.json: frame 1: missing key"):
        read_measurements(tmp_path / "bad.json")
