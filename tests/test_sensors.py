"""vldrive.sensors: payload validation, LMDrive pre-processing, LiDAR filtering, collation."""
from __future__ import annotations

import dataclasses
import io
import struct
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from vldrive import sensors as codec_mod
from vldrive.sensors import (FrameInput, ImageInput, SensorCodec, center_crop_box, raw_image, resized_size)
from sim.client import encode_image, lidar_bytes
from vldrive.errors import FieldError
from vldrive.config import VLDriveConfig
from vldrive.encoder import LMDriveEncoder

MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
SIDES = ("left", "right", "rear")


@pytest.fixture(scope="module")
def tiny_cfg():
    return VLDriveConfig.from_name("vldrive-tiny")


@pytest.fixture(scope="module")
def lm_cfg():
    return VLDriveConfig().validate()        # LMDrive's sizes: 800x600 front, 400x300 sides


@pytest.fixture(scope="module")
def tiny(tiny_cfg):
    return SensorCodec(tiny_cfg)


@pytest.fixture(scope="module")
def lm(lm_cfg):
    return SensorCodec(lm_cfg)


# --- helpers --------------------------------------------------------------------------------

def noise_image(w, h, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def smooth_image(w, h, seed=0):
    """Low-frequency content, so that JPEG stays close to the original."""
    rng = np.random.default_rng(seed)
    low = rng.integers(0, 256, (4, 5, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(low).resize((w, h), Image.Resampling.BICUBIC))


def coord_image(w, h):
    """Every pixel encodes its own coordinates: R = x mod 256, G = y mod 256,
    B = 16 * (x // 256) + (y // 256)."""
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x % 256, y % 256, 16 * (x // 256) + y // 256], axis=-1).astype(np.uint8)


def sizes(cfg):
    sn = cfg.sensors
    return (sn.front_width, sn.front_height), (sn.side_width, sn.side_height)


def frame_arrays(cfg, maker=noise_image, seed=0):
    (fw, fh), (sw, sh) = sizes(cfg)
    arrs = {"front": maker(fw, fh, seed)}
    for i, v in enumerate(SIDES):
        arrs[v] = maker(sw, sh, seed + 1 + i)
    return arrs


def frame(cams, points=None, speed=3.0):
    pts = np.zeros((0, 4), np.float32) if points is None else points
    return FrameInput(cameras=cams, lidar=lidar_bytes(pts), speed=speed)


def png_cams(arrs):
    return {v: ImageInput(encoded=encode_image(a, image_format="png")) for v, a in arrs.items()}


def raw_cams(arrs):
    return {v: raw_image(a) for v, a in arrs.items()}


def jpeg_cams(arrs, quality=95):
    return {v: ImageInput(encoded=encode_image(a, quality=quality)) for v, a in arrs.items()}


def ref_normalise(crop_u8):
    """Straightforward ToTensor + Normalize: (H, W, 3) uint8 -> (3, H, W) float32."""
    x = crop_u8.astype(np.float32) / np.float32(255.0)
    return ((x - MEAN) / STD).transpose(2, 0, 1)


def ref_view(arr, short, crop):
    """Independent LMDrive transform: resize the short side (PIL bilinear, long side rounded
    to LMDrive's documented 341×256 / 195×146) + CenterCrop + Normalize."""
    h, w = arr.shape[:2]
    if short is not None:
        if w <= h:
            nw, nh = short, round(short * h / w)
        else:
            nw, nh = round(short * w / h), short
        arr = np.asarray(Image.fromarray(arr).resize((nw, nh), Image.BILINEAR))
    h, w = arr.shape[:2]
    top = int(round((h - crop) / 2.0))
    left = int(round((w - crop) / 2.0))
    return ref_normalise(arr[top:top + crop, left:left + crop])


def denormalise(t):
    """(3, H, W) normalised -> (H, W, 3) uint8 (exact for un-resized crops)."""
    x = t.numpy().transpose(1, 2, 0) * STD + MEAN
    return np.rint(x * 255.0).astype(np.uint8)


def raises_invalid(fn, message, field=None):
    with pytest.raises(FieldError) as ei:
        fn()
    err = ei.value
    assert isinstance(err, ValueError)           # the core's errors are ValueErrors
    assert err.message == message == str(err)
    if field is not None:
        assert err.field == field
    return err


# --- geometry -------------------------------------------------------------------------------

def test_geometry_helpers():
    # LMDrive: 800x600 front -> 341x256 -> 224 crop; 400x300 sides -> 195x146 -> 128 crop
    assert resized_size(800, 600, 256) == (341, 256)
    assert resized_size(1200, 900, 256) == (341, 256)
    assert resized_size(400, 300, 146) == (195, 146)
    assert resized_size(300, 400, 146) == (146, 195)       # portrait: width is the short side
    assert center_crop_box(341, 256, 224) == (58, 16, 282, 240)   # round(58.5) == 58
    assert center_crop_box(195, 146, 128) == (34, 9, 162, 137)
    assert center_crop_box(800, 600, 128) == (336, 236, 464, 364)
    # tiny: 200x150 -> 97x73 -> 64; 100x75 -> 49x37 -> 32; centre 32 of 200x150
    assert resized_size(200, 150, 73) == (97, 73)
    assert resized_size(100, 75, 37) == (49, 37)
    assert center_crop_box(97, 73, 64) == (16, 4, 80, 68)
    assert center_crop_box(49, 37, 32) == (8, 2, 40, 34)
    assert center_crop_box(200, 150, 32) == (84, 59, 116, 91)


def test_output_shapes_and_dtypes(tiny, tiny_cfg):
    arrs = frame_arrays(tiny_cfg)
    pts = np.array([[5.0, 5.0, 0.0, 0.5], [10.0, -3.0, 1.0, 0.1]], np.float32)
    out = tiny.decode(frame(png_cams(arrs), pts, speed=4.2), seed=0)
    F, S = tiny_cfg.encoder.front_size, tiny_cfg.encoder.side_size
    assert set(out) == {"rgb_front", "rgb_left", "rgb_right", "rgb_rear", "rgb_center",
                        "lidar", "num_points", "velocity"}
    assert out["rgb_front"].shape == (3, F, F)
    for v in ("left", "right", "rear", "center"):
        assert out[f"rgb_{v}"].shape == (3, S, S)
    for k in ("rgb_front", "rgb_left", "rgb_right", "rgb_rear", "rgb_center"):
        assert out[k].dtype == torch.float32 and out[k].is_contiguous()
    assert out["lidar"].shape == (2, 4) and out["lidar"].dtype == torch.float32
    assert out["num_points"].shape == () and out["num_points"].dtype == torch.int64
    assert int(out["num_points"]) == 2
    assert out["velocity"].shape == () and out["velocity"].dtype == torch.float32
    assert out["velocity"].item() == pytest.approx(4.2, abs=1e-6)


# --- encodings ------------------------------------------------------------------------------

@pytest.mark.parametrize("which", ["tiny", "lm"])
def test_png_equals_raw_and_jpeg_is_close(which, request):
    cfg = request.getfixturevalue(f"{which}_cfg")
    codec = request.getfixturevalue(which)
    arrs = frame_arrays(cfg, maker=smooth_image, seed=3)
    a = codec.decode(frame(png_cams(arrs)), seed=0)
    b = codec.decode(frame(raw_cams(arrs)), seed=0)
    c = codec.decode(frame(jpeg_cams(arrs, quality=95)), seed=0)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    for k in ("rgb_front", "rgb_left", "rgb_right", "rgb_rear", "rgb_center"):
        # one uint8 level is ~0.017 in normalised units
        assert (a[k] - c[k]).abs().mean().item() < 0.05, k
        assert (a[k] - c[k]).abs().max().item() < 0.5, k


def test_raw_accepts_bytearray_and_memoryview(tiny, tiny_cfg):
    arrs = frame_arrays(tiny_cfg)
    ref = tiny.decode(frame(raw_cams(arrs)), 0)
    cams = raw_cams(arrs)
    cams["left"] = dataclasses.replace(cams["left"], raw=bytearray(cams["left"].raw))
    cams["rear"] = dataclasses.replace(cams["rear"], raw=memoryview(cams["rear"].raw))
    cams["front"] = ImageInput(encoded=bytearray(encode_image(arrs["front"], image_format="png")))
    out = tiny.decode(frame(cams), 0)
    for k in ref:
        assert torch.equal(ref[k], out[k])


# --- pre-processing geometry ----------------------------------------------------------------

@pytest.mark.parametrize("which", ["tiny", "lm"])
def test_matches_independent_pipeline(which, request):
    cfg = request.getfixturevalue(f"{which}_cfg")
    codec = request.getfixturevalue(which)
    sn, e = cfg.sensors, cfg.encoder
    arrs = frame_arrays(cfg, maker=noise_image, seed=7)
    out = codec.decode(frame(png_cams(arrs)), seed=0)
    exp = {"rgb_front": ref_view(arrs["front"], sn.front_resize, e.front_size),
           "rgb_center": ref_view(arrs["front"], None, e.side_size)}
    for v in SIDES:
        exp[f"rgb_{v}"] = ref_view(arrs[v], sn.side_resize, e.side_size)
    for k, want in exp.items():
        np.testing.assert_allclose(out[k].numpy(), want, rtol=0, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("which", ["tiny", "lm"])
def test_center_view_is_unresized_native_crop(which, request):
    cfg = request.getfixturevalue(f"{which}_cfg")
    codec = request.getfixturevalue(which)
    (fw, fh), (sw, sh) = sizes(cfg)
    S = cfg.encoder.side_size
    arrs = frame_arrays(cfg)
    arrs["front"] = coord_image(fw, fh)
    out = codec.decode(frame(raw_cams(arrs)), seed=0)
    px = denormalise(out["rgb_center"]).astype(int)           # (S, S, 3)
    x = px[..., 0] + 256 * (px[..., 2] // 16)
    y = px[..., 1] + 256 * (px[..., 2] % 16)
    top, left = int(round((fh - S) / 2.0)), int(round((fw - S) / 2.0))
    yy, xx = np.mgrid[top:top + S, left:left + S]
    assert np.array_equal(x, xx) and np.array_equal(y, yy)
    if which == "lm":
        assert (left, top) == (336, 236)


@pytest.mark.parametrize("which", ["tiny", "lm"])
def test_front_and_side_crop_content(which, request):
    """A red square at the native centre lands at the centre of the resized crop; a green
    square near the left edge falls outside the crop of the (wider than tall) image."""
    cfg = request.getfixturevalue(f"{which}_cfg")
    codec = request.getfixturevalue(which)
    (fw, fh), (sw, sh) = sizes(cfg)
    F, S = cfg.encoder.front_size, cfg.encoder.side_size

    def marked(w, h):
        a = np.full((h, w, 3), 128, np.uint8)
        r = max(h // 10, 3)
        a[h // 2 - r:h // 2 + r, w // 2 - r:w // 2 + r] = (255, 0, 0)
        a[h // 2 - r:h // 2 + r, 0:2 * r] = (0, 255, 0)
        return a

    arrs = {"front": marked(fw, fh), **{v: marked(sw, sh) for v in SIDES}}
    out = codec.decode(frame(raw_cams(arrs)), seed=0)
    for key, crop in (("rgb_front", F), ("rgb_left", S), ("rgb_right", S), ("rgb_rear", S)):
        px = denormalise(out[key]).astype(int)
        red = (px[..., 0] > 200) & (px[..., 1] < 60) & (px[..., 2] < 60)
        green = (px[..., 1] > 200) & (px[..., 0] < 60)
        assert red.any() and not green.any(), key
        ys, xs = np.nonzero(red)
        assert abs(ys.mean() - (crop - 1) / 2) <= 1.0, key
        assert abs(xs.mean() - (crop - 1) / 2) <= 1.0, key
    # the centre view is cut from the native front (no resize): the whole red square, crisp
    # (exactly (2r)^2 pure red pixels), centred in the crop
    c = denormalise(out["rgb_center"]).astype(int)
    r = max(fh // 10, 3)
    assert 2 * r <= S
    red = (c[..., 0] == 255) & (c[..., 1] == 0) & (c[..., 2] == 0)
    assert red.sum() == (2 * r) ** 2
    assert ((c == 128).all(-1) | red).all()
    ys, xs = np.nonzero(red)
    assert abs(ys.mean() - (S - 1) / 2) <= 1.0 and abs(xs.mean() - (S - 1) / 2) <= 1.0


# --- LiDAR ----------------------------------------------------------------------------------

def _rows(a):
    return {tuple(r) for r in np.asarray(a, dtype=np.float32).tolist()}


def test_lidar_ego_points_removed(tiny, tiny_cfg):
    b = tiny_cfg.sensors.ego_box
    pts = np.array([
        [0.0, 0.0, 0.0, 1.0],          # ego
        [1.1, -1.1, 1.0, 0.2],         # ego
        [-1.19, 1.19, -2.0, 0.3],      # ego
        [b, 0.0, 0.0, 0.4],            # on the box edge: kept (strict <)
        [0.5, 20.0, 0.0, 0.5],         # |x| small but |y| large: kept
        [-15.0, 0.3, 0.0, 0.6],        # |y| small but |x| large: kept
        [10.0, 10.0, 1.5, 0.7],        # kept
    ], np.float32)
    arrs = frame_arrays(tiny_cfg)
    out = tiny.decode(frame(raw_cams(arrs), pts), seed=0)
    assert torch.equal(out["lidar"], torch.from_numpy(pts[3:]))      # order kept
    assert int(out["num_points"]) == 4


def test_lidar_subsampled_reproducibly(tiny, tiny_cfg):
    rng = np.random.default_rng(11)
    M = tiny_cfg.encoder.max_points
    n = M + 5000
    pts = np.concatenate([
        rng.uniform(-30, 30, (n, 4)).astype(np.float32),
        rng.uniform(-1.0, 1.0, (300, 4)).astype(np.float32),            # ego: removed first
    ])
    pts = pts[rng.permutation(len(pts))]
    cams = raw_cams(frame_arrays(tiny_cfg))
    ego = (np.abs(pts[:, 0]) < 1.2) & (np.abs(pts[:, 1]) < 1.2)
    kept = pts[~ego]
    assert len(kept) > M
    a = tiny.decode(frame(cams, pts), seed=5)
    b = tiny.decode(frame(cams, pts), seed=5)
    c = tiny.decode(frame(cams, pts), seed=6)
    assert a["lidar"].shape == (M, 4) and int(a["num_points"]) == M
    assert torch.equal(a["lidar"], b["lidar"])
    assert not torch.equal(a["lidar"], c["lidar"])
    # LMDrive: shuffle (permutation from a seeded Generator), then keep the first M
    want = kept[np.random.default_rng(5).permutation(len(kept))[:M]]
    assert np.array_equal(a["lidar"].numpy(), want)
    rows = _rows(a["lidar"].numpy())
    assert len(rows) == M                      # no point drawn twice
    assert rows <= _rows(kept)                 # every kept point is an input, non-ego point


def test_lidar_small_max_points(tiny_cfg):
    cfg = tiny_cfg.replace(encoder=dataclasses.replace(tiny_cfg.encoder, max_points=10))
    codec = SensorCodec(cfg)
    pts = np.random.default_rng(0).uniform(5, 20, (50, 4)).astype(np.float32)
    cams = raw_cams(frame_arrays(cfg))
    outs = [codec.decode(frame(cams, pts), seed=s)["lidar"].numpy() for s in range(4)]
    assert all(o.shape == (10, 4) and _rows(o) <= _rows(pts) for o in outs)
    assert len({o.tobytes() for o in outs}) == 4
    exact = codec.decode(frame(cams, pts[:10]), seed=0)["lidar"].numpy()
    assert np.array_equal(exact, pts[:10])     # at the limit: nothing dropped, order kept


def test_lidar_empty_and_all_ego(tiny, tiny_cfg):
    cams = raw_cams(frame_arrays(tiny_cfg))
    for pts in (np.zeros((0, 4), np.float32),
                np.array([[0.1, 0.2, 0.0, 1.0], [-0.5, 0.9, 1.0, 0.0]], np.float32)):
        out = tiny.decode(frame(cams, pts), seed=0)
        assert out["lidar"].shape == (0, 4) and int(out["num_points"]) == 0
    out = tiny.decode(FrameInput(cams, b"", 0.0), seed=0)
    assert out["lidar"].shape == (0, 4)


def test_lidar_is_little_endian(tiny, tiny_cfg):
    pts = np.array([[3.5, -7.25, 0.5, 0.125]], dtype=np.float32)
    be = pts.astype(">f4").tobytes()
    le = pts.astype("<f4").tobytes()
    cams = raw_cams(frame_arrays(tiny_cfg))
    assert tiny.decode(FrameInput(cams, le, 1.0), 0)["lidar"].tolist() == pts.tolist()
    assert tiny.decode(FrameInput(cams, be, 1.0), 0)["lidar"].tolist() != pts.tolist()


# --- validation -----------------------------------------------------------------------------

VIEWS_MSG = "(expected front, left, right, rear)"
UNDECODABLE = "cameras.left: cannot decode image (expected JPEG or PNG)"


@pytest.fixture(scope="module")
def lm_good(lm_cfg):
    """Valid LMDrive-size cameras (PNG front, JPEG sides) and a small cloud."""
    arrs = frame_arrays(lm_cfg, maker=smooth_image)
    cams = {"front": ImageInput(encoded=encode_image(arrs["front"], image_format="png"))}
    cams.update({v: ImageInput(encoded=encode_image(arrs[v])) for v in SIDES})
    pts = np.array([[5.0, 5.0, 0.0, 0.5]] * 8, np.float32)
    return cams, pts


def with_view(cams, view, img):
    c = dict(cams)
    c[view] = img
    return c


def pil_bytes(img, fmt, **kw):
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kw)
    return buf.getvalue()


def test_good_lmdrive_frame_decodes(lm, lm_good):
    cams, pts = lm_good
    out = lm.decode(frame(cams, pts), seed=0)
    assert out["rgb_front"].shape == (3, 224, 224) and out["rgb_rear"].shape == (3, 128, 128)


def test_missing_and_extra_views(lm, lm_good):
    cams, pts = lm_good
    no_front = {k: v for k, v in cams.items() if k != "front"}
    raises_invalid(lambda: lm.decode(frame(no_front, pts), 0),
                   f"cameras.front: missing camera view {VIEWS_MSG}", "cameras.front")
    no_rear = {k: v for k, v in cams.items() if k != "rear"}
    raises_invalid(lambda: lm.decode(frame(no_rear, pts), 0),
                   f"cameras.rear: missing camera view {VIEWS_MSG}")
    extra = with_view(cams, "top", cams["left"])
    raises_invalid(lambda: lm.decode(frame(extra, pts), 0),
                   f"cameras.top: unexpected camera view {VIEWS_MSG}", "cameras.top")
    # names are exact: "Front" is not "front"
    renamed = {("Front" if k == "front" else k): v for k, v in cams.items()}
    raises_invalid(lambda: lm.decode(frame(renamed, pts), 0),
                   f"cameras.front: missing camera view {VIEWS_MSG}")


def test_exactly_one_of_encoded_or_raw(lm, lm_good, lm_cfg):
    cams, pts = lm_good
    msg = "cameras.left: exactly one of encoded or raw must be set"
    raw = raw_image(smooth_image(400, 300))
    both = ImageInput(encoded=cams["left"].encoded, raw=raw.raw, height=300, width=400,
                      channels=3)
    for img in (ImageInput(), both):
        raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", img), pts), 0), msg,
                       "cameras.left")


@pytest.mark.parametrize("kind", ["garbage", "empty", "gif", "bmp", "tiff", "truncated_jpeg",
                                  "truncated_png", "jpeg_magic_only"])
def test_undecodable(lm, lm_good, kind):
    cams, pts = lm_good
    rgb = Image.fromarray(smooth_image(400, 300))
    data = {
        "garbage": lambda: b"definitely not an image",
        "empty": lambda: b"",
        "gif": lambda: pil_bytes(rgb, "GIF"),
        "bmp": lambda: pil_bytes(rgb, "BMP"),
        "tiff": lambda: pil_bytes(rgb, "TIFF"),
        "truncated_jpeg": lambda: (lambda b: b[:len(b) // 2])(encode_image(np.asarray(rgb))),
        "truncated_png": lambda: (lambda b: b[:len(b) // 2])(encode_image(np.asarray(rgb), image_format="png")),
        "jpeg_magic_only": lambda: b"\xff\xd8\xff\xe0" + b"\x00" * 20,
    }[kind]()
    img = ImageInput(encoded=data)
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", img), pts), 0),
                   UNDECODABLE, "cameras.left")


def test_wrong_size(lm, lm_good):
    cams, pts = lm_good
    msg = "cameras.left: expected 400x300 (width x height), got 640x480"
    for img in (ImageInput(encoded=encode_image(smooth_image(640, 480))),
                ImageInput(encoded=encode_image(smooth_image(640, 480), image_format="png")),
                raw_image(smooth_image(640, 480))):
        raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", img), pts), 0), msg)
    # transposed sizes are wrong too
    img = ImageInput(encoded=encode_image(smooth_image(300, 400), image_format="png"))
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", img), pts), 0),
                   "cameras.left: expected 400x300 (width x height), got 300x400")
    # the front expects its own size
    img = ImageInput(encoded=encode_image(smooth_image(400, 300)))
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "front", img), pts), 0),
                   "cameras.front: expected 800x600 (width x height), got 400x300")


@pytest.mark.parametrize("mode,channels,fmt", [
    ("L", 1, "JPEG"), ("L", 1, "PNG"), ("LA", 2, "PNG"), ("RGBA", 4, "PNG"), ("P", 1, "PNG"),
    ("CMYK", 4, "JPEG"), ("I;16", 1, "PNG"), ("1", 1, "PNG"),
])
def test_wrong_channels_encoded(lm, lm_good, mode, channels, fmt):
    cams, pts = lm_good
    img = Image.fromarray(smooth_image(400, 300)).convert(mode if mode != "I;16" else "I")
    if mode == "I;16":
        img = img.convert("I;16")
    data = pil_bytes(img, fmt)
    raises_invalid(
        lambda: lm.decode(frame(with_view(cams, "left", ImageInput(encoded=data)), pts), 0),
        f"cameras.left: expected 3 channels (RGB), got {channels}", "cameras.left")


def test_wrong_channels_and_length_raw(lm, lm_good):
    cams, pts = lm_good
    gray = raw_image(smooth_image(400, 300)[..., 0])
    assert gray.channels == 1
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", gray), pts), 0),
                   "cameras.left: expected 3 channels (RGB), got 1")
    rgba = raw_image(np.zeros((300, 400, 4), np.uint8))
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", rgba), pts), 0),
                   "cameras.left: expected 3 channels (RGB), got 4")
    short = ImageInput(raw=b"0123456789", height=300, width=400, channels=3)
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", short), pts), 0),
                   "cameras.left: raw data has 10 bytes, expected 360000 (300 x 400 x 3)")
    long = ImageInput(raw=bytes(360001), height=300, width=400, channels=3)
    raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", long), pts), 0),
                   "cameras.left: raw data has 360001 bytes, expected 360000 (300 x 400 x 3)")


def test_lidar_errors(lm, lm_good):
    cams, _ = lm_good
    raises_invalid(lambda: lm.decode(FrameInput(cams, bytes(13), 1.0), 0),
                   "lidar: 13 bytes is not a multiple of 16 (float32 x, y, z, intensity)",
                   "lidar")
    pts = np.ones((8, 4), np.float32) * 5
    pts[3, 2] = np.nan
    pts[5, 0] = np.inf
    raises_invalid(lambda: lm.decode(frame(cams, pts), 0), "lidar: non-finite value in point 3")
    pts = np.ones((8, 4), np.float32) * 5
    pts[0, 3] = -np.inf
    raises_invalid(lambda: lm.decode(frame(cams, pts), 0), "lidar: non-finite value in point 0")


def test_speed_errors(lm, lm_good):
    cams, pts = lm_good
    raises_invalid(lambda: lm.decode(frame(cams, pts, speed=float("nan")), 0),
                   "speed: must be finite, got nan", "speed")
    raises_invalid(lambda: lm.decode(frame(cams, pts, speed=float("inf")), 0),
                   "speed: must be finite, got inf")
    raises_invalid(lambda: lm.decode(frame(cams, pts, speed=-1.0), 0),
                   "speed: must be >= 0, got -1.0")
    out = lm.decode(frame(cams, pts, speed=0.0), 0)
    assert out["velocity"].item() == 0.0


def _png_with_header(w, h):
    """A PNG whose IHDR claims w x h RGB, with a few garbage bytes of image data."""
    def chunk(kind, body):
        return (struct.pack(">I", len(body)) + kind + body
                + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b""))


