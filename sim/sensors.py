"""Synthetic sensors for the highway-env scenarios: four cameras, a 3-D LiDAR and the speed.

Frames
------
* **World** (highway-env): metres, ``x`` right, ``y`` down on the screen, heading from +x
  towards +y (a positive heading change turns right).
* **Ego frame** (used inside this module): origin at the vehicle centre on the ground,
  ``forward`` along the heading, ``right`` = forward rotated +90° (to the driver's right),
  ``up``. With ``F = (cos h, sin h)`` and ``R = (−sin h, cos h)``: ``world = pos + f·F + r·R``.
* **LiDAR output — LMDrive's model LiDAR frame** (after the agent's −90° rotation): origin at
  the LiDAR (mounted at (1.3, 0, 2.5) m: 1.3 m ahead of the centre, 2.5 m above the ground),
  **x = forward, y = right, z = up** (the ground is at z ≈ −2.5). This is the frame whose BEV
  grid row r covers x ∈ [29−r, 30−r) (row 0 the farthest *forward*, 30 m ahead, 20 m
  behind) and whose x range [−25, 35) looks further ahead than behind. Derivation: CARLA's
  LiDAR reports points in its own left-handed frame (x its forward, y its right); mounted at
  yaw −90° its x points to the vehicle's left and its y forward, so a point at (forward F,
  right R) reads (−R, F); the agent's rotation (x, y) → (y, −x) gives (F, R).
  Relation to the waypoints (model frame: x right, forward = −y): a waypoint ``(wx, wy)`` is the
  LiDAR-frame point ``(x, y) = (−wy, wx)`` (up to the 1.3 m mount offset), so "forward" is +x in
  the LiDAR and −y in the waypoints: the same physical direction. :func:`waypoints_to_lidar`
  converts.
* **Cameras** (LMDrive's rig): mounted at 2.3 m height, front/left/right at x = +1.3 m with yaw
  0°/−60°/+60° (negative = to the left), rear at x = −1.3 m with yaw 180°; horizontal FOV 100°,
  pitch 0 (the horizon is the middle row); images H×W×3 uint8 at the sensor spec's native
  sizes. The left view shows what is to the left of the car, with the car's left-front in its
  right half, as a real camera would.

Rendering
---------
The road network is rasterised once per scenario into a world map (0.2 m/px, road surface,
lane markings, off-road ground, a fixed seeded texture). Each tick, an ego-aligned local map
(±64 m) is cut from it with one PIL affine transform; every camera pixel below the horizon looks
up the ground point its ray hits (a table precomputed per view: a true pinhole projection of
the ground plane, fading into haze beyond 60 m); vehicles and obstacles are drawn as shaded 3-D
boxes (projected corners, back faces culled, near-plane clipped, far to near). Deterministic:
the only randomness is the map texture, seeded by the scenario seed.

The LiDAR casts ``channels × azimuth_steps`` rays (default 32 × 720: elevations −30°…+10°, 0.5°
steps, 85 m) against the ground (road at −2.5 m, off-road ground raised 0.15 m like a curb and
sidewalk, so road edges return curb points), vehicles and obstacles (oriented boxes, 1.5 m /
1.0 m high; only the rays in each box's azimuth span are tested). Intensity: reflectivity ×
exp(−0.004·range) (marking 0.8, road 0.2, curb 0.5, sidewalk 0.3, vehicle 0.6).
numpy + PIL only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

__all__ = [
    "CAMERA_MOUNTS", "LIDAR_MOUNT", "FOV_DEG", "DEFAULT_SENSOR_SPEC", "camera_sizes", "WorldMap",
    "Cameras", "Lidar", "ObjectBoxes", "object_boxes", "waypoints_to_lidar", "OFF_ROAD", "ROAD",
    "MARKING",
]

# (x forward, y right, z up) of the mount in the ego frame, yaw in degrees (positive = right)
CAMERA_MOUNTS = {
    "front": (1.3, 0.0, 2.3, 0.0),
    "left": (1.3, 0.0, 2.3, -60.0),
    "right": (1.3, 0.0, 2.3, 60.0),
    "rear": (-1.3, 0.0, 2.3, 180.0),
}
LIDAR_MOUNT = (1.3, 0.0, 2.5)
FOV_DEG = 100.0

# LMDrive's native sizes (vldrive.config.SensorConfig defaults), used when no spec is given
DEFAULT_SENSOR_SPEC = {"cameras": {"front": {"width": 800, "height": 600},
                                   "left": {"width": 400, "height": 300},
                                   "right": {"width": 400, "height": 300},
                                   "rear": {"width": 400, "height": 300}}}

OFF_ROAD, ROAD, MARKING = 0, 1, 2
_CLASS_RGB = np.array([[86, 112, 70], [92, 92, 96], [228, 228, 218]], dtype=np.int16)
_SKY_TOP = np.array([120, 160, 215], dtype=np.float64)
_SKY_HORIZON = np.array([200, 215, 230], dtype=np.float64)
_HAZE = np.array([170, 180, 180], dtype=np.float64)
_PALETTE = np.array([[200, 40, 40], [40, 90, 200], [230, 200, 40], [240, 240, 240],
                     [40, 40, 40], [60, 160, 80], [150, 60, 170], [230, 120, 30],
                     [120, 120, 130], [30, 170, 190]], dtype=np.float64)
_OBSTACLE_RGB = np.array([240, 130, 20], dtype=np.float64)


def camera_sizes(sensor_spec: dict | None) -> dict[str, tuple[int, int]]:
    """{view: (width, height)} from a server's sensor spec (``GET /v1/model``'s
    ``sensor_spec`` or ``vldrive.config.sensor_spec``); LMDrive's sizes when None."""
    cams = (sensor_spec or DEFAULT_SENSOR_SPEC).get("cameras") or DEFAULT_SENSOR_SPEC["cameras"]
    out = {}
    for view in CAMERA_MOUNTS:
        c = cams.get(view) or DEFAULT_SENSOR_SPEC["cameras"][view]
        out[view] = (int(c["width"]), int(c["height"]))
    return out


