"""Load generator for the VLDrive policy server: N vehicles at a fixed frame rate each.

Open-loop arrival (no coordinated omission)
-------------------------------------------
Every vehicle has its own fixed schedule: frame k is due at `t0 + phase + k / rate`, the
phases spread evenly over one period so that the fleet's frames arrive uniformly rather than
in bursts. A frame is due at its time whether or not the previous answer has come back.

A server session allows one step in flight (a second concurrent step is refused with 409
ABORTED) and frame indices must increase, so a vehicle cannot literally send a frame while its
previous one is still being served. Instead a frame that falls due while its session is busy
waits in that vehicle's queue and is sent the moment the previous answer arrives. Its latency
is measured from its *due* time, so the time it spent queued behind a slow answer counts:
a server that serves 300 ms steps to a vehicle asking 10 times a second shows latencies that
grow second by second, not a flat 300 ms (what a closed-loop tool, timing from the send,
would report; that figure is kept as `rtt` to make the difference visible).

Two late modes decide what happens to a frame that is late by more than a period:
  - `queue` (default): every due frame is sent, in order, however late: the backlog and the
    latency grow without bound once the server is saturated (wrk2-style honesty).
  - `skip`: when a newer frame is already due by the time the session frees up, the older
    queued ones are skipped (counted as not sent, reason `skipped`; frame indices still
    increase, the skipped ones are simply never used) and only the newest is sent, as a real
    vehicle sends its newest sensors. A skipped frame's latency is measured from its own due
    time to the answer of the frame that superseded it, so staleness is still counted.

After a step's window the generator stops making frames due, keeps sending queued ones for
`drain_s`, then gives up: frames still queued count as not sent (`backlog`), requests still in
flight as errors (`CUTOFF`). Accounting per step: offered = sent + not sent (by reason);
sent = ok + errors (by code).

Generator lateness is measured apart from server latency: for every sent frame, the time it
waited on the generator itself after it was both due and sendable (its session free). An
event-loop lag probe runs beside it. When either p99 exceeds 10% of the deadline the report
warns that the generator fell behind schedule, i.e. the numbers include its own delay.

Modes: `replay` sends pre-rendered frames (serialised once; per request only the session id,
frame index and timestamp are appended, protobuf's last-field-wins rule overriding the
prefix) so one process can offer thousands of frames/s; `closed` drives a `sim.drive.VehicleSim`
per vehicle (the answer's controls are applied, the next frame rendered off the event loop).

Load shapes: a fixed load (vehicles x rate for a duration) or a ramp (a list of steps, each for
a duration, stopped at the first saturated step: achieved < 90% of offered or p99 over the
deadline). Churn: at a fixed total rate, a random vehicle leaves (its session is closed) and a
new one joins (a new session, frame index from 0, in closed mode a new route).

Transports, all through the SDK (`sim.client.AsyncClient`, its typed results and errors):
REST (`http://host:port`, protobuf bodies; by default each vehicle on its own keep-alive
HTTP/1.1 lane, `step_fast(..., lane=)`, or with `http_client="httpx"` the SDK's httpx pool;
sessions are opened and closed through httpx) and gRPC (`host:port`, unary Step over grpc.aio
with the pre-serialised bytes; `grpc_channels` clients, vehicle i on channel i mod n). An error
is counted under its SDK code (`VLDriveError.code`). No torch, no server code.
"""
from __future__ import annotations

import asyncio
import math
import os
import random
import shutil
import signal
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from urllib.parse import urlsplit

import numpy as np

from .client import AsyncClient, Frame, StepResult, VLDriveError, encode_step_proto, step_request
from .report import DEADLINE_MS, LoadReport, StepSamples, summarise


# ---------------------------------------------------------------------------- configuration
@dataclass
class LoadStep:
    vehicles: int
    rate_hz: float
    duration_s: float

    @property
    def offered_fps(self) -> float:
        return self.vehicles * self.rate_hz