def _jpeg_with_header(w, h):
    """A small real JPEG with its SOF0 frame size patched to w x h."""
    data = bytearray(encode_image(smooth_image(16, 16)))
    i = data.index(b"\xff\xc0")
    data[i + 5:i + 9] = struct.pack(">HH", h, w)
    return bytes(data)


def test_decompression_bomb_rejected_from_header(lm, lm_good, monkeypatch):
    cams, pts = lm_good
    loads = []
    monkeypatch.setattr(SensorCodec, "_load",
                        staticmethod(lambda view, im: loads.append(view)))
    for data, (w, h) in ((_png_with_header(30000, 30000), (30000, 30000)),
                         (_jpeg_with_header(20000, 15000), (20000, 15000)),
                         (_png_with_header(1600, 1200), (1600, 1200))):
        img = ImageInput(encoded=data)
        raises_invalid(lambda: lm.decode(frame(with_view(cams, "left", img), pts), 0),
                       f"cameras.left: expected 400x300 (width x height), got {w}x{h}")
    assert loads == []                          # no pixel was decoded


def test_validation_happens_before_decoding(lm, lm_good, monkeypatch):
    cams, pts = lm_good
    loads = []
    monkeypatch.setattr(SensorCodec, "_load",
                        staticmethod(lambda view, im: loads.append(view)))
    bad_rear = with_view(cams, "rear", ImageInput(encoded=encode_image(smooth_image(64, 48))))
    raises_invalid(lambda: lm.decode(frame(bad_rear, pts), 0),
                   "cameras.rear: expected 400x300 (width x height), got 64x48")
    raises_invalid(lambda: lm.decode(frame(cams, pts, speed=-2.5), 0),
                   "speed: must be >= 0, got -2.5")
    raises_invalid(lambda: lm.decode(FrameInput(cams, bytes(20), 1.0), 0),
                   "lidar: 20 bytes is not a multiple of 16 (float32 x, y, z, intensity)")
    assert loads == []