def waypoints_to_lidar(wp) -> np.ndarray:
    """Model-frame waypoints (x right, forward = −y) → LiDAR-frame xy (x forward, y right),
    ignoring the mount offset."""
    wp = np.asarray(wp, dtype=np.float64)
    return np.stack([-wp[..., 1], wp[..., 0]], axis=-1)


# --- the world map ---------------------------------------------------------------------------

def _lane_s_range(lane, bbox) -> tuple[float, float]:
    if lane.length <= 1000.0:
        return 0.0, float(lane.length)
    x0, y0, x1, y1 = bbox
    ss = [lane.local_coordinates(np.array(c))[0] for c in ((x0, y0), (x0, y1), (x1, y0), (x1, y1))]
    return float(np.clip(min(ss) - 10, 0, lane.length)), float(np.clip(max(ss) + 10, 0, lane.length))


def _lane_edge(lane, s: np.ndarray, lateral: float) -> np.ndarray:
    return np.array([lane.position(float(si), lateral) for si in s])


class WorldMap:
    """Rasterised road surface over ``bbox`` = (x0, y0, x1, y1) world metres at ``res`` m/px:
    ``classes`` (H, W) uint8 (OFF_ROAD / ROAD / MARKING) and ``rgb`` (H, W, 3) uint8."""

    def __init__(self, network, bbox, res: float = 0.2, seed: int = 0):
        x0, y0, x1, y1 = (float(v) for v in bbox)
        self.res = float(res)
        self.x0, self.y0 = x0, y0
        self.W = int(math.ceil((x1 - x0) / res))
        self.H = int(math.ceil((y1 - y0) / res))
        img = Image.new("L", (self.W, self.H), OFF_ROAD)
        draw = ImageDraw.Draw(img)
        lanes = [lane for to in network.graph.values() for ls in to.values() for lane in ls]
        lw = max(1, int(round(0.15 / res)))
        marks = []
        for lane in lanes:
            a, b = _lane_s_range(lane, (x0, y0, x1, y1))
            if b - a < 0.5:
                continue
            s = np.linspace(a, b, max(int(math.ceil((b - a) / 1.0)), 1) + 1)
            w = float(lane.width_at(0.0)) if hasattr(lane, "width_at") else float(lane.width)
            left, right = _lane_edge(lane, s, -w / 2), _lane_edge(lane, s, w / 2)
            poly = np.concatenate([left, right[::-1]])
            draw.polygon([tuple(p) for p in self._px(poly)], fill=ROAD)
            for side, edge in ((0, left), (1, right)):
                lt = int(lane.line_types[side]) if lane.line_types is not None else 0
                if lt in (2, 3):                           # continuous
                    marks.append(self._px(edge))
                elif lt == 1:                              # striped: 3 m on, 6 m off
                    for start in np.arange(a - (a % 9.0), b, 9.0):
                        ss = np.clip(np.array([start, start + 3.0]), a, b)
                        if ss[1] - ss[0] > 0.2:
                            seg = _lane_edge(lane, np.linspace(ss[0], ss[1], 3),
                                             (side - 0.5) * w)
                            marks.append(self._px(seg))
        for m in marks:
            draw.line([tuple(p) for p in m], fill=MARKING, width=lw)
        self.classes = np.asarray(img, dtype=np.uint8)
        rng = np.random.default_rng([int(seed), 7])
        noise = rng.integers(-7, 8, size=(self.H, self.W, 1), dtype=np.int16)
        self.rgb = np.clip(_CLASS_RGB[self.classes] + noise, 0, 255).astype(np.uint8)
        self.image = Image.fromarray(self.rgb, "RGB")

    @classmethod
    def for_route(cls, network, route_points, margin: float = 70.0, res: float = 0.2,
                  seed: int = 0) -> "WorldMap":
        p = np.asarray(route_points)
        bbox = (p[:, 0].min() - margin, p[:, 1].min() - margin,
                p[:, 0].max() + margin, p[:, 1].max() + margin)
        return cls(network, bbox, res=res, seed=seed)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x0, x1, y1, y0) for matplotlib's imshow (origin upper, y down)."""
        return (self.x0, self.x0 + self.W * self.res, self.y0 + self.H * self.res, self.y0)

    def _px(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x0) / self.res, (xy[..., 1] - self.y0) / self.res], -1)

    def classes_at(self, xy) -> np.ndarray:
        """Surface class at world points (…, 2); OFF_ROAD outside the map."""
        xy = np.asarray(xy, dtype=np.float64)
        u = np.floor((xy[..., 0] - self.x0) / self.res).astype(np.int64)
        v = np.floor((xy[..., 1] - self.y0) / self.res).astype(np.int64)
        ok = (u >= 0) & (u < self.W) & (v >= 0) & (v < self.H)
        out = np.zeros(u.shape, dtype=np.uint8)
        out[ok] = self.classes[v[ok], u[ok]]
        return out

    def local_view(self, pos, heading: float, half: float, res: float) -> np.ndarray:
        """Ego-aligned RGB patch (forward up, right to the right) of ±``half`` metres."""
        n = int(round(2 * half / res))
        ch, sh = math.cos(heading), math.sin(heading)
        rw = self.res
        ex, ey = float(pos[0]) - self.x0, float(pos[1]) - self.y0
        coeffs = (-res * sh / rw, -res * ch / rw, (ex + half * ch + half * sh) / rw,
                  res * ch / rw, -res * sh / rw, (ey + half * sh - half * ch) / rw)
        img = self.image.transform((n, n), Image.Transform.AFFINE, coeffs,
                                   resample=Image.Resampling.NEAREST,
                                   fillcolor=tuple(int(c) for c in _CLASS_RGB[OFF_ROAD]))
        return np.asarray(img)


