"""Sensor payload decoding, validation and LMDrive pre-processing.

Pure functions over plain inputs: the REST and gRPC transports turn their wire messages into a
`FrameInput` (camera views as `ImageInput`, LiDAR bytes, speed) and call `SensorCodec.decode`,
which returns one frame's encoder inputs (unbatched); `SensorCodec.collate` batches frames for
`vldrive.encoder.LMDriveEncoder`.

Pre-processing follows LMDrive's agent (`vldrive.config.SensorConfig`):

* front: native W×H → resize the short side to ``front_resize`` (PIL bilinear; the long side
  as torchvision's ``Resize(int)``: ``int(short_new * long / short)``) → centre crop
  ``encoder.front_size`` (torchvision's offsets, ``int(round((h - crop) / 2.0))``);
* left / right / rear: the same with ``side_resize`` and ``encoder.side_size``;
* centre: a centre crop of ``encoder.side_size`` from the NATIVE front image (no resize);
* every view: ``/255`` then ImageNet mean/std, float32 (3, H, W);
* LiDAR: little-endian float32 N×4 (x, y, z, intensity); ego points (|x| and |y| below
  ``ego_box``) removed; above ``encoder.max_points`` a permutation drawn from
  ``numpy.random.default_rng(seed)`` picks the points kept (LMDrive shuffles, then truncates).

Every rejection is a `vldrive.errors.FieldError(field, message)` (a ValueError). All checks that need no pixel
decoding (view names, speed, LiDAR, image headers: format, size, channels) run before any
image is decoded, so a bad or oversized payload costs no decode time. Encoded images are
opened with the JPEG / PNG readers only (other formats are never tried) and their size is
checked from the header before any pixel is decoded.

A `SensorCodec` holds no mutable state, so one instance may be used from several threads
(PIL releases the GIL while decoding and resizing).

Cost (bench/decode.py, results in bench/results/decode.md): the exact path is bit-identical to
"full decode → PIL bilinear resize → crop → /255 → Normalize"; most of its time is libjpeg's
decode of the four views and PIL's resize, both outside the GIL. Two exact short cuts:

* resize + crop is done as PIL does it internally, in two separable passes (horizontal, then
  vertical on the 8-bit intermediate), with the columns outside the crop dropped between the
  passes: the same coefficients on the same pixels, so the same bytes, for less vertical work;
* the LiDAR checks and the ego filter work on the float32 bit patterns (|x| < b is
  ``bits & 0x7fffffff < T`` for finite values) and copy the kept points once, as 16-byte rows.

``SensorCodec(cfg, fast_jpeg=True)`` trades exactness for time: JPEG side views are decoded
by libjpeg at a reduced DCT scale (``Image.draft``, 1/2 for 200×150 → 97×73), other views that
are at least twice their resize target are box-reduced first (``Image.reduce``), and the
bilinear resize computes only the crop. The centre view stays an exact native crop. It is
off by default: the shipped model was trained on the exact path (see decode.md for the pixel
difference).
"""
from __future__ import annotations

import io
import math
import struct
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch
from PIL import Image, JpegImagePlugin, PngImagePlugin

from .errors import FieldError as invalid
from vldrive.config import CAMERA_VIEWS, VLDriveConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

_EXPECTED_VIEWS = ", ".join(CAMERA_VIEWS)
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8\xff"
# Encoded images whose header claims more pixels than this multiple of the expected count are
# rejected from the header alone (any other size is rejected from the header too, before
# decoding: the guard is the exact-size check, done without touching the pixel data).
BOMB_FACTOR = 4
# Finite but absurd values overflow float32 inside the model (speed 1e30 through the velocity
# embedding, LiDAR z / intensity 3e38 through the PointNet) and poison the session's caches and
# memory bank for good; they are refused here, before the session is touched.
MAX_SPEED = 100.0                  # m/s (360 km/h)
MAX_LIDAR_ABS = 1000.0             # metres for x, y, z; the intensity within the same bound
_OPEN_ERRORS = (SyntaxError, OSError, ValueError, IndexError, TypeError, KeyError,
                EOFError, struct.error, MemoryError)


# --- plain inputs ---------------------------------------------------------------------------

