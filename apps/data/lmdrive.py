"""Reader for LMDrive's instruction-following dataset layout (``reference/lmdrive.md``).

Layout under ``root``:

* ``dataset_index.txt`` — one ``<route_dir> <n_frames>`` per line (route_dir relative to root);
* ``navigation_instruction_list.txt`` — one JSON object per line: route_path, town_id,
  weather_id, start_frame, end_frame, instruction, instruction_id, instruction_args,
  route_frames, bad_case; each line is one clip;
* ``notice_instruction_list.json`` (optional) — ``{route_path: [{frame_id, instruction_id,
  instruction_args[, instruction]}, ...]}``; the text is ``instruction`` when present, else
  ``wire.instructions.render(instruction_id, paraphrase=0, ...)``;
* per route: ``rgb_full/%04d.jpg`` (front, left, right, rear stacked vertically, each view at
  the FRONT's native size ``sensors.front_width × front_height``, so the image is
  ``front_width × 4·front_height``; the side views are resized (PIL bilinear) to their native
  ``side_width × side_height`` when split, then handed to ``vldrive.sensors.SensorCodec``),
  ``lidar/%04d.npy`` (N×4 float32 in the model's LiDAR frame), ``measurements_all.json``.

``measurements_all.json`` is a JSON list with one dict per frame (index = frame id) holding at
least gps_x, gps_y, theta, speed (x_command, y_command, throttle, steer, brake are carried but
unused here). A dict of equal-length lists (column form) is accepted too. An optional per-frame
``waypoints`` entry (K×[x, y], model frame) holds waypoint targets recorded by the data's driver
(``vldrive collect`` writes its expert's plan there, which stays on the route when the driven
car was perturbed); ``targets="auto"`` uses them when every frame has them, ``"driven"`` always
uses the driven future below.

Clip sampling: dataset frames ``end_frame, end_frame − stride, …`` not before ``start_frame``,
at most ``max_frames`` of them, in time order (``end_frame`` is inclusive). A clip longer than
``max_frames`` keeps its LAST frames, so the last clip frame is always ``end_frame`` — the frame
at which the instruction is complete — and carries end label 1 (all others 0).

Waypoint targets (``waypoints`` (T, K, 2), K = 5): ego positions at dataset frames
``f + 5·k`` (k = 1..K; 0.5 s apart at 10 Hz) in the model frame of the current frame ``f``.
World frame: CARLA's (left-handed seen from above: yaw θ, radians, turns from +x towards +y,
i.e. clockwise seen from above; heading = (cos θ, sin θ); +90° of yaw is the vehicle's right).
With d = p_future − p_now (world metres)::

    x = −sin θ · d_x + cos θ · d_y      (to the right, the +90° yaw direction)
    y = −(cos θ · d_x + sin θ · d_y)    (backward: forward is −y, as `vldrive.heads`)

i.e. ``[x, y] = R(θ + π/2)ᵀ · d`` with R the 2-D rotation matrix. A future frame past the
route's last frame is clamped to that last frame (so the targets stop moving there);
``waypoint_valid`` (T, K) marks the unclamped targets and ``frame_valid`` (T,) the frames whose
K targets are all unclamped.

Everything is deterministic: LiDAR subsampling uses seed ``route_number · 100003 + frame``.
Malformed index / JSON files raise ValueError naming the file and the line.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from vldrive.sensors import FrameInput, SensorCodec, raw_image
from wire import instructions
from vldrive.config import VLDriveConfig

__all__ = ["LMDriveClipDataset", "read_index", "read_navigation", "read_notices",
           "read_measurements", "ego_targets", "frame_targets", "split_rgb_full"]

WAYPOINT_STEP = 5          # dataset frames between waypoints (0.5 s at 10 Hz)
_NAV_KEYS = ("route_path", "start_frame", "end_frame", "instruction")
_MEAS_KEYS = ("gps_x", "gps_y", "theta", "speed")


def _norm(route: str) -> str:
    return os.path.normpath(str(route).strip().rstrip("/"))


def read_index(path: str) -> dict[str, int]:
    """``dataset_index.txt`` → {route_dir: n_frames}."""
    out: dict[str, int] = {}
    with open(path, encoding="utf-8") as f:
        for no, line in enumerate(f, 1):
            if not line.strip():
                continue
            parts = line.split()
            try:
                if len(parts) != 2:
                    raise ValueError("expected '<route_dir> <n_frames>'")
                n = int(parts[1])
                if n <= 0:
                    raise ValueError("n_frames must be > 0")
            except ValueError as e:
                raise ValueError(f"{path}:{no}: {e}: {line.strip()!r}") from None
            out[_norm(parts[0])] = n
    return out


def _parse_json(text: str, path: str, line: int | None = None):
    """json.loads with errors naming the file and line (`line`: the text's own line number
    in the file, for one-object-per-line files)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{line if line is not None else e.lineno}: "
                         f"invalid JSON: {e.msg}") from None