def parse_ramp(spec: str, rate_hz: float, duration_s: float) -> list[LoadStep]:
    """Ramp steps from a spec, each `duration_s` long.

    `4x10,8x10,16x5` vehicles x rate; `4,8,16` vehicles at `rate_hz`; `4..64` doubling the
    vehicles from 4 to 64; `4..64:+4` adding 4; `4..64:x1.5` multiplying by 1.5."""
    steps: list[LoadStep] = []
    spec = spec.strip()
    if ".." in spec:
        rng, _, how = spec.partition(":")
        a, _, b = rng.partition("..")
        lo, hi = int(a), int(b)
        if lo < 1 or hi < lo:
            raise ValueError(f"--ramp: bad range {rng!r} (need 1 <= start <= end)")
        how = how.strip() or "x2"
        if how[0] == "+":
            inc = int(how[1:])
            if inc < 1:
                raise ValueError("--ramp: the increment must be >= 1")
            nxt = lambda v: v + inc  # noqa: E731
        elif how[0] in "x*":
            f = float(how[1:])
            if f <= 1:
                raise ValueError("--ramp: the factor must be > 1")
            nxt = lambda v: max(v + 1, int(round(v * f)))  # noqa: E731
        else:
            raise ValueError(f"--ramp: bad step {how!r} (use +N or xF)")
        v = lo
        while v <= hi:
            steps.append(LoadStep(v, rate_hz, duration_s))
            v = nxt(v)
        if steps[-1].vehicles != hi:
            steps.append(LoadStep(hi, rate_hz, duration_s))
        return steps
    for item in spec.split(","):
        item = item.strip().lower()
        if not item:
            continue
        if "x" in item:
            a, _, b = item.partition("x")
            steps.append(LoadStep(int(a), float(b), duration_s))
        else:
            steps.append(LoadStep(int(item), rate_hz, duration_s))
    if not steps:
        raise ValueError("--ramp: no steps")
    for s in steps:
        if s.vehicles < 1 or not s.rate_hz > 0:
            raise ValueError(f"--ramp: bad step {s.vehicles}x{s.rate_hz:g} (vehicles >= 1, "
                             f"rate > 0)")
    return steps


def parse_url(url: str, transport: str | None = None) -> tuple[str, str]:
    """→ (transport, target). `http(s)://host:port` means REST, `host:port` gRPC, unless
    `transport` says otherwise (then the scheme is added or dropped)."""
    url = url.strip().rstrip("/")
    has_scheme = "://" in url
    if transport is None:
        transport = "rest" if has_scheme else "grpc"
    if transport == "rest":
        return "rest", url if has_scheme else f"http://{url}"
    if transport == "grpc":
        if has_scheme:
            u = urlsplit(url)
            return "grpc", u.netloc
        return "grpc", url
    raise ValueError(f"transport: {transport!r} is not rest or grpc")


@dataclass
class LoadConfig:
    url: str
    steps: list[LoadStep]
    transport: str | None = None          # None: from the URL
    api_key: str | None = None
    mode: str = "replay"                  # replay | closed
    late: str = "queue"                   # queue | skip
    churn_per_s: float = 0.0              # vehicles replaced per second (fleet total)
    deadline_ms: float = DEADLINE_MS
    stop_on_saturation: bool = True       # ramps only
    drain_s: float = 5.0
    timeout_s: float = 10.0               # one request
    frames: int = 16                      # distinct pre-rendered frames (replay)
    frames_from: str = "auto"             # auto | sim | synthetic
    image_format: str = "jpeg"            # jpeg | raw
    lidar_points: int = 20000             # synthetic frames
    scenarios: list[str] = field(default_factory=lambda: ["all"])
    instructions: str = "normal"          # closed mode: normal | empty | misleading
    notices: bool = False                 # closed mode: the navigator's notices too
    instruction: str = "Follow the road and keep your lane."   # replay sessions
    seed: int = 0
    http_client: str = "raw"              # raw | httpx (https always uses httpx)
    grpc_channels: int = 1
    server_deadline_ms: float = 0.0       # StepRequest.deadline_ms (0: the server's default)
    progress: bool | None = None          # None: when stderr is a terminal (else periodic lines)
    open_concurrency: int = 64
    sim_threads: int = 2                  # closed mode: frame rendering off the event loop

    def validate(self) -> "LoadConfig":
        if self.mode not in ("replay", "closed"):
            raise ValueError(f"mode: {self.mode!r} is not replay or closed")
        if self.late not in ("queue", "skip"):
            raise ValueError(f"late: {self.late!r} is not queue or skip")
        if not self.steps:
            raise ValueError("steps: at least one load step")
        for s in self.steps:
            if s.vehicles < 1 or not s.rate_hz > 0 or not s.duration_s > 0:
                raise ValueError(f"steps: {s} needs vehicles >= 1, rate > 0, duration > 0")
        if self.churn_per_s < 0 or self.deadline_ms <= 0 or self.drain_s < 0:
            raise ValueError("churn >= 0, deadline > 0, drain >= 0")
        if self.image_format not in ("jpeg", "raw"):
            raise ValueError("image_format: jpeg or raw")
        if self.frames < 1:
            raise ValueError("frames: >= 1")
        parse_url(self.url, self.transport)
        return self