@dataclass
class ImageInput:
    """One camera view: exactly one of ``encoded`` (JPEG / PNG bytes) or ``raw`` (interleaved
    uint8 RGB, row-major, ``height * width * channels`` bytes) is set."""
    encoded: bytes | None = None
    raw: bytes | None = None
    height: int = 0
    width: int = 0
    channels: int = 0


@dataclass
class FrameInput:
    cameras: dict[str, ImageInput]     # exactly CAMERA_VIEWS: front, left, right, rear
    lidar: bytes                       # little-endian float32, N × 4 (x, y, z, intensity)
    speed: float                       # m/s, finite, >= 0


# --- inputs from arrays (the training data path, tests) -----------------------------------
# Encoding (JPEG / PNG, LiDAR bytes) is the client's side: sim.client.encode_image /
# lidar_bytes. The core only decodes.

def _as_uint8_image(array) -> np.ndarray:
    a = np.asarray(array)
    if a.dtype != np.uint8:
        raise ValueError(f"image array must be uint8, got {a.dtype}")
    if a.ndim not in (2, 3):
        raise ValueError(f"image array must be H x W or H x W x C, got shape {a.shape}")
    return np.ascontiguousarray(a)


def raw_image(array) -> ImageInput:
    """H×W×C (or H×W) uint8 → a raw `ImageInput`."""
    a = _as_uint8_image(array)
    h, w = a.shape[:2]
    c = 1 if a.ndim == 2 else a.shape[2]
    return ImageInput(raw=a.tobytes(), height=int(h), width=int(w), channels=int(c))


def resized_size(width: int, height: int, short_side: int) -> tuple[int, int]:
    """(width, height) after resizing the short side to ``short_side``; the long side is
    rounded to the nearest pixel, which gives LMDrive's documented sizes (800×600 → 341×256,
    400×300 → 195×146; truncation would give 194)."""
    if width <= height:
        return short_side, int(round(short_side * height / width))
    return int(round(short_side * width / height)), short_side


def center_crop_box(width: int, height: int, crop: int) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) of torchvision's ``CenterCrop(crop)``."""
    top = int(round((height - crop) / 2.0))
    left = int(round((width - crop) / 2.0))
    return left, top, left + crop, top + crop


# --- the codec ------------------------------------------------------------------------------