def test_field_error_shape(lm, lm_good):
    # the core's error names the field; the service maps it to 422 INVALID_ARGUMENT with the
    # same field and message (tests/test_service_rest.py, tests/test_service_grpc.py)
    cams, pts = lm_good
    err = raises_invalid(lambda: lm.decode(frame(cams, pts, speed=-1.0), 0),
                         "speed: must be >= 0, got -1.0", field="speed")
    assert (err.field, err.message) == ("speed", "speed: must be >= 0, got -1.0")


# --- helpers and module hygiene -------------------------------------------------------------

def test_helpers_round_trip():
    a = noise_image(40, 30)
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(encode_image(a, image_format="png")))), a)
    j = np.asarray(Image.open(io.BytesIO(encode_image(smooth_image(40, 30), quality=95))))
    assert j.shape == (30, 40, 3)
    r = raw_image(a)
    assert (r.height, r.width, r.channels, r.encoded) == (30, 40, 3, None)
    assert r.raw == a.tobytes()
    with pytest.raises(ValueError):
        raw_image(a.astype(np.float32))


def test_codec_has_no_transport_imports():
    src = open(codec_mod.__file__).read()
    for name in ("fastapi", "grpc", "google.protobuf", "starlette"):
        assert f"import {name}" not in src and f"from {name}" not in src