# ---------------------------------------------------------------------------- wire
# Everything on the wire goes through the SDK (sim.client): its step bodies, its fast lanes
# (AsyncClient.step_fast), its StepResult and its typed errors (VLDriveError.code names what
# the report counts). One subchannel per gRPC channel, so that --grpc-channels spreads the
# load over that many connections instead of sharing one.
_GRPC_OPTIONS = [("grpc.max_send_message_length", 64 << 20),
                 ("grpc.max_receive_message_length", 64 << 20),
                 ("grpc.use_local_subchannel_pool", 1)]


def encode_sensors(frame, image_format: str = "jpeg") -> bytes:
    """A serialised StepRequest holding only the sensors (cameras, LiDAR, speed): the SDK's
    `encode_step_proto` without session, frame index or timestamp. Followed by a per-frame
    header (session id, frame index, timestamp, texts; `frame_header`) it is a full request:
    protobuf merges concatenated messages."""
    return encode_step_proto("", 0, Frame(frame.cameras, frame.lidar, frame.speed),
                             image_format=image_format)


def frame_header(session_id: str, frame_index: int, timestamp: float, instruction, notice,
                 deadline_ms: float) -> bytes:
    """The per-frame part of a replayed request (no sensors: a few dozen bytes)."""
    no_sensors = Frame(cameras={}, lidar=None, speed=0.0, timestamp=timestamp)
    return step_request(session_id, frame_index, no_sensors, instruction or None,
                        notice or None, deadline_ms).SerializeToString()


@dataclass
class _SynthFrame:
    cameras: dict
    lidar: np.ndarray
    speed: float
    timestamp: float = 0.0