# --- objects ---------------------------------------------------------------------------------

@dataclass
class ObjectBoxes:
    """Oriented boxes in the ego frame: centre (forward, right), yaw relative to the ego
    (positive = clockwise seen from above, like the heading), size, kind and a colour key."""
    f: np.ndarray
    r: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    static: np.ndarray        # bool: obstacle / road object
    color: np.ndarray         # (M, 3) float

    def __len__(self) -> int:
        return len(self.f)


def object_boxes(ego, vehicles, objects=(), colors: dict | None = None,
                 max_range: float = 90.0) -> ObjectBoxes:
    """Boxes of the other ``vehicles`` and road ``objects`` within ``max_range`` of ``ego``.
    ``colors`` (a dict kept by the caller) assigns each object a palette colour in order of
    first appearance, so colours are stable and deterministic. It is keyed by the objects
    themselves (identity hashing), not by ``id()``: holding them keeps a removed car's address
    from being reused by a car spawned later, which then took the removed car's colour (an
    ``id`` reuse depends on the process's allocation history, so the same route rendered other
    colours in another process)."""
    colors = colors if colors is not None else {}
    h = float(ego.heading)
    ch, sh = math.cos(h), math.sin(h)
    rows = []
    for o, static in [(v, False) for v in vehicles if v is not ego] + [(o, True) for o in objects]:
        d = np.asarray(o.position, dtype=np.float64) - ego.position
        if d @ d > max_range ** 2:
            continue
        if o not in colors:
            colors[o] = len(colors)
        col = _OBSTACLE_RGB if static else _PALETTE[colors[o] % len(_PALETTE)]
        rows.append((d[0] * ch + d[1] * sh, -d[0] * sh + d[1] * ch, float(o.heading) - h,
                     float(getattr(o, "LENGTH", 5.0)), float(getattr(o, "WIDTH", 2.0)),
                     1.0 if static else 1.5, static, col))
    if not rows:
        z = np.zeros(0)
        return ObjectBoxes(z, z, z, z, z, z, np.zeros(0, bool), np.zeros((0, 3)))
    cols = list(zip(*rows))
    return ObjectBoxes(*(np.array(c, dtype=np.float64) for c in cols[:6]),
                       np.array(cols[6], dtype=bool), np.array(cols[7], dtype=np.float64))