# --- collate and the encoder ----------------------------------------------------------------

def test_collate_pads_lidar(tiny, tiny_cfg):
    rng = np.random.default_rng(2)
    clouds = [rng.uniform(2, 20, (n, 4)).astype(np.float32) for n in (7, 0, 12)]
    frames = [tiny.decode(frame(raw_cams(frame_arrays(tiny_cfg, seed=i)), c, speed=float(i)),
                          seed=i) for i, c in enumerate(clouds)]
    b = SensorCodec.collate(frames)
    assert b["lidar"].shape == (3, 12, 4)
    assert b["num_points"].dtype == torch.int64 and b["num_points"].tolist() == [[7], [0], [12]]
    assert b["velocity"].shape == (3, 1) and b["velocity"].dtype == torch.float32
    assert b["velocity"].flatten().tolist() == [0.0, 1.0, 2.0]
    for i, c in enumerate(clouds):
        n = len(c)
        assert torch.equal(b["lidar"][i, :n], torch.from_numpy(c))
        assert (b["lidar"][i, n:] == 0).all()
        for k in ("rgb_front", "rgb_left", "rgb_right", "rgb_rear", "rgb_center"):
            assert torch.equal(b[k][i], frames[i][k])
    empty = SensorCodec.collate([frames[1]])
    assert empty["lidar"].shape == (1, 1, 4) and empty["num_points"].tolist() == [[0]]
    with pytest.raises(ValueError):
        SensorCodec.collate([])