def read_navigation(path: str) -> list[dict[str, Any]]:
    """``navigation_instruction_list.txt`` → list of entry dicts (checked keys and types)."""
    out = []
    with open(path, encoding="utf-8") as f:
        for no, line in enumerate(f, 1):
            if not line.strip():
                continue
            d = _parse_json(line, path, no)
            if not isinstance(d, dict):
                raise ValueError(f"{path}:{no}: expected a JSON object")
            missing = [k for k in _NAV_KEYS if k not in d]
            if missing:
                raise ValueError(f"{path}:{no}: missing key(s) {', '.join(missing)}")
            try:
                d["start_frame"], d["end_frame"] = int(d["start_frame"]), int(d["end_frame"])
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{no}: start_frame / end_frame must be integers") from None
            if not 0 <= d["start_frame"] <= d["end_frame"]:
                raise ValueError(f"{path}:{no}: need 0 <= start_frame <= end_frame")
            d["_line"] = no
            out.append(d)
    return out


def read_notices(path: str) -> dict[str, list[tuple[int, str]]]:
    """``notice_instruction_list.json`` → {route: [(frame_id, text), ...]} sorted by frame."""
    if not os.path.exists(path):
        return {}
    with open(path, encoding="utf-8") as f:
        data = _parse_json(f.read(), path)
    if not isinstance(data, dict):
        raise ValueError(f"{path}:1: expected an object mapping route_path to a list")
    out: dict[str, list[tuple[int, str]]] = {}
    for route, items in data.items():
        if not isinstance(items, list):
            raise ValueError(f"{path}: route {route!r}: expected a list of notices")
        lst = []
        for i, it in enumerate(items):
            try:
                fid = int(it["frame_id"])
                txt = it.get("instruction")
                if txt is None:
                    txt = _render(int(it["instruction_id"]), it.get("instruction_args"))
            except (KeyError, TypeError, ValueError, AttributeError) as e:
                raise ValueError(f"{path}: route {route!r} notice {i}: {e}") from None
            lst.append((fid, str(txt)))
        out[_norm(route)] = sorted(lst, key=lambda t: t[0])
    return out


def _render(instruction_id: int, args: Any) -> str:
    if isinstance(args, dict):
        kw = dict(args)
    elif isinstance(args, (list, tuple)) and args:
        kw = {"x": args[0]}
    elif args in (None, "", [], ()):
        kw = {}
    else:
        kw = {"x": args}
    return instructions.render(instruction_id, paraphrase=0, **kw)