def _box_corners(b: ObjectBoxes, i: int) -> np.ndarray:
    """(8, 3) corners (forward, right, up) of box i: bottom 0-3, top 4-7."""
    c, s = math.cos(b.yaw[i]), math.sin(b.yaw[i])
    hl, hw = b.length[i] / 2, b.width[i] / 2
    local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    fr = np.stack([b.f[i] + local[:, 0] * c - local[:, 1] * s,
                   b.r[i] + local[:, 0] * s + local[:, 1] * c], 1)
    bottom = np.concatenate([fr, np.zeros((4, 1))], 1)
    top = np.concatenate([fr, np.full((4, 1), b.height[i])], 1)
    return np.concatenate([bottom, top])


_FACES = ((4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
_FACE_SHADE = (1.0, 0.82, 0.62, 0.72, 0.55)


# --- cameras ---------------------------------------------------------------------------------

class _View:
    def __init__(self, name: str, width: int, height: int, half: float, res: float,
                 ground_range: float):
        mx, my, mz, yaw = CAMERA_MOUNTS[name]
        self.name, self.W, self.H = name, int(width), int(height)
        self.mount = np.array([mx, my, mz])
        self.yaw = math.radians(yaw)
        self.f = (self.W / 2.0) / math.tan(math.radians(FOV_DEG) / 2.0)
        self.cx, self.cy = self.W / 2.0, self.H / 2.0
        u = (np.arange(self.W) + 0.5 - self.cx) / self.f
        v = (np.arange(self.H) + 0.5 - self.cy) / self.f
        xc, yc = np.meshgrid(u, v)                          # right, down (per unit forward)
        bg = np.empty((self.H, self.W, 3))
        t = np.clip(-yc / max(float(-v.min()), 1e-6), 0, 1)[..., None]
        bg[:] = _SKY_HORIZON * (1 - t) + _SKY_TOP * t
        ground = yc > 1e-6
        depth = np.where(ground, mz / np.maximum(yc, 1e-6), np.inf)   # forward distance
        dist = depth * np.sqrt(1 + xc ** 2)
        valid = ground & (dist <= ground_range)
        bg[ground & ~valid] = _HAZE
        fc, rc = depth[valid], depth[valid] * xc[valid]
        cy_, sy_ = math.cos(self.yaw), math.sin(self.yaw)
        fe = mx + fc * cy_ - rc * sy_
        re = my + fc * sy_ + rc * cy_
        n = int(round(2 * half / res))
        col = np.clip(((re + half) / res).astype(np.int64), 0, n - 1)
        row = np.clip(((half - fe) / res).astype(np.int64), 0, n - 1)
        self.pix = np.flatnonzero(valid.ravel())
        self.src = row * n + col
        fog = np.clip((dist[valid] - 25.0) / (ground_range - 25.0), 0.0, 1.0) ** 1.5 * 0.85
        self.fog = (fog * 256).astype(np.uint16)[:, None]
        self.haze = (_HAZE[None, :] * self.fog).astype(np.uint16)
        self.background = bg.astype(np.uint8)

    def render(self, local_flat: np.ndarray, boxes: ObjectBoxes) -> np.ndarray:
        img = self.background.copy()
        flat = img.reshape(-1, 3)
        g = local_flat[self.src].astype(np.uint16)
        flat[self.pix] = ((g * (256 - self.fog) + self.haze) >> 8).astype(np.uint8)
        if len(boxes):
            self._draw_boxes(img, boxes)
        return img

    def _to_cam(self, p: np.ndarray) -> np.ndarray:
        """ego (forward, right, up) → camera (right, down, forward)."""
        d = p - self.mount
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        fwd = d[..., 0] * c + d[..., 1] * s
        right = -d[..., 0] * s + d[..., 1] * c
        return np.stack([right, -d[..., 2], fwd], -1)

    def _draw_boxes(self, img: np.ndarray, b: ObjectBoxes) -> None:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        rel_f = (b.f - self.mount[0]) * c + (b.r - self.mount[1]) * s
        dist = np.hypot(b.f - self.mount[0], b.r - self.mount[1])
        order = [i for i in np.argsort(-dist) if rel_f[i] > -3.5 and dist[i] < 80.0]
        if not order:
            return
        pil = Image.fromarray(img)
        draw = ImageDraw.Draw(pil)
        near = 0.15
        for i in order:
            corners = self._to_cam(_box_corners(b, i))
            if np.all(corners[:, 2] < near):
                continue
            centre = corners.mean(0)
            fog = float(np.clip((dist[i] - 25.0) / 35.0, 0, 1)) ** 1.5 * 0.85
            for face, shade in zip(_FACES, _FACE_SHADE):
                q = corners[list(face)]
                normal = np.cross(q[1] - q[0], q[2] - q[0])
                if normal @ (q.mean(0) - centre) < 0:       # make it point outwards
                    normal = -normal
                if normal @ q.mean(0) >= 0:                  # back face (camera at origin)
                    continue
                q = _clip_near(q, near)
                if len(q) < 3:
                    continue
                uv = np.stack([self.cx + self.f * q[:, 0] / q[:, 2],
                               self.cy + self.f * q[:, 1] / q[:, 2]], 1)
                if (uv[:, 0].max() < 0 or uv[:, 0].min() > self.W or uv[:, 1].max() < 0
                        or uv[:, 1].min() > self.H):
                    continue
                uv = np.clip(uv, -4 * self.W, 5 * self.W)
                rgb = b.color[i] * shade * (1 - fog) + _HAZE * fog
                draw.polygon([tuple(p) for p in uv], fill=tuple(int(x) for x in rgb),
                             outline=tuple(int(x * 0.5) for x in rgb))
        img[:] = np.asarray(pil)


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland–Hodgman against the plane z = near (camera forward)."""
    out = []
    n = len(poly)
    for k in range(n):
        a, b = poly[k], poly[(k + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Cameras:
    """The four views at the sizes of a sensor spec; ``render(world_map, ego, boxes)`` →
    {view: H×W×3 uint8}."""

    def __init__(self, sizes: dict[str, tuple[int, int]], half: float = 64.0, res: float = 0.25,
                 ground_range: float = 60.0):
        self.half, self.res = half, res
        self.views = {name: _View(name, w, h, half, res, ground_range)
                      for name, (w, h) in sizes.items()}

    def render(self, world: WorldMap, ego_pos, ego_heading: float,
               boxes: ObjectBoxes) -> dict[str, np.ndarray]:
        local = world.local_view(ego_pos, ego_heading, self.half, self.res)
        flat = np.ascontiguousarray(local).reshape(-1, 3)
        return {name: v.render(flat, boxes) for name, v in self.views.items()}


# --- LiDAR -----------------------------------------------------------------------------------

_REFL = {"road": 0.2, "marking": 0.8, "curb": 0.5, "sidewalk": 0.3, "vehicle": 0.6,
         "obstacle": 0.7}
CURB = 0.15


class Lidar:
    """Ray-cast LiDAR in LMDrive's model LiDAR frame (x forward, y right, z up, origin at the
    sensor 2.5 m above the ground). ``scan(world, ego_pos, heading, boxes)`` → (N, 4) float32."""

    def __init__(self, channels: int = 32, azimuth_steps: int = 720, lower_deg: float = -30.0,
                 upper_deg: float = 10.0, max_range: float = 85.0):
        self.C, self.A = int(channels), int(azimuth_steps)
        self.max_range = float(max_range)
        self.h = LIDAR_MOUNT[2]
        el = np.radians(np.linspace(lower_deg, upper_deg, self.C))
        self.daz = 2 * math.pi / self.A
        az = -math.pi + (np.arange(self.A) + 0.5) * self.daz
        self.az = az
        ce = np.cos(el)[:, None]
        self.dirs = np.stack([ce * np.cos(az)[None, :], ce * np.sin(az)[None, :],
                              np.broadcast_to(np.sin(el)[:, None], (self.C, self.A))], -1)
        dz = self.dirs[..., 2]
        down = dz < -1e-6
        t_road = np.where(down, self.h / np.maximum(-dz, 1e-6), np.inf)
        t_curb = np.where(down, (self.h - CURB) / np.maximum(-dz, 1e-6), np.inf)
        self.g_idx = np.flatnonzero((t_road <= self.max_range).ravel())
        d = self.dirs.reshape(-1, 3)[self.g_idx]
        self.t_road = t_road.ravel()[self.g_idx]
        self.t_curb = t_curb.ravel()[self.g_idx]
        self.xy_road = d[:, :2] * self.t_road[:, None]
        self.xy_curb = d[:, :2] * self.t_curb[:, None]

    def scan(self, world: WorldMap, ego_pos, heading: float, boxes: ObjectBoxes) -> np.ndarray:
        C, A = self.C, self.A
        n = C * A
        t = np.full(n, np.inf)
        refl = np.zeros(n)
        ch, sh = math.cos(heading), math.sin(heading)
        origin = np.asarray(ego_pos, dtype=np.float64) + LIDAR_MOUNT[0] * np.array([ch, sh])

        def to_world(xy):
            return np.stack([origin[0] + xy[:, 0] * ch - xy[:, 1] * sh,
                             origin[1] + xy[:, 0] * sh + xy[:, 1] * ch], 1)

        c_curb = world.classes_at(to_world(self.xy_curb))
        c_road = world.classes_at(to_world(self.xy_road))
        sidewalk = c_curb == OFF_ROAD
        road = ~sidewalk & (c_road != OFF_ROAD)
        curb = ~sidewalk & ~road
        tg = np.where(sidewalk, self.t_curb, np.where(road, self.t_road,
                                                      0.5 * (self.t_curb + self.t_road)))
        rg = np.where(sidewalk, _REFL["sidewalk"], np.where(
            road, np.where(c_road == MARKING, _REFL["marking"], _REFL["road"]), _REFL["curb"]))
        t[self.g_idx] = tg
        refl[self.g_idx] = rg
        zfix = np.full(n, np.nan)                       # exact z for the curb/sidewalk hits
        zfix[self.g_idx[sidewalk]] = -self.h + CURB
        zfix[self.g_idx[curb]] = -self.h + CURB / 2

        dirs = self.dirs.reshape(-1, 3)
        if len(boxes):
            self._cast_boxes(boxes, dirs, t, refl, zfix)
        hit = np.isfinite(t) & (t <= self.max_range)
        idx = np.flatnonzero(hit)
        pts = dirs[idx] * t[idx, None]
        z = zfix[idx]
        pts[:, 2] = np.where(np.isnan(z), pts[:, 2], z)
        inten = refl[idx] * np.exp(-0.004 * t[idx])
        return np.concatenate([pts, inten[:, None]], 1).astype(np.float32)

    def _cast_boxes(self, b: ObjectBoxes, dirs, t, refl, zfix) -> None:
        C, A = self.C, self.A
        for i in range(len(b)):
            # box centre in the sensor frame (x forward, y right), z of its centre
            cx, cy = b.f[i] - LIDAR_MOUNT[0], b.r[i] - LIDAR_MOUNT[1]
            corners = _box_corners(b, i)[:4, :2] - np.array(LIDAR_MOUNT[:2])
            if np.hypot(cx, cy) - 0.5 * math.hypot(b.length[i], b.width[i]) > self.max_range:
                continue
            ang = np.arctan2(corners[:, 1], corners[:, 0])
            ac = math.atan2(cy, cx)
            da = (ang - ac + math.pi) % (2 * math.pi) - math.pi
            if np.hypot(cx, cy) < 0.5 * math.hypot(b.length[i], b.width[i]):
                cols = np.arange(A)                       # we are inside its bounding circle
            else:
                lo = int(math.floor((ac + da.min() + math.pi) / self.daz)) - 1
                hi = int(math.ceil((ac + da.max() + math.pi) / self.daz)) + 1
                cols = np.arange(lo, hi + 1) % A
            ray = (np.arange(C)[:, None] * A + cols[None, :]).ravel()
            d = dirs[ray]
            c, s = math.cos(b.yaw[i]), math.sin(b.yaw[i])
            # into the box frame: rotate by −yaw around the box centre
            o = np.array([-cx * c - cy * s, cx * s - cy * c, self.h - b.height[i] / 2])
            dl = np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], 1)
            half = np.array([b.length[i] / 2, b.width[i] / 2, b.height[i] / 2])
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / dl
                t1 = (-half - o) * inv
                t2 = (half - o) * inv
            tmin = np.nanmax(np.minimum(t1, t2), axis=1)
            tmax = np.nanmin(np.maximum(t1, t2), axis=1)
            ok = (tmax >= np.maximum(tmin, 0.0)) & (tmin > 0.0)
            if not ok.any():
                continue
            r_ok = ray[ok]
            closer = tmin[ok] < t[r_ok]
            r_ok = r_ok[closer]
            t[r_ok] = tmin[ok][closer]
            refl[r_ok] = _REFL["obstacle"] if b.static[i] else _REFL["vehicle"]
            zfix[r_ok] = np.nan