def test_batched_encoder_equals_each_frame_alone(tiny, tiny_cfg):
    torch.manual_seed(0)
    enc = LMDriveEncoder(tiny_cfg.encoder).eval()
    rng = np.random.default_rng(4)
    e = tiny_cfg.encoder
    clouds = []
    for n in (3000, 0, 800, 5000):
        x = rng.uniform(e.lidar_x_range[0], e.lidar_x_range[1], n)
        y = rng.uniform(e.lidar_y_range[0], e.lidar_y_range[1], n)
        z = rng.uniform(-2.5, 1.0, n)
        it = rng.uniform(0, 1, n)
        clouds.append(np.stack([x, y, z, it], 1).astype(np.float32))
    frames = []
    for i, c in enumerate(clouds):
        arrs = frame_arrays(tiny_cfg, maker=noise_image, seed=10 * i)
        cams = jpeg_cams(arrs) if i % 2 else png_cams(arrs)
        frames.append(tiny.decode(frame(cams, c, speed=1.5 * i), seed=i))
    with torch.no_grad():
        batched = enc(SensorCodec.collate(frames))
        assert batched.shape == (4, e.n_tokens, e.d_model)
        for i, f in enumerate(frames):
            alone = enc(SensorCodec.collate([f]))
            assert torch.allclose(batched[i:i + 1], alone, atol=1e-5, rtol=0), i
    assert torch.isfinite(batched).all()


