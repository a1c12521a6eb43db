"""Sensor decode cost per frame: `SensorCodec.decode` before and after issue 10.

    .venv/bin/python bench/decode.py [--iters 240] [--out bench/results/decode]

One frame = the shipped model's (vldrive-mini) inputs: 4 JPEG cameras at quality 90 (front
400×300, left / right / rear 200×150) + 20,000 LiDAR points uniform in x ∈ [-25, 35],
y ∈ [-30, 30], z ∈ [-2.5, 1] + speed. Two image sets: "texture" (bench/serve.py's payloads:
a smooth random field + 30 % uniform texture, ~70 KB front JPEG) and "sim" (sim.load's
road-like renderer, ~29 KB front JPEG).

Codecs, measured in one process, interleaved frame by frame, single thread:

* baseline: today's decode path before the change (copied below as `BaselineCodec`);
* exact: `SensorCodec(cfg)` (the default; bit-identical to baseline, checked here too);
* fast: `SensorCodec(cfg, fast_jpeg=True)` (reduced-scale JPEG decode, not bit-identical).

Reported: per-frame CPU time of the calling thread (`time.thread_time`) and wall time, median
and p90; a per-stage breakdown of the exact path; the fast-vs-exact pixel difference; and an
estimate of the GIL-holding time per frame (CPU time outside PIL's GIL-releasing calls, see
`gil_held_ms`).

The machine is shared (2 cores, other jobs): compare the codecs only as ratios within a run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from PIL import Image  # noqa: E402

from vldrive import sensors  # noqa: E402
from vldrive.sensors import FrameInput, ImageInput, SensorCodec  # noqa: E402
from sim.client import encode_image, lidar_bytes  # noqa: E402
from vldrive.config import CAMERA_VIEWS, VLDriveConfig  # noqa: E402

N_FRAMES = 16
N_POINTS = 20000
SIZES = {"front": (400, 300), "left": (200, 150), "right": (200, 150), "rear": (200, 150)}


# ----------------------------------------------------------------------------- baseline
class BaselineCodec(SensorCodec):
    """`SensorCodec` as it was before issue 10 (decode_crops, LiDAR check and filter)."""

    def decode_crops(self, frame, seed):
        cameras = self._check_views(frame.cameras)
        speed = self._check_speed(frame.speed)
        points = self._check_lidar(frame.lidar)
        opened = {v: self._open_view(v, cameras[v]) for v in CAMERA_VIEWS}
        for v in CAMERA_VIEWS:
            self._load(v, opened[v])
        front = opened["front"]
        out = {"rgb_front": np.asarray(front.resize(self.front_resize_wh,
                                                    Image.Resampling.BILINEAR)
                                       .crop(self.front_box))}
        for v in ("left", "right", "rear"):
            out[f"rgb_{v}"] = np.asarray(opened[v].resize(self.side_resize_wh,
                                                          Image.Resampling.BILINEAR)
                                         .crop(self.side_box))
        out["rgb_center"] = np.asarray(front.crop(self.center_box))
        out["lidar"] = self._filter_lidar(points, seed)
        out["speed"] = speed
        return out

    @staticmethod
    def _check_lidar(data):
        if data is None:
            data = b""
        n_bytes = len(data)
        if n_bytes % 16:
            raise sensors.invalid("lidar", f"{n_bytes} bytes is not a multiple of 16 "
                                     "(float32 x, y, z, intensity)")
        pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
        finite = np.isfinite(pts)
        if not finite.all():
            bad = int(np.flatnonzero(~finite.all(axis=1))[0])
            raise sensors.invalid("lidar", f"non-finite value in point {bad}")
        return pts

    def _filter_lidar(self, pts, seed):
        b = self.ego_box
        ego = (np.abs(pts[:, 0]) < b) & (np.abs(pts[:, 1]) < b)
        kept = pts[~ego]
        if kept.shape[0] > self.max_points:
            rng = np.random.default_rng(int(seed) % (1 << 64))
            kept = kept[rng.permutation(kept.shape[0])[:self.max_points]]
        return np.ascontiguousarray(kept, dtype=np.float32)


# ----------------------------------------------------------------------------- payloads
def lidar(rng) -> bytes:
    p = rng.random((N_POINTS, 4))
    pts = np.stack([-25 + 60 * p[:, 0], -30 + 60 * p[:, 1], -2.5 + 3.5 * p[:, 2], p[:, 3]], 1)
    return lidar_bytes(pts.astype(np.float32))


def texture_frames() -> list[FrameInput]:
    out = []
    for t in range(N_FRAMES):
        rng = np.random.default_rng(7000 + t)
        cams = {}
        for v, (w, h) in SIZES.items():
            low = rng.random((h // 16, w // 16, 3))
            li = Image.fromarray((low * 255).astype(np.uint8)).resize(
                (w, h), Image.Resampling.BILINEAR)
            u = 0.7 * (np.asarray(li, dtype=np.float32) / 255.0) + 0.3 * rng.random((h, w, 3))
            cams[v] = ImageInput(encoded=encode_image(
                np.clip(u * 255.0, 0, 255).astype(np.uint8), quality=90))
        out.append(FrameInput(cams, lidar(rng), 3.0))
    return out


def sim_frames() -> list[FrameInput]:
    from sim.load import synthetic_frames
    spec = {"cameras": {v: {"width": w, "height": h} for v, (w, h) in SIZES.items()},
            "lidar": {"x_range": [-25.0, 35.0], "y_range": [-30.0, 30.0]}}
    rng = np.random.default_rng(1)
    return [FrameInput({v: ImageInput(encoded=encode_image(a, quality=90))
                        for v, a in f.cameras.items()}, lidar(rng), float(f.speed))
            for f in synthetic_frames(spec, N_FRAMES, seed=0)]


# ----------------------------------------------------------------------------- measures
def med(xs):
    return float(np.median(xs)) * 1e3


def p90(xs):
    return float(np.quantile(xs, 0.9)) * 1e3


def interleaved(codecs: dict, frames, iters: int) -> dict:
    cpu = {k: [] for k in codecs}
    wall = {k: [] for k in codecs}
    for i in range(iters + 8):
        f = frames[i % len(frames)]
        for k, c in codecs.items():
            w0, c0 = time.perf_counter(), time.thread_time()
            c.decode(f, seed=i)
            c1, w1 = time.thread_time(), time.perf_counter()
            if i >= 8:                                    # warm-up
                cpu[k].append(c1 - c0)
                wall[k].append(w1 - w0)
    return {k: {"cpu_p50": med(cpu[k]), "cpu_p90": p90(cpu[k]), "wall_p50": med(wall[k]),
                "wall_p90": p90(wall[k]), "n": len(cpu[k])} for k in codecs}


def stages(codec: SensorCodec, frames, iters: int) -> dict:
    """CPU ms per frame of each step of the exact path (the same calls decode makes)."""
    T: dict[str, list] = {}

    def t(key, fn, *a):
        c0 = time.thread_time()
        r = fn(*a)
        T.setdefault(key, []).append(time.thread_time() - c0)
        return r

    for i in range(iters):
        f = frames[i % len(frames)]
        t("checks (views, speed)", lambda: (codec._check_views(f.cameras),
                                            codec._check_speed(f.speed)))
        pts = t("LiDAR check (length, finite)", codec._check_lidar, f.lidar)
        op = t("image headers ×4 (PIL, Python)",
               lambda: {v: codec._open_view(v, f.cameras[v]) for v in CAMERA_VIEWS})
        t("JPEG decode front 400×300", op["front"].load)
        t("JPEG decode sides 3×200×150",
          lambda: [op[v].load() for v in ("left", "right", "rear")])
        a = t("resize + crop front", sensors._resize_crop, op["front"], codec.front_resize_wh,
              codec.front_box)
        s = t("resize + crop sides ×3", lambda: [
            sensors._resize_crop(op[v], codec.side_resize_wh, codec.side_box)
            for v in ("left", "right", "rear")])
        c = t("centre crop", lambda: np.asarray(op["front"].crop(codec.center_box)))
        t("LiDAR ego filter", codec._filter_lidar, pts, i)
        t("normalise (LUT) ×5", lambda: [codec.normalise(x) for x in [a, c, *s]])
    return {k: med(v) for k, v in T.items()}


def pixel_diff(exact: SensorCodec, fast: SensorCodec, frames) -> dict:
    res = {}
    for view in ("front", "left", "right", "rear", "center"):
        du, dn = [], []
        for i, f in enumerate(frames):
            a = exact.decode_crops(f, i)[f"rgb_{view}"].astype(np.int16)
            b = fast.decode_crops(f, i)[f"rgb_{view}"].astype(np.int16)
            du.append(np.abs(a - b))
            na = exact.decode(f, i)[f"rgb_{view}"].numpy()
            nb = fast.decode(f, i)[f"rgb_{view}"].numpy()
            dn.append(np.abs(na - nb))
        du, dn = np.stack(du), np.stack(dn)
        res[view] = {"u8_max": int(du.max()), "u8_mean": float(du.mean()),
                     "u8_p99": float(np.quantile(du, 0.99)),
                     "norm_max": float(dn.max()), "norm_mean": float(dn.mean())}
    return res


def gil_held_ms(codec: SensorCodec, frames, iters: int = 120) -> dict:
    """GIL-holding CPU per frame, estimated as the decode's CPU time outside PIL's image
    calls that release the GIL around their C work (JPEG / PNG decode, resize, reduce, crop):
    the Python glue, PIL's Python header parser, validation and the numpy work (LiDAR,
    normalisation; numpy releases the GIL inside some of it, so this is an upper bound there
    and misses the few Python lines inside the PIL calls). Measured by wrapping those PIL
    methods (outermost call only)."""
    from PIL import ImageFile
    inside = [0.0]
    depth = [0]
    patched = [(Image.Image, "resize"), (Image.Image, "reduce"), (Image.Image, "crop"),
               (ImageFile.ImageFile, "load")]
    saved = [(cls, name, cls.__dict__[name]) for cls, name in patched]

    def wrap(fn):
        def w(*a, **k):
            if depth[0]:
                return fn(*a, **k)
            depth[0] += 1
            c0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                inside[0] += time.thread_time() - c0
                depth[0] -= 1
        return w

    for cls, name, fn in saved:
        setattr(cls, name, wrap(fn))
    held, tot = [], []
    try:
        for i in range(iters):
            inside[0] = 0.0
            c0 = time.thread_time()
            codec.decode(frames[i % len(frames)], seed=i)
            t = time.thread_time() - c0
            tot.append(t)
            held.append(t - inside[0])
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)
    return {"held_ms_per_frame": med(held), "cpu_ms_instrumented": med(tot), "n": iters}


# ----------------------------------------------------------------------------- report
def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=240)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "results", "decode"))
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)

    cfg = VLDriveConfig.from_name("vldrive-mini")
    codecs = {"baseline": BaselineCodec(cfg), "exact": SensorCodec(cfg),
              "fast": SensorCodec(cfg, fast_jpeg=True)}
    sets = {"texture": texture_frames(), "sim": sim_frames()}
    res: dict = {"machine": platform.processor() or platform.machine(),
                 "cpus": os.cpu_count(), "iters": args.iters, "sets": {}}
    for name, frames in sets.items():
        # the exact path must be the baseline's bytes
        for i, f in enumerate(frames):
            a, b = codecs["baseline"].decode(f, i), codecs["exact"].decode(f, i)
            assert all(torch.equal(a[k], b[k]) for k in a), (name, i)
        jpeg_kb = {v: float(np.mean([len(f.cameras[v].encoded) for f in frames])) / 1e3
                   for v in CAMERA_VIEWS}
        r = {"jpeg_kb": jpeg_kb, "timing": interleaved(codecs, frames, args.iters),
             "stages_exact": stages(codecs["exact"], frames, min(args.iters, 200)),
             "pixel_diff_fast_vs_exact": pixel_diff(codecs["exact"], codecs["fast"], frames),
             "gil": {k: gil_held_ms(c, frames) for k, c in codecs.items()}}
        res["sets"][name] = r
        print(name, json.dumps(r["timing"], indent=1), flush=True)

    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".json", "w") as fh:
        json.dump(res, fh, indent=1)
    with open(args.out + ".md", "w") as fh:
        fh.write(report(res))
    print(open(args.out + ".md").read())


def report(res: dict) -> str:
    L = ["# Sensor decode per frame (`SensorCodec.decode`, issue 10)", "",
         "`.venv/bin/python bench/decode.py`: vldrive-mini inputs (4 JPEG q90 cameras: front "
         "400×300, sides 200×150; 20,000 LiDAR points; speed), single thread, codecs "
         f"interleaved frame by frame, {res['iters']} frames each, {res['cpus']} shared CPU "
         "cores (other jobs running: compare within a row). CPU = `time.thread_time` of the "
         "calling thread. baseline = the codec before this change; exact = the default now "
         "(bit-identical to baseline, asserted); fast = `SensorCodec(cfg, fast_jpeg=True)`.", "",
         "| images | front / side JPEG KB | codec | CPU ms p50 | CPU ms p90 | wall ms p50 | "
         "vs baseline (CPU p50) | GIL-holding CPU ms / frame (est., p50) |",
         "|---|---|---|---|---|---|---|---|"]
    for name, r in res["sets"].items():
        base = r["timing"]["baseline"]["cpu_p50"]
        kb = f"{r['jpeg_kb']['front']:.0f} / {r['jpeg_kb']['left']:.0f}"
        for k, t in r["timing"].items():
            L.append(f"| {name} | {kb} | {k} | {t['cpu_p50']:.2f} | {t['cpu_p90']:.2f} | "
                     f"{t['wall_p50']:.2f} | {t['cpu_p50'] / base:.2f}× | "
                     f"{r['gil'][k]['held_ms_per_frame']:.2f} |")
    L += ["", "## Where the exact path's time goes (CPU ms per frame, median per step)", "",
          "| step | " + " | ".join(res["sets"]) + " | GIL |", "|---|" + "---|" * len(res["sets"])
          + "---|"]
    gil = {"JPEG": "released (libjpeg inside PIL's decoder)",
           "resize": "released (PIL resample)", "centre": "mostly released (PIL crop)",
           "normalise": "mostly released (numpy take) + Python",
           "LiDAR": "numpy: partly released", "image": "held (Python header parser)",
           "checks": "held (Python)"}
    first = next(iter(res["sets"].values()))["stages_exact"]
    for step in first:
        g = next((v for k, v in gil.items() if step.startswith(k)), "")
        L.append(f"| {step} | " + " | ".join(f"{r['stages_exact'][step]:.3f}"
                                            for r in res["sets"].values()) + f" | {g} |")
    L += ["", "## fast_jpeg vs exact: pixel difference (all frames of a set)", "",
          "| images | view | uint8 max | uint8 mean | uint8 p99 | normalised max | "
          "normalised mean |", "|---|---|---|---|---|---|---|"]
    for name, r in res["sets"].items():
        for v, d in r["pixel_diff_fast_vs_exact"].items():
            L.append(f"| {name} | {v} | {d['u8_max']} | {d['u8_mean']:.2f} | "
                     f"{d['u8_p99']:.0f} | {d['norm_max']:.3f} | {d['norm_mean']:.4f} |")
    L += ["", "One uint8 level is 1 / (255 · std) ≈ 0.017–0.0175 in normalised units.", ""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