def read_measurements(path: str) -> dict[str, np.ndarray]:
    """``measurements_all.json`` (list of per-frame dicts, or dict of lists) →
    {gps_x, gps_y, theta, speed: float64 arrays (n_frames,)} (+ ``waypoints`` (n_frames, K, 2)
    float32 when every frame records them, + ``lane`` (n_frames, 2) float32 [lane_offset,
    lane_heading] — the ego's pose against the route, ``vldrive collect``'s auxiliary target —
    when every frame records both)."""
    with open(path, encoding="utf-8") as f:
        data = _parse_json(f.read(), path)
    out = {}
    if isinstance(data, list):
        for i, d in enumerate(data):
            if not isinstance(d, dict):
                raise ValueError(f"{path}: frame {i}: expected an object")
            missing = [k for k in _MEAS_KEYS if k not in d]
            if missing:
                raise ValueError(f"{path}: frame {i}: missing key(s) {', '.join(missing)}")
        cols = {k: [d[k] for d in data] for k in _MEAS_KEYS}
    elif isinstance(data, dict):
        missing = [k for k in _MEAS_KEYS if k not in data]
        if missing:
            raise ValueError(f"{path}: missing key(s) {', '.join(missing)}")
        cols = {k: data[k] for k in _MEAS_KEYS}
    else:
        raise ValueError(f"{path}: expected a list of per-frame objects")
    for k, v in cols.items():
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: {k} must be numbers") from None
        if a.ndim != 1 or not np.isfinite(a).all():
            raise ValueError(f"{path}: {k} must be a list of finite numbers")
        out[k] = a
    n = {len(a) for a in out.values()}
    if len(n) != 1:
        raise ValueError(f"{path}: columns have different lengths")
    if isinstance(data, list) and data and all("waypoints" in d for d in data):
        try:
            w = np.asarray([d["waypoints"] for d in data], dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: waypoints must be K x 2 numbers per frame") from None
        if w.ndim != 3 or w.shape[2] != 2 or not np.isfinite(w).all():
            raise ValueError(f"{path}: waypoints must be K x 2 finite numbers per frame, "
                             f"got shape {w.shape}")
        out["waypoints"] = w
    if isinstance(data, list) and data and all("lane_offset" in d and "lane_heading" in d
                                               for d in data):
        try:
            ln = np.asarray([[d["lane_offset"], d["lane_heading"]] for d in data],
                            dtype=np.float32)
        except (TypeError, ValueError):
            raise ValueError(f"{path}: lane_offset / lane_heading must be numbers") from None
        if not np.isfinite(ln).all():
            raise ValueError(f"{path}: lane_offset / lane_heading must be finite numbers")
        out["lane"] = ln
    return out


def frame_targets(m: dict[str, np.ndarray], frame: int, n_frames: int, k: int,
                  targets: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Waypoint targets (k, 2) and validity (k,) of one frame: the recorded ``waypoints`` when
    present and ``targets == "auto"`` (always valid), else :func:`ego_targets`."""
    if targets == "auto" and "waypoints" in m and m["waypoints"].shape[1] >= k:
        return m["waypoints"][frame, :k].copy(), np.ones(k, dtype=bool)
    return ego_targets(m["gps_x"], m["gps_y"], m["theta"], frame, n_frames, k)


def ego_targets(gps_x, gps_y, theta, frame: int, n_frames: int, k: int = 5,
                step: int = WAYPOINT_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Targets (k, 2) float32 in the model frame of ``frame`` and their validity (k,) bool
    (False where the future frame was clamped to ``n_frames − 1``). See the module docstring."""
    fut = frame + step * np.arange(1, k + 1)
    valid = fut <= n_frames - 1
    fut = np.minimum(fut, n_frames - 1)
    dx = np.asarray(gps_x, np.float64)[fut] - float(gps_x[frame])
    dy = np.asarray(gps_y, np.float64)[fut] - float(gps_y[frame])
    t = float(theta[frame])
    c, s = math.cos(t), math.sin(t)
    x = -s * dx + c * dy
    y = -(c * dx + s * dy)
    return np.stack([x, y], -1).astype(np.float32), valid


def split_rgb_full(img: Image.Image, cfg: VLDriveConfig, where: str = "rgb_full"
                   ) -> dict[str, np.ndarray]:
    """rgb_full (front_width × 4·front_height) → {front, left, right, rear} uint8 arrays at
    their native sizes (side views resized with PIL bilinear)."""
    sn = cfg.sensors
    fw, fh = int(sn.front_width), int(sn.front_height)
    if img.size != (fw, 4 * fh):
        raise ValueError(f"{where}: expected {fw}x{4 * fh} (4 views of {fw}x{fh} stacked "
                         f"vertically), got {img.size[0]}x{img.size[1]}")
    img = img.convert("RGB")
    out = {}
    for i, v in enumerate(("front", "left", "right", "rear")):
        view = img.crop((0, i * fh, fw, (i + 1) * fh))
        if v != "front" and (sn.side_width, sn.side_height) != (fw, fh):
            view = view.resize((int(sn.side_width), int(sn.side_height)),
                               Image.Resampling.BILINEAR)
        out[v] = np.asarray(view, dtype=np.uint8)
    return out


class LMDriveClipDataset(Dataset):
    """One item per navigation entry (bad cases skipped unless ``skip_bad_cases=False``):

    ``inputs``: SensorCodec.collate of the T frames (``rgb_* (T,3,·,·)``, ``lidar (T,P,4)``,
    ``num_points (T,1)``, ``velocity (T,1)``); ``instruction`` str; ``notices`` list of
    (clip frame index, text) — a notice at dataset frame ``n`` goes before the first clip frame
    ``≥ n`` (notices after the clip's last frame or before its first are dropped);
    ``waypoints (T,K,2)`` float32; ``waypoint_valid (T,K)`` bool; ``end_labels (T,)`` int64;
    ``frame_valid (T,)`` bool; ``frame_ids (T,)`` int64 dataset frames; ``route`` str.
    """

    def __init__(self, root: str, cfg: VLDriveConfig, max_frames: int = 40,
                 frame_stride: int = 2, skip_bad_cases: bool = True, targets: str = "auto"):
        if max_frames < 1 or frame_stride < 1:
            raise ValueError("max_frames and frame_stride must be >= 1")
        if targets not in ("auto", "driven"):
            raise ValueError(f"targets: must be 'auto' or 'driven', got {targets!r}")
        self.targets = targets
        self.root = str(root)
        self.cfg = cfg
        self.max_frames = int(max_frames)
        self.frame_stride = int(frame_stride)
        self.k = int(cfg.heads.num_waypoints)
        self.codec = SensorCodec(cfg)
        self.index = read_index(os.path.join(self.root, "dataset_index.txt"))
        self._route_no = {r: i for i, r in enumerate(self.index)}
        nav_path = os.path.join(self.root, "navigation_instruction_list.txt")
        self.notices = read_notices(os.path.join(self.root, "notice_instruction_list.json"))
        self.entries = []
        for e in read_navigation(nav_path):
            if skip_bad_cases and bool(e.get("bad_case", False)):
                continue
            route = _norm(e["route_path"])
            if route not in self.index:
                raise ValueError(f"{nav_path}:{e['_line']}: route {e['route_path']!r} is not in "
                                 "dataset_index.txt")
            if e["end_frame"] >= self.index[route]:
                raise ValueError(f"{nav_path}:{e['_line']}: end_frame {e['end_frame']} >= "
                                 f"n_frames {self.index[route]} of {route}")
            self.entries.append(e)
        self._meas: dict[str, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def clip_frames(self, i: int) -> list[int]:
        e = self.entries[i]
        frames = list(range(e["end_frame"], e["start_frame"] - 1, -self.frame_stride))
        return frames[:self.max_frames][::-1]

    def _measurements(self, route: str) -> dict[str, np.ndarray]:
        if route not in self._meas:
            path = os.path.join(self.root, route, "measurements_all.json")
            m = read_measurements(path)
            if len(m["theta"]) < self.index[route]:
                raise ValueError(f"{path}: {len(m['theta'])} frames, dataset_index.txt says "
                                 f"{self.index[route]}")
            self._meas[route] = m
        return self._meas[route]

    def _frame(self, route: str, f: int, speed: float) -> dict[str, torch.Tensor]:
        rdir = os.path.join(self.root, route)
        img_path = os.path.join(rdir, "rgb_full", f"{f:04d}.jpg")
        lidar_path = os.path.join(rdir, "lidar", f"{f:04d}.npy")
        with Image.open(img_path) as im:
            views = split_rgb_full(im, self.cfg, img_path)
        pts = np.load(lidar_path)
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise ValueError(f"{lidar_path}: expected N x 4 points, got shape {pts.shape}")
        frame = FrameInput(cameras={v: raw_image(a) for v, a in views.items()},
                           lidar=np.ascontiguousarray(pts, dtype="<f4").tobytes(),
                           speed=max(float(speed), 0.0))
        try:
            return self.codec.decode(frame, seed=self._route_no[route] * 100003 + f)
        except Exception as e:  # ServiceError from the codec: name the files
            raise ValueError(f"{img_path} / {lidar_path}: {e}") from None

    def __getitem__(self, i: int) -> dict[str, Any]:
        e = self.entries[i]
        route = _norm(e["route_path"])
        n = self.index[route]
        m = self._measurements(route)
        frames = self.clip_frames(i)
        decoded, wps, valid = [], [], []
        for f in frames:
            decoded.append(self._frame(route, f, m["speed"][f]))
            w, v = frame_targets(m, f, n, self.k, self.targets)
            wps.append(w)
            valid.append(v)
        T = len(frames)
        end = torch.zeros(T, dtype=torch.int64)
        end[-1] = 1
        notices = []
        for fid, text in self.notices.get(route, []):
            if frames[0] <= fid <= frames[-1]:
                notices.append((next(j for j, f in enumerate(frames) if f >= fid), text))
        wv = torch.from_numpy(np.stack(valid))
        return {
            "inputs": SensorCodec.collate(decoded),
            "instruction": str(e["instruction"]),
            "notices": notices,
            "waypoints": torch.from_numpy(np.stack(wps)),
            "waypoint_valid": wv,
            "end_labels": end,
            "frame_valid": wv.all(dim=1),
            "frame_ids": torch.tensor(frames, dtype=torch.int64),
            "route": route,
        }