def synthetic_frames(spec: dict, n: int, seed: int = 0, lidar_points: int = 20000) -> list:
    """Road-like camera images (sky, road, lane marks, noise: realistic JPEG sizes) and a
    LiDAR sweep (ground ring + a few boxes), sized as the server's sensor spec says."""
    rng = np.random.default_rng(seed)
    lid = spec.get("lidar", {})
    xr, yr = lid.get("x_range", [-28.0, 28.0]), lid.get("y_range", [-28.0, 28.0])
    npts = max(1, min(int(lidar_points), int(lid.get("max_points", lidar_points) or lidar_points)))
    out = []
    for i in range(n):
        cams = {}
        for name, c in spec["cameras"].items():
            h, w = int(c["height"]), int(c["width"])
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            img = np.empty((h, w, 3), np.float32)
            horizon = h * 0.45
            sky = yy < horizon
            img[..., 0] = np.where(sky, 120 + 60 * yy / h, 70)
            img[..., 1] = np.where(sky, 160 + 40 * yy / h, 72)
            img[..., 2] = np.where(sky, 220, 75)
            lane = (~sky) & (np.abs((xx - w / 2) - (yy - horizon) * 0.9) < 2 + yy / h * 4)
            lane |= (~sky) & (np.abs((xx - w / 2) + (yy - horizon) * 0.9) < 2 + yy / h * 4)
            dash = ((yy + i * 7) // 12) % 2 == 0
            img[lane & dash] = 235
            bx = int((i * 13 + hash(name) % 50) % max(1, w - w // 6))
            img[int(horizon):int(horizon) + h // 6, bx:bx + w // 8] = (150, 30, 30)
            img += rng.normal(0, 6, img.shape)
            cams[name] = np.clip(img, 0, 255).astype(np.uint8)
        ang = rng.uniform(0, 2 * np.pi, npts)
        rad = rng.uniform(2.0, min(abs(xr[0]), xr[1], abs(yr[0]), yr[1]), npts)
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.normal(-1.7, 0.05, npts),
                        rng.uniform(0, 1, npts)], 1).astype(np.float32)
        k = npts // 5
        pts[:k, 2] = rng.uniform(-1.5, 0.5, k)          # objects above ground
        out.append(_SynthFrame(cams, pts, speed=float(4.0 + 0.25 * (i % 8))))
    return out


# ---------------------------------------------------------------------------- closed loop
def _sim_module():
    from . import drive  # noqa: F401  (imported lazily: highway-env and friends)
    return drive


def expand_scenarios(names: list[str]) -> list[str]:
    """Scenario names with group names ('intersection', 'all', …) and comma lists expanded
    (`sim.scenarios.expand`)."""
    flat = [p.strip() for n in names for p in str(n).split(",") if p.strip()] or ["all"]
    from .scenarios import expand
    return expand(flat)


# ---------------------------------------------------------------------------- generator
@dataclass
class _Vehicle:
    idx: int
    lane: int
    phase: float
    sid: str | None = None
    k0: int = 0                      # first schedule slot of the current session
    rejoin: bool = False
    replace: bool = False            # a churned vehicle: a new identity (route) on rejoin
    generation: int = 0
    frame_offset: int = 0
    sim: object = None
    seed: int = 0
    scenario: str = ""
    prefix: bytes | None = None      # closed mode: the next frame's sensors
    text: tuple = (None, None)       # closed mode: (instruction, notice) to send with it
    control: tuple = (0.0, 0.0, True)


class LoadError(RuntimeError):
    pass


class LoadGenerator:
    def __init__(self, cfg: LoadConfig, out=None):
        self.cfg = cfg.validate()
        self.out = out if out is not None else sys.stderr
        self.transport, self.target = parse_url(cfg.url, cfg.transport)
        self.report: LoadReport | None = None
        self.inflight = 0
        self._cur: StepSamples | None = None
        self._cur_meta: tuple = ()
        self._bg: set = set()

    # -- helpers
    def _say(self, msg: str) -> None:
        self._clear_progress()
        print(msg, file=self.out, flush=True)

    def _clear_progress(self) -> None:
        if getattr(self, "_progress_tty", False) and getattr(self, "_progress_shown", False):
            print("\r\033[K", end="", file=self.out, flush=True)
            self._progress_shown = False

    @staticmethod
    def _n_due(phase: float, period: float, duration: float) -> int:
        if phase >= duration:
            return 0
        return int(math.floor((duration - phase) / period - 1e-9)) + 1

    def _config_dict(self, info: dict) -> dict:
        c = self.cfg
        return {"url": c.url, "transport": self.transport, "target": self.target,
                "mode": c.mode, "late": c.late, "churn_per_s": c.churn_per_s,
                "deadline_ms": c.deadline_ms, "drain_s": c.drain_s, "timeout_s": c.timeout_s,
                "steps": [asdict(s) for s in c.steps], "ramp": len(c.steps) > 1,
                "stop_on_saturation": c.stop_on_saturation, "seed": c.seed,
                "image_format": c.image_format, "frames": c.frames,
                "frames_from": getattr(self, "_frames_from", c.frames_from),
                "frame_bytes_mean": getattr(self, "_frame_bytes", None),
                "scenarios": c.scenarios if c.mode == "closed" else None,
                "http_client": c.http_client if self.transport == "rest" else None,
                "grpc_channels": c.grpc_channels if self.transport == "grpc" else None,
                "server": {k: info.get(k) for k in ("preset", "dtype", "parameters")},
                "server_limits": info.get("limits", {}),
                "client": {"pid": os.getpid(), "cpus": os.cpu_count(),
                           "python": sys.version.split()[0]}}

    # -- frames
    async def _prepare_replay(self, spec: dict) -> None:
        c = self.cfg
        loop = asyncio.get_running_loop()

        def render():
            frames, source = None, "synthetic"
            if c.frames_from in ("auto", "sim"):
                try:
                    drive = _sim_module()
                    scen = expand_scenarios(c.scenarios)
                    frames, sim = [], None
                    for i in range(c.frames):
                        if sim is None or sim.done:
                            sim = drive.VehicleSim(scen[len(frames) % len(scen)], c.seed + i,
                                                   spec)
                        frames.append(sim.frame())
                        sim.apply(*sim.expert_action())
                    source = "sim"
                except Exception as e:
                    if c.frames_from == "sim":
                        raise LoadError(f"frames from the simulator: {e!r}") from None
                    frames = None
            if frames is None:
                frames = synthetic_frames(spec, c.frames, c.seed, c.lidar_points)
            return [encode_sensors(f, c.image_format) for f in frames], source

        self.frames, self._frames_from = await loop.run_in_executor(None, render)
        self._frame_bytes = round(sum(map(len, self.frames)) / len(self.frames))

    def _new_identity(self, veh: _Vehicle, n_vehicles: int) -> None:
        veh.generation += 1
        veh.frame_offset = random.Random(self.cfg.seed * 7919 + veh.idx * 104729
                                         + veh.generation).randrange(len(self.frames)) \
            if self.cfg.mode == "replay" else 0
        if self.cfg.mode == "closed":
            veh.seed = self.cfg.seed + veh.idx + n_vehicles * veh.generation
            veh.scenario = self._scenarios[(veh.idx + veh.generation) % len(self._scenarios)]
            veh.sim = self._drive.VehicleSim(veh.scenario, veh.seed, self._spec,
                                             instructions=self.cfg.instructions,
                                             notices=self.cfg.notices)
            veh.control = (0.0, 0.0, True)
            self._render(veh)

    def _render(self, veh: _Vehicle) -> None:
        f = veh.sim.frame()
        try:
            veh.text = tuple(veh.sim.pending_text())
        except Exception:
            veh.text = (None, None)
        veh.prefix = encode_sensors(f, self.cfg.image_format)

    def _advance(self, veh: _Vehicle, resp: StepResult | None) -> bool:
        """Closed mode, off the event loop: apply the answer's controls (or hold the last ones
        after an error), render the next frame. → True when the route ended."""
        wps = None
        if resp is not None:
            veh.control = (resp.steer, resp.throttle, resp.brake)
            if len(resp.waypoints):
                wps = resp.waypoints
        veh.sim.apply(*veh.control, waypoints=wps)
        if veh.sim.done:
            return True
        self._render(veh)
        return False

    def _instruction_for(self, veh: _Vehicle) -> str:
        if self.cfg.mode == "closed":
            return getattr(veh.sim, "instruction", "") or ""
        return self.cfg.instruction

    # -- sessions
    async def _create(self, veh: _Vehicle, st: StepSamples) -> str | None:
        t = self.loop.time()
        try:
            info = await asyncio.wait_for(self.client.create_session(
                self._instruction_for(veh), vehicle_id=f"load-{veh.idx}-{veh.generation}"),
                self.cfg.timeout_s)
        except (VLDriveError, asyncio.TimeoutError) as e:
            st.sessions_failed += 1
            st.create_errors[getattr(e, "code", "CLIENT_TIMEOUT")] += 1
            return None
        st.create_ms.append((self.loop.time() - t) * 1000)
        st.sessions_opened += 1
        return info.session_id

    async def _close(self, sid: str, st: StepSamples) -> None:
        try:
            await asyncio.wait_for(self.client.close_session(sid), self.cfg.timeout_s)
            st.sessions_closed += 1
        except (VLDriveError, asyncio.TimeoutError):
            pass

    def _close_later(self, sid: str, st: StepSamples) -> None:
        # in the background: the vehicle goes on with its next frames meanwhile
        t = asyncio.ensure_future(self._close(sid, st))
        self._bg.add(t)
        t.add_done_callback(self._bg.discard)

    async def _rejoin(self, veh: _Vehicle, st: StepSamples, k: int, n_vehicles: int) -> None:
        veh.rejoin = False
        old = veh.sid
        if veh.replace:
            veh.replace = False
            if self.cfg.mode == "closed":
                await self.loop.run_in_executor(self.pool, self._new_identity, veh, n_vehicles)
            else:
                self._new_identity(veh, n_vehicles)
        veh.sid = await self._create(veh, st)
        veh.k0 = k
        if old is not None:
            self._close_later(old, st)

    # -- one vehicle
    async def _vehicle(self, veh: _Vehicle, st: StepSamples, t0: float, t_end: float,
                       t_cut: float, n_vehicles: int) -> None:
        cfg, loop = self.cfg, self.loop
        period = 1.0 / st.rate_hz
        base = t0 + veh.phase
        n_due = self._n_due(veh.phase, period, st.duration_s)
        st.offered += n_due
        skip = cfg.late == "skip"
        closed = cfg.mode == "closed"
        deadline_s = cfg.deadline_ms / 1000.0
        frames = getattr(self, "frames", None)
        skipped_due: list[float] = []
        free_at = loop.time()
        k = 0
        while k < n_due:
            if veh.rejoin:
                await self._rejoin(veh, st, k, n_vehicles)
                free_at = loop.time()
            due = base + k * period
            now = loop.time()
            if now < due:
                await asyncio.sleep(due - now)
                now = loop.time()
            if now >= t_cut:
                st.not_sent["backlog"] += n_due - k
                return
            if veh.sid is None:
                st.not_sent["no_session"] += 1
                veh.rejoin = True
                k += 1
                continue
            if skip:
                newest = min(n_due - 1, int((now - base) / period))
                if newest > k:
                    skipped_due.extend(base + j * period for j in range(k, newest))
                    st.not_sent["skipped"] += newest - k
                    k = newest
                    due = base + k * period
            st.lag_ms.append(max(0.0, now - max(due, free_at)) * 1000.0)
            idx = k - veh.k0
            ins = notice = None
            if closed:
                prefix = veh.prefix
                ins, notice = veh.text
                veh.text = (None, None)
            else:
                prefix = frames[(veh.frame_offset + k) % len(frames)]
            parts = (prefix, frame_header(veh.sid, idx, idx * period, ins, notice,
                                     cfg.server_deadline_ms))
            st.sent += 1
            self.inflight += 1
            t_send = loop.time()
            resp = None
            try:
                async with asyncio.timeout_at(min(t_send + cfg.timeout_s, t_cut)):
                    resp = await self._step(veh, parts)
            except TimeoutError:
                resp = None
                self._error(st, "CUTOFF" if loop.time() >= t_cut - 1e-3 else "CLIENT_TIMEOUT",
                            t0)
            except VLDriveError as e:
                resp = None
                self._error(st, e.code, t0)
                if e.code == "NOT_FOUND":
                    veh.rejoin = True            # the session expired or was evicted
            except Exception as e:               # a malformed answer
                resp = None
                self._error(st, f"CLIENT_{type(e).__name__}", t0)
            finally:
                self.inflight -= 1
            t_ans = loop.time()
            if resp is not None:
                lat = t_ans - due
                st.ok += 1
                st.latency_ms.append(lat * 1000.0)
                st.answer_t.append(t_ans - t0)
                st.rtt_ms.append((t_ans - t_send) * 1000.0)
                if t_ans <= t_end:
                    st.ok_in_window += 1
                if lat <= deadline_s:
                    st.good += 1
                for d in skipped_due:
                    st.stale_ms.append((t_ans - d) * 1000.0)
                st.queue_ms.append(resp.queue_ms)
                st.model_ms.append(resp.model_ms)
                st.total_ms.append(resp.total_ms)
                if resp.batch_size:
                    st.batch.append(resp.batch_size)
            skipped_due.clear()
            free_at = t_ans
            k += 1
            if closed and k < n_due and loop.time() < t_cut:
                ended = await loop.run_in_executor(self.pool, self._advance, veh, resp)
                if ended:
                    st.routes_done += 1
                    veh.rejoin = veh.replace = True

    async def _step(self, veh: _Vehicle, parts) -> StepResult:
        """One frame: gRPC on the vehicle's channel; REST on its own lane (raw client) or
        through the client's httpx pool (--http-client httpx, and https)."""
        if self.transport == "grpc":
            return await self.clients[veh.lane % len(self.clients)].step_fast(veh.sid, parts)
        lane = veh.lane if self.cfg.http_client == "raw" else None
        return await self.client.step_fast(veh.sid, parts, lane=lane)

    def _error(self, st: StepSamples, code: str, t0: float) -> None:
        st.errors[code] += 1
        st.error_t.append(self.loop.time() - t0)

    # -- side tasks
    async def _churn(self, vehicles: list, st: StepSamples, t0: float, t_end: float) -> None:
        rng = random.Random(self.cfg.seed * 31 + st.index)
        interval = 1.0 / self.cfg.churn_per_s
        t = t0 + interval
        while t < t_end:
            await asyncio.sleep(max(0.0, t - self.loop.time()))
            cands = [v for v in vehicles if v.sid is not None and not v.rejoin]
            if cands:
                v = rng.choice(cands)
                v.rejoin = v.replace = True
                st.churned += 1
            t += interval

    async def _lag_probe(self) -> None:
        tick = 0.02
        while True:
            t = self.loop.time()
            await asyncio.sleep(tick)
            st = self._cur
            if st is not None:
                st.loop_lag_ms.append(max(0.0, self.loop.time() - t - tick) * 1000.0)

    async def _progress(self) -> None:
        tty = self.cfg.progress if self.cfg.progress is not None else self.out.isatty()
        self._progress_tty = bool(tty)
        every = 0.25 if tty else 5.0
        seen = 0
        while True:
            await asyncio.sleep(every)
            st = self._cur
            if st is None or not self._cur_meta:
                continue
            t0, t_end, n_steps = self._cur_meta
            el = self.loop.time() - t0
            lat = st.latency_ms
            recent = sorted(lat[seen:]) if len(lat) > seen else []
            seen = len(lat)
            p = lambda q: recent[min(len(recent) - 1, int(q * len(recent)))]  # noqa: E731
            lag = sorted(st.lag_ms[-2000:])
            line = (f"step {st.index + 1}/{n_steps} {st.vehicles}x{st.rate_hz:g}Hz "
                    f"t {min(el, st.duration_s):5.1f}/{st.duration_s:g}s"
                    + (" (draining)" if el > st.duration_s else "")
                    + f" | sent {st.sent} ok {st.ok} err {sum(st.errors.values())}"
                    f" notsent {sum(st.not_sent.values())} inflight {self.inflight}"
                    + (f" | p50 {p(0.5):.0f} p99 {p(0.99):.0f} ms" if recent else " | -")
                    + (f" | gen lag p99 {lag[int(0.99 * (len(lag) - 1))]:.1f} ms" if lag else ""))
            if tty:
                cols = shutil.get_terminal_size((160, 24)).columns - 1
                print("\r\033[K" + line[:max(40, cols)], end="", file=self.out, flush=True)
                self._progress_shown = True
            else:
                print(line, file=self.out, flush=True)

    # -- one step
    async def _run_step(self, i: int, step: LoadStep) -> StepSamples:
        cfg, loop = self.cfg, self.loop
        st = StepSamples(index=i, vehicles=step.vehicles, rate_hz=step.rate_hz,
                         duration_s=step.duration_s)
        period = 1.0 / step.rate_hz
        vehicles = [_Vehicle(idx=v, lane=v, phase=(v / step.vehicles) * period)
                    for v in range(step.vehicles)]
        for v in vehicles:
            v.generation = -1
            if cfg.mode == "closed":
                await loop.run_in_executor(self.pool, self._new_identity, v, step.vehicles)
            else:
                self._new_identity(v, step.vehicles)
        sem = asyncio.Semaphore(cfg.open_concurrency)

        async def open_one(v):
            async with sem:
                v.sid = await self._create(v, st)
                if v.sid is None:
                    v.rejoin = True
        await asyncio.gather(*(open_one(v) for v in vehicles))
        if st.sessions_failed:
            st.notes.append(f"{st.sessions_failed} of {step.vehicles} sessions could not be "
                            f"opened ({dict(st.create_errors)})")
        t0 = loop.time() + 0.05
        t_end, t_cut = t0 + step.duration_s, t0 + step.duration_s + cfg.drain_s
        st.t_start = t0 - self.t_run0
        self._cur, self._cur_meta = st, (t0, t_end, len(cfg.steps))
        side = []
        if cfg.churn_per_s > 0:
            side.append(asyncio.ensure_future(self._churn(vehicles, st, t0, t_end)))
        interrupted = False
        try:
            await asyncio.gather(*(self._vehicle(v, st, t0, t_end, t_cut, step.vehicles)
                                   for v in vehicles))
        except asyncio.CancelledError:          # Ctrl-C / SIGTERM: keep what was measured
            interrupted = True
            ran = max(0.001, min(step.duration_s, loop.time() - t0))
            st.notes.append(f"interrupted after {ran:.1f} s of {step.duration_s:g} s")
            st.offered = min(st.offered, sum(self._n_due(v.phase, period, ran)
                                             for v in vehicles))
            st.duration_s = ran
            lost = st.sent - st.ok - sum(st.errors.values())
            if lost > 0:
                st.errors["CANCELLED"] += lost
            st.offered = max(st.offered, st.sent + sum(st.not_sent.values()))
            if st.offered > st.sent + sum(st.not_sent.values()):
                st.not_sent["interrupted"] += st.offered - st.sent - sum(st.not_sent.values())
            self._partial = st
        for t in side:
            t.cancel()
        self._cur_meta = ()
        closing = asyncio.gather(*(self._close(v.sid, st) for v in vehicles
                                   if v.sid is not None))
        if interrupted:
            try:
                await asyncio.wait_for(closing, 3.0)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass
            raise asyncio.CancelledError
        await closing
        if self._bg:
            await asyncio.gather(*list(self._bg), return_exceptions=True)
        self._cur = None
        return st

    # -- the run
    async def run(self) -> LoadReport:
        cfg = self.cfg
        self.loop = asyncio.get_running_loop()
        self.pool = ThreadPoolExecutor(max_workers=max(1, cfg.sim_threads),
                                       thread_name_prefix="vldrive-sim")
        # no SDK timeout: every request here runs under the generator's own deadline
        self.clients = [AsyncClient(self.target, self.transport, cfg.api_key, timeout=None,
                                    image_format=cfg.image_format, max_connections=None,
                                    grpc_options=_GRPC_OPTIONS)
                        for _ in range(cfg.grpc_channels if self.transport == "grpc" else 1)]
        self.client = self.clients[0]
        side = []
        sigterm = False
        try:                      # SIGTERM (docker stop) ends the run like Ctrl-C does
            self.loop.add_signal_handler(signal.SIGTERM, asyncio.current_task().cancel)
            sigterm = True
        except (NotImplementedError, RuntimeError, ValueError, AttributeError):
            pass
        try:
            try:
                m = await asyncio.wait_for(self.client.model_info(), 30)
            except (VLDriveError, asyncio.TimeoutError, OSError) as e:
                raise LoadError(f"cannot reach the server at {self.target} over "
                                f"{self.transport}: {e}") from None
            info = {"preset": m.preset, "dtype": m.dtype, "parameters": m.parameters,
                    "sensor_spec": m.sensor_spec, "limits": m.limits}
            self._spec = info["sensor_spec"]
            if cfg.mode == "closed":
                try:
                    self._drive = _sim_module()
                except Exception as e:
                    raise LoadError(f"closed mode needs sim.drive: {e!r}") from None
                self._scenarios = expand_scenarios(cfg.scenarios)
                self.frames = None
                self._frames_from = "closed-loop"
            else:
                await self._prepare_replay(self._spec)
            self.report = rep = LoadReport(config=self._config_dict(info))
            limit = info.get("limits", {}).get("max_sessions")
            most = max(s.vehicles for s in cfg.steps)
            if limit and most > limit:
                rep.warnings.append(f"{most} vehicles exceed the server's max_sessions "
                                    f"({limit}): the extra vehicles get no session")
            self.t_run0 = self.loop.time()
            side = [asyncio.ensure_future(self._lag_probe()),
                    asyncio.ensure_future(self._progress())]
            for i, step in enumerate(cfg.steps):
                self._partial = None
                try:
                    st = await self._run_step(i, step)
                except asyncio.CancelledError:
                    if self._partial is not None:
                        rep.steps.append(summarise(self._partial, cfg.deadline_ms))
                        rep.wall_s = self.loop.time() - self.t_run0
                        rep.warnings.append(f"step {i}: interrupted; its numbers cover "
                                            f"{self._partial.duration_s:.1f} s")
                    raise
                s = summarise(st, cfg.deadline_ms)
                rep.steps.append(s)
                rep.wall_s = self.loop.time() - self.t_run0
                g = s["generator"]
                if g["behind_schedule"]:
                    rep.warnings.append(
                        f"step {i}: the load generator fell behind schedule (frame lag p99 "
                        f"{g['lag_p99_ms']} ms, event-loop lag p99 {g['loop_lag_p99_ms']} ms "
                        f"> {g['limit_ms']:g} ms): latencies include the generator's own delay"
                        f"; use fewer vehicles per process or more processes")
                for note in s["notes"]:
                    rep.warnings.append(f"step {i}: {note}")
                lat = s["latency_ms"]
                self._say(f"step {i + 1}/{len(cfg.steps)}: {step.vehicles}x{step.rate_hz:g} Hz "
                          f"offered {s['offered_fps']:g}/s achieved {s['achieved_fps']:g}/s "
                          f"p50 {lat['p50']} p99 {lat['p99']} ms errors {s['error_count']} "
                          f"not sent {s['not_sent_count']}"
                          + (" [saturated]" if s["saturated"] else ""))
                if (len(cfg.steps) > 1 and cfg.stop_on_saturation and s["saturated"]
                        and i < len(cfg.steps) - 1):
                    rep.stopped = (f"step {i} saturated (achieved < 90% of offered or p99 > "
                                   f"{cfg.deadline_ms:g} ms); {len(cfg.steps) - i - 1} "
                                   f"step(s) not run")
                    break
            return rep
        finally:
            if sigterm:
                self.loop.remove_signal_handler(signal.SIGTERM)
            for t in side:
                t.cancel()
            self._clear_progress()
            await asyncio.gather(*side, return_exceptions=True)
            for c in self.clients:
                await c.close()
            self.pool.shutdown(wait=False, cancel_futures=True)


def run_load(cfg: LoadConfig, out=None) -> LoadReport:
    """Run the load test (blocking) and return its report."""
    return asyncio.run(LoadGenerator(cfg, out).run())


def raise_fd_limit(n: int) -> None:
    """Each REST vehicle holds a connection of its own: lift the soft fd limit if needed."""
    try:
        import resource
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = min(hard, max(soft, n + 256)) if hard != resource.RLIM_INFINITY else max(soft,
                                                                                       n + 256)
        if want > soft:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
    except Exception:
        pass