class SensorCodec:
    """Validates and pre-processes one frame of sensor payloads for `LMDriveEncoder`."""

    def __init__(self, cfg: VLDriveConfig, fast_jpeg: bool = False):
        self.cfg = cfg
        self.fast_jpeg = bool(fast_jpeg)
        sn, e = cfg.sensors, cfg.encoder
        self.front_wh = (int(sn.front_width), int(sn.front_height))
        self.side_wh = (int(sn.side_width), int(sn.side_height))
        self.expected = {v: (self.front_wh if v == "front" else self.side_wh)
                         for v in CAMERA_VIEWS}
        self.front_resize_wh = resized_size(*self.front_wh, sn.front_resize)
        self.side_resize_wh = resized_size(*self.side_wh, sn.side_resize)
        self.front_crop = int(e.front_size)
        self.side_crop = int(e.side_size)
        self.front_box = center_crop_box(*self.front_resize_wh, self.front_crop)
        self.side_box = center_crop_box(*self.side_resize_wh, self.side_crop)
        self.center_box = center_crop_box(*self.front_wh, self.side_crop)
        for name, (w, h), c in (("front", self.front_resize_wh, self.front_crop),
                                ("side", self.side_resize_wh, self.side_crop),
                                ("center", self.front_wh, self.side_crop)):
            if c > min(w, h):
                raise ValueError(f"{name} crop {c} exceeds the {w}x{h} image it is cut from")
        self.ego_box = float(sn.ego_box)
        self.max_points = int(e.max_points)
        self._ego_bits = _abs_threshold_bits(self.ego_box)
        # ToTensor + Normalize maps each uint8 value of a channel to one float32: a (3, 256)
        # table, computed with the same float32 operations as torchvision (x / 255 - m) / s.
        levels = np.arange(256, dtype=np.float32) / np.float32(255.0)
        mean = np.asarray(IMAGENET_MEAN, dtype=np.float32)[:, None]
        std = np.asarray(IMAGENET_STD, dtype=np.float32)[:, None]
        self._lut = np.ascontiguousarray((levels[None, :] - mean) / std, dtype=np.float32)

    # ---- public API ----------------------------------------------------------------------
    def decode(self, frame: FrameInput, seed: int) -> dict[str, torch.Tensor]:
        """One frame → the encoder's inputs without the batch dimension:
        ``rgb_front (3,F,F)``, ``rgb_left/right/rear/center (3,S,S)`` float32 normalised,
        ``lidar (P,4)`` float32, ``num_points`` int64 scalar, ``velocity`` float32 scalar.
        ``seed`` (an int) drives the LiDAR subsampling only."""
        c = self.decode_crops(frame, seed)
        out = {k: self.normalise(v) for k, v in c.items() if k.startswith("rgb_")}
        out["lidar"] = torch.from_numpy(c["lidar"])
        out["num_points"] = torch.tensor(c["lidar"].shape[0], dtype=torch.int64)
        out["velocity"] = torch.tensor(c["speed"], dtype=torch.float32)
        return out

    def decode_crops(self, frame: FrameInput, seed: int) -> dict:
        """As :meth:`decode` before normalisation: ``rgb_*`` (H, W, 3) uint8 crops, ``lidar``
        (P, 4) float32 filtered points, ``speed`` float. (The training frame store keeps these,
        4× smaller than the normalised floats, and normalises exactly at load.)"""
        cameras = self._check_views(frame.cameras)
        speed = self._check_speed(frame.speed)
        points = self._check_lidar(frame.lidar)
        # headers only: nothing below decodes pixels until every view has passed
        opened = {v: self._open_view(v, cameras[v]) for v in CAMERA_VIEWS}
        if self.fast_jpeg:
            # DCT-domain downscale of the side views (the front stays native: the centre
            # view is a native crop of it)
            for v in ("left", "right", "rear"):
                if isinstance(opened[v], JpegImagePlugin.JpegImageFile):
                    opened[v].draft("RGB", self.side_resize_wh)
        for v in CAMERA_VIEWS:
            self._load(v, opened[v])

        front = opened["front"]
        if self.fast_jpeg:
            out = {"rgb_front": self._fast_view(front, self.front_resize_wh, self.front_box)}
            for v in ("left", "right", "rear"):
                out[f"rgb_{v}"] = self._fast_view(opened[v], self.side_resize_wh,
                                                  self.side_box)
        else:
            out = {"rgb_front": _resize_crop(front, self.front_resize_wh, self.front_box)}
            for v in ("left", "right", "rear"):
                out[f"rgb_{v}"] = _resize_crop(opened[v], self.side_resize_wh, self.side_box)
        out["rgb_center"] = np.asarray(front.crop(self.center_box))
        out["lidar"] = self._filter_lidar(points, seed)
        out["speed"] = speed
        return out

    @property
    def lut(self) -> np.ndarray:
        """(3, 256) float32: uint8 value → normalised value, per channel."""
        return self._lut

    @staticmethod
    def collate(frames: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Decoded frames → one encoder batch: images stacked, ``lidar (B,P,4)`` zero-padded
        to the largest cloud (at least one row), ``num_points (B,1)`` int64,
        ``velocity (B,1)`` float32."""
        if not frames:
            raise ValueError("collate: no frames")
        out: dict[str, torch.Tensor] = {}
        for v in ("front", "left", "right", "rear", "center"):
            out[f"rgb_{v}"] = torch.stack([f[f"rgb_{v}"] for f in frames])
        counts = [int(f["lidar"].shape[0]) for f in frames]
        lidar = torch.zeros(len(frames), max(max(counts), 1), 4, dtype=torch.float32)
        for i, (f, n) in enumerate(zip(frames, counts)):
            if n:
                lidar[i, :n] = f["lidar"]
        out["lidar"] = lidar
        out["num_points"] = torch.tensor([[int(f["num_points"])] for f in frames],
                                         dtype=torch.int64)
        out["velocity"] = torch.stack(
            [f["velocity"].reshape(()).to(torch.float32) for f in frames]).view(-1, 1)
        return out

    # ---- validation (cheap) --------------------------------------------------------------
    @staticmethod
    def _check_views(cameras) -> Mapping[str, ImageInput]:
        if not isinstance(cameras, Mapping):
            raise invalid("cameras", f"must map view names to images (expected {_EXPECTED_VIEWS})")
        for v in CAMERA_VIEWS:
            if v not in cameras:
                raise invalid(f"cameras.{v}",
                              f"missing camera view (expected {_EXPECTED_VIEWS})")
        extra = sorted(str(k) for k in cameras if k not in CAMERA_VIEWS)
        if extra:
            raise invalid(f"cameras.{extra[0]}",
                          f"unexpected camera view (expected {_EXPECTED_VIEWS})")
        return cameras

    @staticmethod
    def _check_speed(speed) -> float:
        try:
            s = float(speed)
        except (TypeError, ValueError):
            raise invalid("speed", f"must be a number, got {speed!r}") from None
        if not math.isfinite(s):
            raise invalid("speed", f"must be finite, got {s!r}")
        if s < 0:
            raise invalid("speed", f"must be >= 0, got {s!r}")
        if s > MAX_SPEED:
            raise invalid("speed", f"must be <= {MAX_SPEED:g} m/s, got {s!r}")
        return s

    @staticmethod
    def _check_lidar(data) -> np.ndarray:
        if data is None:
            data = b""
        n_bytes = len(data)
        if n_bytes % 16:
            raise invalid("lidar", f"{n_bytes} bytes is not a multiple of 16 "
                                   "(float32 x, y, z, intensity)")
        pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
        if not np.isfinite(pts).all():
            bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
            raise invalid("lidar", f"non-finite value in point {bad}")
        if pts.size and np.abs(pts).max() > MAX_LIDAR_ABS:
            bad = int(np.flatnonzero((np.abs(pts) > MAX_LIDAR_ABS).any(axis=1))[0])
            raise invalid("lidar", f"value out of range in point {bad} "
                                   f"(|x|, |y|, |z|, |intensity| must be <= {MAX_LIDAR_ABS:g})")
        return pts

    def _wrong_size(self, field: str, view: str, w: int, h: int):
        ew, eh = self.expected[view]
        return invalid(field, f"expected {ew}x{eh} (width x height), got {w}x{h}")

    def _open_view(self, view: str, img: ImageInput) -> Image.Image:
        """Checks one view without decoding its pixels; returns a PIL image whose pixels are
        loaded by `_load` (encoded) or already wrap the raw bytes (raw)."""
        field = f"cameras.{view}"
        if not isinstance(img, ImageInput) or (img.encoded is None) == (img.raw is None):
            raise invalid(field, "exactly one of encoded or raw must be set")
        ew, eh = self.expected[view]
        if img.raw is not None:
            h, w, c = int(img.height), int(img.width), int(img.channels)
            if c != 3:
                raise invalid(field, f"expected 3 channels (RGB), got {c}")
            if (w, h) != (ew, eh):
                raise self._wrong_size(field, view, w, h)
            n = len(img.raw)
            if n != h * w * c:
                raise invalid(field, f"raw data has {n} bytes, expected {h * w * c} "
                                     f"({h} x {w} x {c})")
            return Image.frombuffer("RGB", (w, h), bytes(img.raw), "raw", "RGB", 0, 1)

        data = bytes(img.encoded)
        if data.startswith(_JPEG_MAGIC):
            reader = JpegImagePlugin.JpegImageFile
        elif data.startswith(_PNG_MAGIC):
            reader = PngImagePlugin.PngImageFile
        else:
            raise invalid(field, "cannot decode image (expected JPEG or PNG)")
        try:
            # The format's own reader parses the header only (Image.open would try other
            # formats too, and turn some JPEGs into MPO).
            im = reader(io.BytesIO(data))
            w, h = im.size
            mode = im.mode
        except _OPEN_ERRORS:
            raise invalid(field, "cannot decode image (expected JPEG or PNG)") from None
        if w * h > BOMB_FACTOR * ew * eh or (w, h) != (ew, eh):
            raise self._wrong_size(field, view, w, h)
        if mode != "RGB":
            raise invalid(field, f"expected 3 channels (RGB), got {len(im.getbands())}")
        return im

    @staticmethod
    def _load(view: str, im: Image.Image) -> None:
        try:
            im.load()
        except _OPEN_ERRORS:
            raise invalid(f"cameras.{view}",
                          "cannot decode image (expected JPEG or PNG)") from None

    # ---- pre-processing ------------------------------------------------------------------
    def normalise(self, a: np.ndarray) -> torch.Tensor:
        """(H, W, 3) uint8 crop → (3, H, W) float32: ToTensor (/255) then ImageNet Normalize.

        Done with numpy table look-ups rather than torch ops: the result is bit-identical,
        and small torch ops can stall for milliseconds on OpenMP threads when the cores are
        busy (the model runs beside the codec)."""
        out = np.empty((3,) + a.shape[:2], dtype=np.float32)
        for c in range(3):
            np.take(self._lut[c], a[:, :, c], out=out[c])
        return torch.from_numpy(out)

    def _filter_lidar(self, pts: np.ndarray, seed: int) -> np.ndarray:
        """Ego points (|x| < ego_box and |y| < ego_box) removed, order kept; above max_points
        the LMDrive shuffle-and-truncate. ``pts`` is finite (checked). A fresh, writable,
        C-contiguous float32 array."""
        n = pts.shape[0]
        if n == 0:
            return np.zeros((0, 4), np.float32)
        pts = np.ascontiguousarray(pts, dtype="<f4")
        # |v| < b  <=>  (bits(v) & 0x7fffffff) < T for finite v (non-negative float32 values
        # order as their bit patterns); T reproduces numpy's `np.abs(pts) < b` exactly.
        u = pts.view(np.uint32)
        ax = np.bitwise_and(u[:, 0], np.uint32(0x7FFFFFFF))
        ay = np.bitwise_and(u[:, 1], np.uint32(0x7FFFFFFF))
        np.maximum(ax, ay, out=ax)
        keep = ax >= self._ego_bits                 # not ego: |x| >= b or |y| >= b
        rows = pts.view("V16").reshape(n)           # one 16-byte item per point
        kept = rows[keep]                           # one copy of the kept points
        m = kept.shape[0]
        if m > self.max_points:
            rng = np.random.default_rng(int(seed) % (1 << 64))
            kept = kept[rng.permutation(m)[:self.max_points]]
        return kept.view(np.float32).reshape(-1, 4)

    def _fast_view(self, im: Image.Image, wh: tuple[int, int],
                   box: tuple[int, int, int, int]) -> np.ndarray:
        """``fast_jpeg``: an integer box reduction (already done by libjpeg for drafted JPEGs)
        to at least the resize target, then the bilinear resize of the crop region only."""
        W, H = wh
        f = min(im.width // W, im.height // H)
        if f >= 2:
            im = im.reduce(f)
        sx, sy = im.width / W, im.height / H
        l, t, r, b = box
        return np.asarray(im.resize((r - l, b - t), Image.Resampling.BILINEAR,
                                    box=(l * sx, t * sy, r * sx, b * sy)))


def _abs_threshold_bits(b: float) -> np.uint32:
    """The smallest float32 bit pattern (sign cleared) whose value v has ``not (v < b)`` as
    numpy evaluates ``np.abs(float32 array) < b``: |v| < b <=> bits(|v|) < this."""
    if not (np.zeros(1, np.float32) < b)[0]:
        return np.uint32(0)                         # b <= 0 (or NaN): nothing is ego
    if not (np.full(1, np.finfo(np.float32).max, np.float32) < b)[0]:
        t = np.float32(min(b, float(np.finfo(np.float32).max)))
        bits = int(np.frombuffer(t.tobytes(), np.uint32)[0])
        cand = np.arange(max(bits - 2, 0), bits + 3, dtype=np.uint32)
        below = cand.view(np.float32) < b
        return np.uint32(cand[np.argmin(below)])    # first candidate not below b
    return np.uint32(0x7F800000)                    # b beyond float32: every finite v is ego


def _resize_crop(im: Image.Image, wh: tuple[int, int],
                 box: tuple[int, int, int, int]) -> np.ndarray:
    """``np.asarray(im.resize(wh, BILINEAR).crop(box))``, byte for byte, with less work.

    PIL resamples in two separable passes, horizontal then vertical, through an 8-bit
    intermediate; each pass's coefficients depend only on (input size, output size) of its
    axis. Doing the passes as two resize calls gives the same bytes; dropping the columns
    outside the crop between them leaves every kept output pixel's inputs untouched."""
    W, H = wh
    l, t, r, b = box
    w0, h0 = im.size
    bl = Image.Resampling.BILINEAR
    if W != w0:
        im = im.resize((W, h0), bl)                 # horizontal pass only
    im = im.crop((l, 0, r, h0))                     # the crop's columns
    if H != h0:
        im = im.resize((r - l, H), bl)              # vertical pass only
    return np.asarray(im.crop((0, t, r - l, b)))