# --- the exact path is byte-for-byte the straightforward pipeline; the fast_jpeg option -------

@pytest.fixture(scope="module")
def mini_cfg():
    return VLDriveConfig.from_name("vldrive-mini")     # the shipped model: 400x300 / 200x150


def ref_crop_u8(data_or_arr, short, crop):
    """Reference: PIL full decode (JPEG / PNG) or the raw array -> PIL bilinear resize of the
    short side -> centre crop, as (H, W, 3) uint8 (no resize when ``short`` is None)."""
    if isinstance(data_or_arr, (bytes, bytearray)):
        im = Image.open(io.BytesIO(bytes(data_or_arr)))
        im.load()
    else:
        im = Image.fromarray(data_or_arr)
    if short is not None:
        nw, nh = resized_size(im.width, im.height, short)
        im = im.resize((nw, nh), Image.BILINEAR)
    return np.asarray(im.crop(center_box_of(im, crop)))


def center_box_of(im, crop):
    top = int(round((im.height - crop) / 2.0))
    left = int(round((im.width - crop) / 2.0))
    return left, top, left + crop, top + crop


def _ref_frame(cfg, payloads):
    sn, e = cfg.sensors, cfg.encoder
    want = {"rgb_front": ref_crop_u8(payloads["front"], sn.front_resize, e.front_size),
            "rgb_center": ref_crop_u8(payloads["front"], None, e.side_size)}
    for v in SIDES:
        want[f"rgb_{v}"] = ref_crop_u8(payloads[v], sn.side_resize, e.side_size)
    return want


