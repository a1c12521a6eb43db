"""Frame store: every dataset frame decoded once into the encoder's inputs, compactly on disk.

Training reads each frame many times (encoder pre-training samples random frames every epoch,
the feature cache encodes each once more). Decoding a frame — JPEG of four stacked views,
resizes, crops, LiDAR filtering — costs more than a small encoder's forward, so it happens
once, through the *serving* codec (`vldrive.sensors.SensorCodec`), and the result is stored:

* per route ``<store>/<route_key>/``: ``front.npy`` (n, F, F, 3) uint8 and ``sides.npy``
  (n, 4, S, S, 3) uint8 (left, right, rear, center) — the codec's crops *before* ImageNet
  normalisation (which is a per-value table, applied exactly at load: :func:`to_encoder_inputs`);
  ``points.npy`` (P, 4) float16 and ``offsets.npy`` (n + 1,) int64 — the codec's filtered LiDAR,
  only the points inside the encoder's BEV range (the pillar net drops the others anyway);
  ``speed.npy`` (n,) float32; ``waypoints.npy`` (n, K, 2) float32 targets and
  ``waypoint_valid.npy`` (n, K) bool (``apps.data.lmdrive.frame_targets``);
  ``instruction_id.npy`` (n,) int64 — the navigation instruction in force at each frame
  (−1 where none), the command of encoder pre-training; ``lane.npy`` (n, 2) float32 — the
  ego's [lateral offset (m), heading error (rad)] against the route, the encoder's auxiliary
  target, NaN where the dataset does not record it (LMDrive's own data);
  ``meta.json`` with the key below.
* ``<store>/store.json``: the routes, in dataset order, and the key.

The key hashes what decoding depends on (the sensor and encoder input settings): a store built
for another config is rebuilt, a route already built with the same key is reused, so adding
routes to a dataset and rebuilding only decodes the new ones.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass

import numpy as np
import torch

from vldrive.config import VLDriveConfig

from . import lmdrive

__all__ = ["FrameStore", "build_frame_store", "store_key", "to_encoder_inputs"]

_VERSION = 2                      # 2: lane.npy
SIDE_VIEWS = ("left", "right", "rear", "center")


def store_key(cfg: VLDriveConfig) -> str:
    e = cfg.encoder
    d = {"v": _VERSION, "sensors": cfg.to_dict()["sensors"], "front": e.front_size,
         "side": e.side_size, "x": list(e.lidar_x_range), "y": list(e.lidar_y_range),
         "max_points": e.max_points, "k": cfg.heads.num_waypoints}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _route_key(route: str) -> str:
    return route.replace(os.sep, "__")


def _nav_ids(entries: list[dict], route: str, n: int) -> np.ndarray:
    """Per frame: the instruction id of the latest navigation entry started at or before it."""
    ids = np.full(n, -1, dtype=np.int64)
    for e in sorted((e for e in entries if lmdrive._norm(e["route_path"]) == route),
                    key=lambda e: e["start_frame"]):
        iid = e.get("instruction_id")
        iid = int(iid) if isinstance(iid, (int, float)) and not isinstance(iid, bool) else -1
        ids[int(e["start_frame"]):int(e["end_frame"]) + 1] = iid
    return ids


def _build_route(root: str, route: str, route_no: int, n: int, entries: list[dict],
                 cfg: VLDriveConfig, out_dir: str, key: str, targets: str) -> None:
    from PIL import Image

    from vldrive.sensors import FrameInput, SensorCodec, raw_image
    codec = SensorCodec(cfg)
    rdir = os.path.join(root, route)
    m = lmdrive.read_measurements(os.path.join(rdir, "measurements_all.json"))
    if len(m["theta"]) < n:
        raise ValueError(f"{rdir}/measurements_all.json: {len(m['theta'])} frames, "
                         f"dataset_index.txt says {n}")
    e, k = cfg.encoder, cfg.heads.num_waypoints
    F_, S = e.front_size, e.side_size
    front = np.empty((n, F_, F_, 3), np.uint8)
    sides = np.empty((n, 4, S, S, 3), np.uint8)
    pts_all, offsets = [], [0]
    wps = np.empty((n, k, 2), np.float32)
    valid = np.empty((n, k), bool)
    for f in range(n):
        img_path = os.path.join(rdir, "rgb_full", f"{f:04d}.jpg")
        lidar_path = os.path.join(rdir, "lidar", f"{f:04d}.npy")
        with Image.open(img_path) as im:
            views = lmdrive.split_rgb_full(im, cfg, img_path)
        pts = np.load(lidar_path)
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise ValueError(f"{lidar_path}: expected N x 4 points, got shape {pts.shape}")
        fr = FrameInput(cameras={v: raw_image(a) for v, a in views.items()},
                        lidar=np.ascontiguousarray(pts, dtype="<f4").tobytes(),
                        speed=max(float(m["speed"][f]), 0.0))
        try:   # the same decode (and LiDAR subsampling seed) as LMDriveClipDataset
            c = codec.decode_crops(fr, seed=route_no * 100003 + f)
        except Exception as ex:
            raise ValueError(f"{img_path} / {lidar_path}: {ex}") from None
        front[f] = c["rgb_front"]
        for j, v in enumerate(SIDE_VIEWS):
            sides[f, j] = c[f"rgb_{v}"]
        p = c["lidar"]
        inr = ((p[:, 0] >= e.lidar_x_range[0]) & (p[:, 0] < e.lidar_x_range[1])
               & (p[:, 1] >= e.lidar_y_range[0]) & (p[:, 1] < e.lidar_y_range[1]))
        pts_all.append(p[inr].astype(np.float16))
        offsets.append(offsets[-1] + int(inr.sum()))
        wps[f], valid[f] = lmdrive.frame_targets(m, f, n, k, targets)
    tmp = out_dir + ".tmp"
    os.makedirs(tmp, exist_ok=True)
    arrays = {"front": front, "sides": sides, "speed": np.maximum(m["speed"][:n], 0.0).astype(np.float32),
              "points": (np.concatenate(pts_all) if pts_all else np.zeros((0, 4), np.float16)),
              "offsets": np.asarray(offsets, np.int64), "waypoints": wps,
              "waypoint_valid": valid, "instruction_id": _nav_ids(entries, route, n),
              "lane": (m["lane"][:n] if "lane" in m
                       else np.full((n, 2), np.nan, np.float32))}
    for name, a in arrays.items():
        np.save(os.path.join(tmp, f"{name}.npy"), a)
    with open(os.path.join(tmp, "meta.json"), "w") as f:
        json.dump({"key": key, "route": route, "n_frames": n, "targets": targets}, f)
    if os.path.isdir(out_dir):
        import shutil
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)


def _worker(args):
    _build_route(*args)
    return args[1]


def build_frame_store(root: str, cfg: VLDriveConfig, out: str | None = None, workers: int = 1,
                      targets: str = "auto", progress: bool = True) -> "FrameStore":
    """Decode every frame of the dataset at ``root`` (LMDrive layout) once; reuse routes already
    built with the same key. Returns the opened store."""
    out = out or os.path.join(root, ".vldrive", f"frames-{store_key(cfg)}")
    key = store_key(cfg)
    index = lmdrive.read_index(os.path.join(root, "dataset_index.txt"))
    entries = lmdrive.read_navigation(os.path.join(root, "navigation_instruction_list.txt"))
    os.makedirs(out, exist_ok=True)
    jobs = []
    for no, (route, n) in enumerate(index.items()):
        rdir = os.path.join(out, _route_key(route))
        meta = os.path.join(rdir, "meta.json")
        if os.path.isfile(meta):
            with open(meta) as f:
                mm = json.load(f)
            if mm.get("key") == key and mm.get("n_frames") == n and mm.get("targets") == targets:
                continue
        jobs.append((root, route, no, n, entries, cfg, rdir, key, targets))
    if jobs:
        it = None
        if workers > 1:
            import multiprocessing as mp
            pool = mp.get_context("spawn").Pool(workers, initializer=_single_thread)
            it = pool.imap_unordered(_worker, jobs)
        else:
            it = map(_worker, jobs)
        try:
            from tqdm import tqdm
            it = tqdm(it, total=len(jobs), desc="frame store", unit="route", disable=not progress)
        except ImportError:
            pass
        for _ in it:
            pass
        if workers > 1:
            pool.close()
            pool.join()
    with open(os.path.join(out, "store.json"), "w") as f:
        json.dump({"key": key, "routes": list(index), "targets": targets}, f, indent=1)
    return FrameStore(out)


def _single_thread():
    torch.set_num_threads(1)


@dataclass
class _Route:
    name: str
    front: np.ndarray
    sides: np.ndarray
    points: np.ndarray
    offsets: np.ndarray
    speed: np.ndarray
    waypoints: np.ndarray
    waypoint_valid: np.ndarray
    instruction_id: np.ndarray
    lane: np.ndarray

    @property
    def n(self) -> int:
        return int(self.speed.shape[0])


class FrameStore:
    """An opened store (memory-mapped). ``routes[i]`` per route; ``frames`` is the flat list of
    (route number, frame) pairs; :meth:`batch` gathers encoder inputs for a list of them."""

    def __init__(self, path: str):
        with open(os.path.join(path, "store.json")) as f:
            meta = json.load(f)
        self.path, self.key = path, meta["key"]
        self.routes: list[_Route] = []
        for route in meta["routes"]:
            d = os.path.join(path, _route_key(route))
            arr = {name: np.load(os.path.join(d, f"{name}.npy"), mmap_mode="r")
                   for name in ("front", "sides", "points", "offsets", "speed", "waypoints",
                                "waypoint_valid", "instruction_id", "lane")}
            self.routes.append(_Route(route, **arr))
        self.route_no = {r.name: i for i, r in enumerate(self.routes)}
        self.frames = [(i, f) for i, r in enumerate(self.routes) for f in range(r.n)]

    def __len__(self) -> int:
        return len(self.frames)

    def batch(self, items: list[tuple[int, int]]) -> dict[str, np.ndarray]:
        """Raw arrays for frames [(route no, frame)]: front (B,F,F,3) u8, sides (B,4,S,S,3) u8,
        points list of (P_b, 4) f16, speed (B,), waypoints (B,K,2), waypoint_valid (B,K),
        instruction_id (B,), lane (B,2) (NaN: not recorded)."""
        rs = [(self.routes[i], f) for i, f in items]
        return {
            "front": np.stack([r.front[f] for r, f in rs]),
            "sides": np.stack([r.sides[f] for r, f in rs]),
            "points": [np.asarray(r.points[r.offsets[f]:r.offsets[f + 1]]) for r, f in rs],
            "speed": np.asarray([r.speed[f] for r, f in rs], np.float32),
            "waypoints": np.stack([r.waypoints[f] for r, f in rs]),
            "waypoint_valid": np.stack([r.waypoint_valid[f] for r, f in rs]),
            "instruction_id": np.asarray([r.instruction_id[f] for r, f in rs], np.int64),
            "lane": np.stack([r.lane[f] for r, f in rs]).astype(np.float32),
        }


def to_encoder_inputs(b: dict[str, np.ndarray], lut: np.ndarray) -> dict[str, torch.Tensor]:
    """A :meth:`FrameStore.batch` → the encoder's input dict, bit-identical to what the serving
    codec would hand it for the same frames (``lut``: the codec's (3, 256) table)."""
    t = torch.from_numpy(lut)                                          # (3, 256)

    def norm(u8: np.ndarray) -> torch.Tensor:                          # (B, H, W, 3) → (B, 3, H, W)
        idx = torch.from_numpy(np.ascontiguousarray(u8)).long().permute(0, 3, 1, 2)
        return t[torch.arange(3).view(1, 3, 1, 1), idx]

    sides = b["sides"]
    out = {"rgb_front": norm(b["front"])}
    for j, v in enumerate(SIDE_VIEWS):
        out[f"rgb_{v}"] = norm(sides[:, j])
    P = max(1, max(p.shape[0] for p in b["points"]))
    lidar = torch.zeros(len(b["points"]), P, 4)
    for i, p in enumerate(b["points"]):
        lidar[i, :p.shape[0]] = torch.from_numpy(p.astype(np.float32))
    out["lidar"] = lidar
    out["num_points"] = torch.tensor([[p.shape[0]] for p in b["points"]], dtype=torch.int64)
    out["velocity"] = torch.from_numpy(b["speed"]).view(-1, 1)
    return out