@pytest.mark.parametrize("which", ["tiny", "lm", "mini"])
@pytest.mark.parametrize("maker", [noise_image, smooth_image])
def test_exact_path_is_bit_identical_to_reference(which, maker, request):
    cfg = request.getfixturevalue(f"{which}_cfg")
    codec = SensorCodec(cfg)
    for seed in range(3):
        arrs = frame_arrays(cfg, maker=maker, seed=seed)
        jpegs = {v: encode_image(a, quality=90) for v, a in arrs.items()}
        for cams, payloads in (({v: ImageInput(encoded=b) for v, b in jpegs.items()}, jpegs),
                               (png_cams(arrs), arrs), (raw_cams(arrs), arrs)):
            want = _ref_frame(cfg, payloads)
            crops = codec.decode_crops(frame(cams), seed=0)
            out = codec.decode(frame(cams), seed=0)
            for k, w in want.items():
                assert crops[k].dtype == np.uint8 and np.array_equal(crops[k], w), k
                assert np.array_equal(out[k].numpy(), ref_normalise(w)), k   # bit-identical


def _ref_filter(pts, b, max_points, seed):
    ego = (np.abs(pts[:, 0]) < b) & (np.abs(pts[:, 1]) < b)
    kept = pts[~ego]
    if kept.shape[0] > max_points:
        kept = kept[np.random.default_rng(seed).permutation(kept.shape[0])[:max_points]]
    return kept


@pytest.mark.parametrize("ego_box", [1.2, 1.3, 0.3, 2.0, 0.0])
def test_lidar_filter_matches_reference_at_the_box_edge(tiny_cfg, ego_box):
    cfg = tiny_cfg.replace(sensors=dataclasses.replace(tiny_cfg.sensors, ego_box=ego_box),
                           encoder=dataclasses.replace(tiny_cfg.encoder, max_points=3000))
    codec = SensorCodec(cfg)
    rng = np.random.default_rng(1)
    b32 = np.float32(abs(ego_box))
    edge = np.array([np.nextafter(b32, np.float32(0)), b32, np.nextafter(b32, np.float32(9)),
                     0.0, -0.0, np.float32(ego_box)], np.float32)
    xy = np.concatenate([rng.choice(edge, (2000, 2)) * rng.choice([-1, 1], (2000, 2)),
                         rng.uniform(-3, 3, (2000, 2))]).astype(np.float32)
    pts = np.concatenate([xy, rng.uniform(-2, 2, (4000, 2)).astype(np.float32)], axis=1)
    pts = pts[rng.permutation(len(pts))]
    cams = raw_cams(frame_arrays(cfg))
    for seed, cloud in ((0, pts), (3, pts[:2500]), (1, pts[:0])):
        got = codec.decode_crops(frame(cams, cloud), seed=seed)["lidar"]
        want = _ref_filter(cloud, cfg.sensors.ego_box, 3000, seed)
        assert got.dtype == np.float32 and got.flags.c_contiguous and got.flags.writeable
        assert got.shape == want.shape and np.array_equal(got, want)


@pytest.mark.parametrize("which", ["tiny", "lm", "mini"])
def test_fast_jpeg_is_close_and_centre_exact(which, request):
    cfg = request.getfixturevalue(f"{which}_cfg")
    exact, fast = SensorCodec(cfg), SensorCodec(cfg, fast_jpeg=True)
    assert not exact.fast_jpeg and fast.fast_jpeg
    arrs = frame_arrays(cfg, maker=smooth_image, seed=5)
    pts = np.array([[5.0, 5.0, 0.0, 0.5], [0.1, 0.1, 0.0, 0.5]], np.float32)
    for cams in (jpeg_cams(arrs, quality=90), png_cams(arrs), raw_cams(arrs)):
        a = exact.decode(frame(cams, pts), seed=0)
        b = fast.decode(frame(cams, pts), seed=0)
        assert set(a) == set(b)
        for k in a:
            assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, k
        for k in ("lidar", "num_points", "velocity", "rgb_center"):
            assert torch.equal(a[k], b[k]), k
        for k in ("rgb_front", "rgb_left", "rgb_right", "rgb_rear"):
            d = (a[k] - b[k]).abs()
            assert d.mean().item() < 0.05 and d.max().item() < 0.6, k   # ~3 / ~35 levels


def test_fast_jpeg_keeps_validation(lm_cfg, lm_good, monkeypatch):
    fast = SensorCodec(lm_cfg, fast_jpeg=True)
    cams, pts = lm_good
    out = fast.decode(frame(cams, pts), seed=0)
    assert out["rgb_front"].shape == (3, 224, 224) and out["rgb_rear"].shape == (3, 128, 128)
    raises_invalid(lambda: fast.decode(frame(with_view(cams, "left", ImageInput(
        encoded=b"definitely not an image")), pts), 0), UNDECODABLE, "cameras.left")
    trunc = encode_image(smooth_image(400, 300))
    raises_invalid(lambda: fast.decode(frame(with_view(cams, "left", ImageInput(
        encoded=trunc[:len(trunc) // 2])), pts), 0), UNDECODABLE, "cameras.left")
    loads = []
    monkeypatch.setattr(SensorCodec, "_load", staticmethod(lambda view, im: loads.append(view)))
    bad = with_view(cams, "rear", ImageInput(encoded=encode_image(smooth_image(64, 48))))
    raises_invalid(lambda: fast.decode(frame(bad, pts), 0),
                   "cameras.rear: expected 400x300 (width x height), got 64x48")
    assert loads == []
