"""`vldrive collect`: the simulator's expert drives the scenarios and writes a dataset in
LMDrive's layout — exactly what ``apps.data.lmdrive`` reads, so one reader serves real LMDrive
data and ours.

    vldrive collect --out DIR [--scenarios all] [--routes N] [--seed S]
                    [--preset NAME | --checkpoint DIR] [--noise P] [--notices/--no-notices]
                    [--workers K] [--route-m M] [--max-steps N] [--quality 90]
    vldrive collect --out DIR --relabel [--workers K]     (counterfactual labels only)

Routes: for every scenario (names or groups, ``sim.scenarios.expand``) and k in range(N), route
seed S + k, written to ``<scenario>/seed<NNNNN>`` (5 digits) under DIR. The camera sizes are the
sensor spec of ``--preset`` (default vldrive-mini) or of ``--checkpoint DIR/config.json``.

Layout written (one dataset frame per 10 Hz simulator tick, i.e. per expert action applied;
the state after the route's last tick is not a frame):

* ``<route>/rgb_full/%04d.jpg`` — front, left, right, rear stacked vertically, each at the
  FRONT's native size (the side views resized up with PIL bilinear): ``front_width ×
  4·front_height``, JPEG ``--quality``;
* ``<route>/lidar/%04d.npy`` — the simulator's LiDAR points, N×4 (x forward, y right, z up,
  intensity) in the model's LiDAR frame, stored as **float16** (half the disk; float16 keeps
  11 significant bits: ≤ 3 cm of rounding at 85 m, ≤ 3e-4 on the intensity). The reader
  converts to float32 (``np.ascontiguousarray(pts, dtype="<f4")``);
* ``<route>/measurements_all.json`` — a JSON list, one dict per frame: LMDrive's ``gps_x``,
  ``gps_y`` (world metres; highway-env's x, y), ``theta`` (highway-env's heading, radians),
  ``speed`` (m/s), ``x_command``, ``y_command`` (the route point 20 m ahead of the ego, world),
  ``throttle``, ``steer``, ``brake`` (the control actually applied; brake 0.0 / 1.0), plus our
  extras: ``waypoints`` (the EXPERT's planned waypoints at this frame, 5×[x, y] in the model
  frame — x right, forward = −y — rounded to 4 decimals), ``expert_steer``, ``expert_throttle``,
  ``expert_brake`` (what the expert wanted), ``perturbed`` (bool: the applied control was the
  noisy one), ``s`` (route progress, m), ``instruction_id`` (the navigation instruction in
  force), and the ego's pose against the route, the encoder's auxiliary lane target:
  ``lane_offset`` (m, signed, right of the route's centre line positive) and ``lane_heading``
  (rad, the ego's heading minus the route's, wrapped to (−π, π]). On a follow-the-lane highway
  route "the route" is the lane the car occupies (``VehicleSim(lane_relative=True)``): a car
  pushed across a lane line by the noise is labelled to keep that lane, and so are
  ``waypoints`` and the command point;
* ``<route>/collect_entries.json`` — the route's own index / navigation / notice entries and
  its result (RC, IS, DS, reason, collisions): the source of the three top-level files;
* ``<route>/counterfactual.json`` — junction routes only: the expert's plan for each sibling
  route (the junction's other turns / exits) from the same state, frame by frame until the
  routes part, with that route's instruction (``apps.data.counterfactual``);
* ``dataset_index.txt`` — ``<route_dir> <n_frames>`` per route;
* ``navigation_instruction_list.txt`` — one JSON per navigation instruction the navigator gave:
  route_path, town_id (the scenario name), weather_id 0, start_frame (the tick it was given;
  the first at 0), end_frame (the last tick before the next one, or the last frame), instruction
  (the exact text), instruction_id, instruction_args (``[x]`` where the text has a distance,
  else ``[]``), route_frames, bad_case (the route ended with a collision or RC < 100, or the
  segment is shorter than 5 frames; with ``--policy-checkpoint``, only a collision while the
  expert drove counts: one under the model is the model's, and the expert's labels around it
  — braking for the car it hit — are what DAgger is for);
* ``notice_instruction_list.json`` — ``{route_path: [{frame_id, instruction_id,
  instruction_args, instruction}]}`` from the notices the navigator gave (``--notices``, on by
  default).

World frame: highway-env's heading h has forward (cos h, sin h) and right = forward rotated
+90°, which is the reader's CARLA convention, so with gps = (x, y) and theta = h the reader's
``ego_targets`` are ``sim.drive.future_waypoints`` of the driven trajectory.

Accumulation: several runs into the same DIR add up. Every run regenerates the three
top-level files from all route dirs that hold a ``collect_entries.json`` (sorted by route), so a
route collected again is rewritten in place (its directory is replaced atomically), never
duplicated; index / list lines of routes we did not write (a real LMDrive route copied into DIR)
are kept.

Noise (DART-style recovery data, ``--noise P``, CLI default 0.5, API default 0; 0 = off): on a route-seeded
RNG, each tick without a perturbation starts one with probability P/20 (P ∈ [0, 20]: the
expected starts per 2 s of unperturbed driving), lasting 5–15 ticks, adding a constant steering
offset ±U(0.15, 0.40) to the expert's steer and scaling its throttle by U(0.5, 1.5); the
expert's brake is always kept. None in the first 10 ticks or the last 20 m of the route. The
perturbed control is applied and recorded as steer / throttle / brake, while ``waypoints``
always hold the expert's plan from the current (possibly off-course) state: recovery labels.

DAgger (``--policy-checkpoint DIR`` or ``--policy-url URL``): a model drives instead of the
expert — behind a server, one session per route, stepped on every tick with the navigator's
texts as `vldrive eval` drives it — while every frame is still labelled with the expert's
plan from the state the model put the car in. So the data holds the states the model itself
reaches (a roundabout's ring entered too wide, a turn begun late) with the expert's way back
from each: the cure for the covariate shift that expert-only data leaves. While the car is
more than ``--takeover-m`` (1.5 m) off its route or ``--takeover-rad`` (0.35) off its heading
the expert drives (after at least 5 ticks, until the car is within a fifth of both again, the
heading taken along the car's direction of travel: :class:`Takeover`),
so a route the model would lose goes on and its failure point is labelled, not cut off. Each
frame records ``driver`` ("policy" / "expert"); the model's ticks are never DART-perturbed.
A policy run is reproducible where the model's answers are (same checkpoint, dtype, threads):
``--policy-dtype fp32|bf16`` and ``--policy-threads N`` set how ``--policy-checkpoint`` is
served, and each route records both (``settings.policy``).

Reproducible: the same command writes byte-identical files (JPEG, npy, JSON), and a route's
files do not depend on the other routes of the run or on ``--workers``: highway-env's
intersection env changes IDMVehicle's class constants for every later env in the process, so
``sim.scenarios.make_env`` resets them to highway-env's own values before every environment. ``--workers K``
collects routes in K spawned processes (torch-free). Progress: a tqdm bar over routes on stderr,
then a one-line summary. Python API: :func:`collect`.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import sys
import time

__all__ = ["collect", "collect_route", "Takeover", "slip_angle", "expert_collisions", "run_tasks",
           "rebuild_lists", "resolve_sensor_spec", "route_path", "add_arguments", "run",
           "DEFAULT_PRESET"]

DEFAULT_PRESET = "vldrive-mini"
ENTRIES_FILE = "collect_entries.json"
INDEX_FILE = "dataset_index.txt"
NAV_FILE = "navigation_instruction_list.txt"
NOTICE_FILE = "notice_instruction_list.json"
VIEWS = ("front", "left", "right", "rear")

COMMAND_AHEAD_M = 20.0          # x_command / y_command: the route point this far ahead
MIN_SEGMENT_FRAMES = 5          # shorter navigation segments are bad cases
NOISE_WARMUP_TICKS = 10         # no perturbation before this tick …
NOISE_END_M = 20.0              # … nor within this many metres of the route's end
# DAgger (--policy-*): the expert takes the car while it is this far off its route …
TAKEOVER_M = 1.5
TAKEOVER_RAD = 0.35             # … or this far off the route's heading, for at least
TAKEOVER_MIN_TICKS = 5          # this many ticks and until it is back within a fifth of both
NOISE_TICKS = (5, 15)           # a perturbation lasts this many ticks (inclusive)
NOISE_STEER = (0.15, 0.40)      # |steering offset|: up to ~2 m off the lane at P = 1.5
NOISE_THROTTLE = (0.5, 1.5)     # throttle scale
NOISE_MAX = 20.0                # P/20 is a per-tick probability

_ROUTE_DIR = re.compile(r"^seed\d+$")
_PLACEHOLDER = re.compile(r"\[([a-z_]+)\]")


def route_path(scenario: str, seed: int) -> str:
    """The route directory relative to the dataset root: ``<scenario>/seed<NNNNN>``."""
    return f"{scenario}/seed{int(seed):05d}"


# --- sensor spec ---------------------------------------------------------------------------------

def resolve_sensor_spec(preset: str | None = None, checkpoint: str | None = None) -> dict:
    """The sensor spec of a preset (default vldrive-mini) or of a checkpoint's config.json
    (read directly: ``vldrive.checkpoint`` imports torch)."""
    from vldrive.config import ConfigError, VLDriveConfig, sensor_spec
    if checkpoint:
        path = os.path.join(checkpoint, "config.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"--checkpoint: {path} not found")
        try:
            with open(path, encoding="utf-8") as f:
                cfg = VLDriveConfig.from_dict(json.load(f)["config"])
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"--checkpoint: {path} is not a VLDrive checkpoint config "
                             f"({type(e).__name__}: {e})") from None
        except ConfigError as e:
            raise ValueError(f"--checkpoint: {path}: {e}") from None
        return sensor_spec(cfg)
    try:
        return sensor_spec(VLDriveConfig.from_name(preset or DEFAULT_PRESET))
    except ConfigError as e:
        raise ValueError(f"--{e}") from None


# --- instruction text → (id, args) ---------------------------------------------------------------

def _match_args(instruction_id: int, text: str) -> list | None:
    """The arguments with which ``text`` renders instruction ``instruction_id`` ([x] or []),
    None if no paraphrase of it matches."""
    from wire import instructions
    ins = instructions.get(instruction_id)
    for tpl in ins.paraphrases:
        parts = _PLACEHOLDER.split(tpl)       # literal, name, literal, name, …
        rx = "".join(re.escape(p) if i % 2 == 0 else r"(\d+)" for i, p in enumerate(parts))
        m = re.fullmatch(rx, text)
        if m:
            return [int(g) for g in m.groups()]
    return None


def _notice_id(text: str) -> tuple[int | None, list]:
    from wire import instructions
    for nid in instructions.notice_ids():
        args = _match_args(nid, text)
        if args is not None:
            return nid, args
    return None, []


# --- one route -----------------------------------------------------------------------------------

def _r(v: float, nd: int = 6) -> float:
    return round(float(v), nd)


def _rgb_full(cams: dict, Image, np):
    """{view: H×W×3} → one image: the four views stacked vertically at the front's size."""
    front = np.asarray(cams["front"], dtype=np.uint8)
    fh, fw = front.shape[:2]
    rows = [front]
    for v in VIEWS[1:]:
        a = np.asarray(cams[v], dtype=np.uint8)
        if a.shape[:2] != (fh, fw):
            a = np.asarray(Image.fromarray(a).resize((fw, fh), Image.Resampling.BILINEAR))
        rows.append(a)
    return Image.fromarray(np.ascontiguousarray(np.concatenate(rows, axis=0)))


def _dir_bytes(path: str) -> int:
    total = 0
    for dp, _, fns in os.walk(path):
        for fn in fns:
            total += os.path.getsize(os.path.join(dp, fn))
    return total


def _lane_pose(route, position, heading: float, s: float, np) -> tuple[float, float]:
    """(signed lateral offset (m, right positive), heading error (rad)) of the ego against the
    route's centre line, searched near progress ``s`` (a looped route passes a point twice)."""
    hint = int(np.searchsorted(route.s, float(s)))
    s_p, lateral, _, _ = route.project(position, hint=hint, back=20, ahead=40)
    dh = (float(heading) - route.heading_at(s_p) + math.pi) % (2 * math.pi) - math.pi
    return float(lateral), float(dh)


def expert_collisions(infractions, meas: list[dict]) -> int:
    """Collisions of a route that happened while the expert drove: every one of an expert
    route; of a DAgger route (frames with a ``driver``) those whose frame was the expert's.
    An infraction's ``step`` counts the ticks applied, so the controls that led into it are
    those of frame ``step - 1``."""
    n = 0
    for inf in infractions:
        if not inf.kind.startswith("collision"):
            continue
        f = min(max(int(inf.step) - 1, 0), len(meas) - 1)
        if not meas or meas[f].get("driver", "expert") == "expert":
            n += 1
    return n


def slip_angle(vehicle) -> float:
    """The angle (rad) between a highway-env vehicle's heading and its direction of travel:
    its kinematic bicycle moves along heading + β, β = atan(½·tan δ), δ the front-wheel angle
    of the action it last applied. On the roundabout's ring (δ ≈ −0.2 rad) β ≈ −0.1 rad, so a
    car that follows the ring exactly has a steady heading error of ≈ +0.1 rad."""
    delta = float(getattr(vehicle, "action", {}).get("steering", 0.0))
    return math.atan(0.5 * math.tan(delta))


class Takeover:
    """DAgger's takeover rule. The expert takes the car while it is more than ``takeover_m``
    off the route or ``takeover_rad`` off the route's heading; it hands the car back after at
    least ``TAKEOVER_MIN_TICKS`` once the car is within a fifth of both again, the heading
    now measured along the car's direction of travel (heading + slip angle). The body
    heading alone never came back within a fifth on a curve: on the ring the expert holds
    ≈ 0.1 rad of it (> 0.35 / 5) from the slip angle alone, so the expert kept every ring
    it took over at the entry, and the data held none of the model's own ring states."""

    def __init__(self, takeover_m: float = TAKEOVER_M, takeover_rad: float = TAKEOVER_RAD):
        self.takeover_m, self.takeover_rad = float(takeover_m), float(takeover_rad)
        self.expert_in_control = False
        self._held = 0

    def update(self, lane_off: float, lane_dh: float, slip: float = 0.0) -> bool:
        """Update who drives this tick from the car's pose against the route (lateral offset,
        body heading error, slip angle); → True when the expert takes over on this tick."""
        off, dh = abs(float(lane_off)), abs(float(lane_dh))
        if self.expert_in_control:
            self._held += 1
            if (self._held >= TAKEOVER_MIN_TICKS and off <= self.takeover_m / 5
                    and abs(float(lane_dh) + float(slip)) <= self.takeover_rad / 5):
                self.expert_in_control = False
            return False
        if off > self.takeover_m or dh > self.takeover_rad:
            self.expert_in_control, self._held = True, 0
            return True
        return False


class _PolicyDriver:
    """A model behind a server (SDK client, torch-free) driving a collection route, with the
    expert's :class:`Takeover`."""

    def __init__(self, policy: dict, instruction: str):
        from sim.client import Client
        self.takeover = Takeover(float(policy.get("takeover_m", TAKEOVER_M)),
                                 float(policy.get("takeover_rad", TAKEOVER_RAD)))
        self.client = Client(policy["url"], transport=policy.get("transport", "grpc"))
        self.sid = self.client.create_session(instruction).session_id

    def step(self, f: int, frame, instruction, notice) -> tuple[float, float, bool]:
        r = self.client.step(self.sid, f, frame, instruction=instruction, notice=notice)
        return float(r.steer), float(r.throttle), bool(r.brake)

    def close(self) -> None:
        try:
            self.client.close_session(self.sid)
        except Exception:   # the route's data is written either way
            pass
        self.client.close()


def collect_route(root: str, scenario: str, seed: int, sensor_spec: dict | None = None,
                  noise: float = 0.0, notices: bool = True, route_m: float | None = None,
                  max_steps: int | None = None, quality: int = 90,
                  policy: dict | None = None, labels_only: bool = False) -> dict:
    """Drive one route with the expert and write it under ``root/<scenario>/seed<NNNNN>``
    (replacing an earlier copy). ``policy`` ({"url", "transport", "takeover_m",
    "takeover_rad"}): a model behind that server drives instead, the expert taking over while
    the car is off its route (DAgger; see the module docstring). ``labels_only``: replay an
    already collected route without rendering, check that it reproduces the recorded
    measurements, and write only its counterfactual labels (``apps.data.counterfactual``).
    → a summary dict of the route (no wall-clock fields but ``wall_s``)."""
    import numpy as np
    from PIL import Image

    from sim.drive import VehicleSim
    from sim.scenarios import SCENARIOS

    from .counterfactual import FILE as CF_FILE, Alternatives

    t0 = time.perf_counter()
    rel = route_path(scenario, seed)
    final = os.path.join(root, rel)
    parent = os.path.dirname(final)
    if labels_only:
        if policy is not None:
            raise ValueError("labels_only: a DAgger route cannot be replayed without its model")
        recorded_path = os.path.join(final, "measurements_all.json")
        if not os.path.isfile(recorded_path):
            raise FileNotFoundError(f"{rel}: no measurements_all.json to replay")
        tmp = None
    else:
        os.makedirs(parent, exist_ok=True)
        tmp = os.path.join(parent, f".{os.path.basename(final)}.tmp{os.getpid()}")
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        os.makedirs(os.path.join(tmp, "rgb_full"))
        os.makedirs(os.path.join(tmp, "lidar"))

    sim = VehicleSim(scenario, int(seed), sensor_spec, notices=bool(notices), route_m=route_m,
                     lane_relative=True)
    alts = Alternatives(sim)
    rng = np.random.default_rng([int(seed), SCENARIOS.index(scenario), 0xDA27])
    p_start = float(noise) / NOISE_MAX
    left, offset, tscale = 0, 0.0, 1.0
    meas: list[dict] = []
    notice_list: list[dict] = []
    n_perturbed = 0
    driver = _PolicyDriver(policy, sim.instruction) if policy else None
    n_policy, takeovers = 0, 0
    try:
        while not sim.done:
            if max_steps is not None and sim.step_index >= max_steps:
                sim.stop("max_steps")
                break
            f = sim.step_index
            fr = None if labels_only else sim.frame()     # rendering changes no state
            instruction, notice = sim.pending_text()
            iid = sim.instruction_id
            ego = sim.ego
            x, y, heading = float(ego.position[0]), float(ego.position[1]), float(ego.heading)
            speed = float(ego.speed)
            s = float(sim.scorer.progress)
            es, et, eb = sim.expert_action()
            ea = sim.last_expert
            route = sim.expert.route     # the lane the car occupies on a follow-the-lane route
            wp = np.array(ea.waypoints, dtype=np.float64)
            cmd = route.point_at(float(ea.s) + COMMAND_AHEAD_M)
            lane_off, lane_dh = _lane_pose(route, ego.position, heading, s, np)
            alts.observe(sim, float(ea.s))

            # DART-style perturbation
            near_end = s >= route.length - NOISE_END_M
            if left > 0 and near_end:
                left = 0
            if left == 0 and p_start > 0 and f >= NOISE_WARMUP_TICKS and not near_end:
                if rng.random() < p_start:
                    left = int(rng.integers(NOISE_TICKS[0], NOISE_TICKS[1] + 1))
                    sign = 1.0 if rng.random() < 0.5 else -1.0
                    offset = sign * float(rng.uniform(*NOISE_STEER))
                    tscale = float(rng.uniform(*NOISE_THROTTLE))
            perturbed = left > 0
            steer, throttle, brake = float(es), float(et), bool(eb)
            by_policy = False
            if driver is not None:
                # the model is stepped on every tick (its session sees the whole route, as
                # served); it drives unless the expert has taken over
                ps, pt, pb = driver.step(f, fr, instruction, notice)
                if driver.takeover.update(lane_off, lane_dh, slip_angle(ego)):
                    takeovers += 1
                if not driver.takeover.expert_in_control:
                    by_policy, perturbed, left = True, False, 0
                    steer, throttle, brake = ps, pt, pb
                    n_policy += 1
            if perturbed:
                left -= 1
                n_perturbed += 1
                steer = float(np.clip(es + offset, -1.0, 1.0))
                throttle = 0.0 if eb else float(np.clip(et * tscale, 0.0, 1.0))

            if not labels_only:
                _rgb_full(fr.cameras, Image, np).save(
                    os.path.join(tmp, "rgb_full", f"{f:04d}.jpg"), format="JPEG",
                    quality=int(quality))
                pts = np.asarray(fr.lidar, dtype=np.float32).reshape(-1, 4)
                np.save(os.path.join(tmp, "lidar", f"{f:04d}.npy"), pts.astype(np.float16))
            meas.append({
                "gps_x": x, "gps_y": y, "theta": heading, "speed": speed,
                "x_command": _r(cmd[0]), "y_command": _r(cmd[1]),
                "throttle": _r(throttle), "steer": _r(steer), "brake": 1.0 if brake else 0.0,
                "waypoints": [[round(float(a), 4) + 0.0, round(float(b), 4) + 0.0]
                              for a, b in wp],             # + 0.0: no "-0.0" in the JSON
                "expert_steer": _r(es), "expert_throttle": _r(et),
                "expert_brake": 1.0 if eb else 0.0, "perturbed": bool(perturbed),
                **({"driver": "policy" if by_policy else "expert"} if driver else {}),
                "s": _r(s, 4), "instruction_id": iid,
                "lane_offset": _r(lane_off, 4) + 0.0, "lane_heading": _r(lane_dh, 5) + 0.0,
            })
            if notice is not None:
                nid, nargs = _notice_id(notice)
                notice_list.append({"frame_id": f, "instruction_id": nid,
                                    "instruction_args": nargs, "instruction": notice})
            sim.apply(steer, throttle, brake, waypoints=wp)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if driver is not None:
            driver.close()

    n = len(meas)
    cf = alts.record(rel, scenario, _match_args) if alts else None
    cf_info = {"alternatives": len(cf["alternatives"]) if cf else 0,
               "counterfactual_frames": sum(len(a["waypoints"]) for a in cf["alternatives"])
               if cf else 0}
    if labels_only:
        with open(recorded_path, encoding="utf-8") as fh:
            recorded = json.load(fh)
        replayed = json.loads(json.dumps(meas, separators=(",", ":")))
        if replayed != recorded:
            bad = next((i for i, (a, b) in enumerate(zip(replayed, recorded)) if a != b),
                       min(len(replayed), len(recorded)))
            raise ValueError(f"{rel}: the replay does not reproduce the recorded measurements "
                             f"(first difference at frame {bad}: collected with other code or "
                             "settings); collect the route again")
        if cf is not None:
            _write_atomic(os.path.join(final, CF_FILE), json.dumps(cf, separators=(",", ":")))
        elif os.path.exists(os.path.join(final, CF_FILE)):
            os.remove(os.path.join(final, CF_FILE))
        return {"route": rel, "scenario": scenario, "seed": int(seed), "frames": n, **cf_info,
                "wall_s": round(time.perf_counter() - t0, 3)}
    if cf is not None:
        _write_atomic(os.path.join(tmp, CF_FILE), json.dumps(cf, separators=(",", ":")))
    res = sim.result()
    collided = expert_collisions(res.infractions, meas) > 0
    nav = [e for e in sim.spoken if e["kind"] == "navigation" and e["step"] < n]
    entries = []
    for j, e in enumerate(nav):
        start = int(e["step"])
        end = int(nav[j + 1]["step"]) - 1 if j + 1 < len(nav) else n - 1
        if end < start:
            continue
        args = _match_args(e["id"], e["text"]) if e["id"] is not None else None
        entries.append({
            "route_path": rel, "town_id": scenario, "weather_id": 0,
            "start_frame": start, "end_frame": end, "instruction": e["text"],
            "instruction_id": e["id"], "instruction_args": args or [], "route_frames": n,
            "bad_case": bool(collided or res.rc < 100.0
                             or end - start + 1 < MIN_SEGMENT_FRAMES),
        })
    result = {"rc": round(res.rc, 3), "is": round(res.is_, 4), "ds": round(res.ds, 3),
              "reason": res.reason, "collisions": res.collisions, "steps": res.steps,
              "length_m": round(res.length_m, 2)}
    record = {"route_path": rel, "scenario": scenario, "seed": int(seed), "n_frames": n,
              "navigation": entries, "notices": notice_list, "result": result,
              "perturbed_frames": n_perturbed,
              **({"policy_frames": n_policy, "takeovers": takeovers} if driver else {}),
              "settings": {"noise": float(noise), "notices": bool(notices), "route_m": route_m,
                           **({"policy": {k: v for k, v in policy.items() if k != "url"}}
                              if driver else {}),
                           "lane_relative": True,
                           "max_steps": max_steps, "quality": int(quality),
                           "cameras": _camera_sizes(sensor_spec)}}
    with open(os.path.join(tmp, "measurements_all.json"), "w", encoding="utf-8") as fh:
        json.dump(meas, fh, separators=(",", ":"))
    if n > 0:          # without frames a route has no place in the index: leave no directory
        with open(os.path.join(tmp, ENTRIES_FILE), "w", encoding="utf-8") as fh:
            json.dump(record, fh, indent=1, sort_keys=True)
    old = None
    if os.path.exists(final):
        old = os.path.join(parent, f".{os.path.basename(final)}.old{os.getpid()}")
        if os.path.exists(old):
            shutil.rmtree(old)
        os.replace(final, old)
    if n > 0:
        os.replace(tmp, final)
    else:
        shutil.rmtree(tmp, ignore_errors=True)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return {"route": rel, "scenario": scenario, "seed": int(seed), "frames": n,
            "entries": len(entries), "bad_entries": sum(e["bad_case"] for e in entries),
            "notices": len(notice_list), "perturbed_frames": n_perturbed,
            "policy_frames": n_policy, "takeovers": takeovers, **result, **cf_info,
            "bytes": _dir_bytes(final) if n > 0 else 0,
            "wall_s": round(time.perf_counter() - t0, 3)}


def _camera_sizes(spec: dict | None) -> dict:
    from sim.sensors import camera_sizes
    return {v: list(wh) for v, wh in camera_sizes(spec).items()}


def _collect_task(task: dict) -> dict:
    return collect_route(**task)


def run_tasks(tasks: list[dict], workers: int, done) -> None:
    """collect_route(**task) for every task, in this process (workers <= 1) or in that many
    spawned ones; ``done(result)`` as each finishes (in completion order)."""
    k = min(int(workers), len(tasks))
    if k <= 1:
        for t in tasks:
            done(collect_route(**t))
        return
    import multiprocessing as mp
    with mp.get_context("spawn").Pool(k) as pool:
        for r in pool.imap_unordered(_collect_task, tasks):
            done(r)


# --- top-level files -----------------------------------------------------------------------------

def _write_atomic(path: str, text: str) -> None:
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def _ours(root: str) -> list[dict]:
    """The collect_entries.json of every route directory under root, sorted by route."""
    out = []
    if not os.path.isdir(root):
        return out
    for scen in sorted(os.listdir(root)):
        sdir = os.path.join(root, scen)
        if scen.startswith(".") or not os.path.isdir(sdir):
            continue
        for r in sorted(os.listdir(sdir)):
            p = os.path.join(sdir, r, ENTRIES_FILE)
            if _ROUTE_DIR.match(r) and os.path.isfile(p):
                with open(p, encoding="utf-8") as f:
                    out.append(json.load(f))
    return sorted(out, key=lambda d: d["route_path"])


def _foreign(root: str, route: str) -> bool:
    """An existing line's route that is not ours but still on disk: keep its lines."""
    d = os.path.join(root, os.path.normpath(route.strip().rstrip("/")))
    return os.path.isdir(d) and not os.path.isfile(os.path.join(d, ENTRIES_FILE))


def rebuild_lists(root: str) -> dict:
    """Regenerate dataset_index.txt, navigation_instruction_list.txt and
    notice_instruction_list.json from every route directory's collect_entries.json (plus the
    lines of routes under root that we did not write). → {file: bytes}."""
    routes = _ours(root)
    index, nav = [], []
    notices: dict[str, list] = {}
    p_index, p_nav, p_not = (os.path.join(root, n) for n in (INDEX_FILE, NAV_FILE, NOTICE_FILE))
    if os.path.isfile(p_index):
        with open(p_index, encoding="utf-8") as f:
            index += [ln.rstrip("\n") for ln in f if ln.split() and _foreign(root, ln.split()[0])]
    if os.path.isfile(p_nav):
        with open(p_nav, encoding="utf-8") as f:
            for ln in f:
                if not ln.strip():
                    continue
                try:
                    rp = json.loads(ln).get("route_path", "")
                except (json.JSONDecodeError, AttributeError):
                    continue
                if isinstance(rp, str) and rp and _foreign(root, rp):
                    nav.append(ln.rstrip("\n"))
    if os.path.isfile(p_not):
        try:
            with open(p_not, encoding="utf-8") as f:
                old = json.load(f)
            if isinstance(old, dict):
                notices.update({k: v for k, v in old.items() if _foreign(root, k)})
        except json.JSONDecodeError:
            pass
    for rec in routes:
        index.append(f"{rec['route_path']} {rec['n_frames']}")
        nav += [json.dumps(e, sort_keys=False) for e in rec["navigation"]]
        if rec["notices"]:
            notices[rec["route_path"]] = rec["notices"]
    texts = {p_index: "".join(ln + "\n" for ln in index),
             p_nav: "".join(ln + "\n" for ln in nav),
             p_not: json.dumps(notices, indent=1) + "\n"}
    os.makedirs(root, exist_ok=True)
    for p, t in texts.items():
        _write_atomic(p, t)
    return {os.path.basename(p): len(t.encode()) for p, t in texts.items()}


# --- many routes ---------------------------------------------------------------------------------

def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def collect(out: str, scenarios, routes: int = 1, seed: int = 0, sensor_spec: dict | None = None,
            noise: float = 0.0, notices: bool = True, workers: int = 1,
            route_m: float | None = None, max_steps: int | None = None, quality: int = 90,
            progress: bool = True, policy: dict | None = None) -> dict:
    """Collect ``routes`` routes (seeds ``seed`` … ``seed + routes − 1``) of every scenario in
    ``scenarios`` (names / groups, list or comma-separated) into ``out`` and regenerate its
    index and instruction lists. ``sensor_spec``: camera sizes (``vldrive.config.sensor_spec``;
    None: vldrive-mini's). → summary dict: routes, frames, entries, bad_entries, bad_routes,
    perturbed_frames, notices, bytes, wall_s, frames_per_s, ms_per_frame, per-route list.
    ``policy``: DAgger, a model behind a running server drives ({"url", "transport",
    "takeover_m", "takeover_rad"}; module docstring)."""
    from sim.scenarios import expand

    try:
        names = expand(scenarios)
    except ValueError as e:
        raise ValueError(f"scenarios: {str(e).split(': ', 1)[-1]}") from None
    _check(bool(names), "scenarios: no scenario given")
    _check(int(routes) >= 1, f"routes: must be >= 1, got {routes}")
    _check(int(seed) >= 0, f"seed: must be >= 0, got {seed}")
    _check(0.0 <= float(noise) <= NOISE_MAX, f"noise: must be in [0, {NOISE_MAX:g}], got {noise}")
    _check(int(workers) >= 1, f"workers: must be >= 1, got {workers}")
    _check(route_m is None or float(route_m) > 0, f"route_m: must be > 0, got {route_m}")
    _check(max_steps is None or int(max_steps) >= 1, f"max_steps: must be >= 1, got {max_steps}")
    _check(1 <= int(quality) <= 100, f"quality: must be in [1, 100], got {quality}")
    if policy is not None:
        policy = dict(policy)
        _check(bool(policy.get("url")), "policy: needs the server's url")
        _check(policy.get("transport", "grpc") in ("grpc", "rest"),
               f"policy: transport must be grpc or rest, got {policy.get('transport')!r}")
        for k, lo in (("takeover_m", TAKEOVER_M), ("takeover_rad", TAKEOVER_RAD)):
            v = policy.setdefault(k, lo)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0,
                   f"policy: {k} must be > 0, got {v}")
    if sensor_spec is None:
        sensor_spec = resolve_sensor_spec(DEFAULT_PRESET)
    out = os.fspath(out)
    os.makedirs(out, exist_ok=True)
    tasks = [dict(root=out, scenario=n, seed=int(seed) + k, sensor_spec=sensor_spec,
                  noise=float(noise), notices=bool(notices),
                  route_m=None if route_m is None else float(route_m),
                  max_steps=None if max_steps is None else int(max_steps), quality=int(quality),
                  policy=None if policy is None else dict(policy))
             for n in names for k in range(int(routes))]
    t0 = time.perf_counter()
    results: list[dict] = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(tasks), unit="route", file=sys.stderr, desc="collect",
                   dynamic_ncols=True)

    def done(r: dict) -> None:
        results.append(r)
        if bar is not None:
            frames = sum(x["frames"] for x in results)
            bar.set_postfix_str(f"{frames} frames, "
                                f"{frames / max(time.perf_counter() - t0, 1e-9):.1f} frames/s, "
                                f"last {r['route']} RC={r['rc']:.0f}", refresh=False)
            bar.update(1)

    try:
        run_tasks(tasks, workers, done)
    finally:
        if bar is not None:
            bar.close()
        list_bytes = rebuild_lists(out)
    results.sort(key=lambda r: r["route"])
    wall = time.perf_counter() - t0
    frames = sum(r["frames"] for r in results)
    summary = {
        "out": out, "routes": len(results), "frames": frames,
        "entries": sum(r["entries"] for r in results),
        "bad_entries": sum(r["bad_entries"] for r in results),
        "bad_routes": sum(1 for r in results if r["bad_entries"]),
        "perturbed_frames": sum(r["perturbed_frames"] for r in results),
        "policy_frames": sum(r["policy_frames"] for r in results),
        "takeovers": sum(r["takeovers"] for r in results),
        "notices": sum(r["notices"] for r in results),
        "bytes": sum(r["bytes"] for r in results) + sum(list_bytes.values()),
        "wall_s": round(wall, 3), "frames_per_s": round(frames / max(wall, 1e-9), 2),
        "ms_per_frame": round(1000.0 * wall / max(frames, 1), 2),
        "bytes_per_frame": round(sum(r["bytes"] for r in results) / max(frames, 1), 1),
        "workers": int(workers), "route_results": results,
    }
    if progress:
        print(f"[collect] {summary['routes']} routes, {frames} frames, "
              f"{summary['bad_entries']}/{summary['entries']} bad entries "
              f"({summary['bad_routes']} routes), {summary['perturbed_frames']} perturbed frames, "
              + (f"{summary['policy_frames']} driven by the policy "
                 f"({summary['takeovers']} takeovers), " if policy else "") +
              f"{wall:.1f} s ({summary['ms_per_frame']:.1f} ms/frame), "
              f"{summary['bytes'] / 1e6:.1f} MB written "
              f"({summary['bytes_per_frame'] / 1e3:.1f} kB/frame) -> {out}",
              file=sys.stderr, flush=True)
    return summary


# --- CLI -----------------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset root (runs accumulate)")
    p.add_argument("--scenarios", default="all",
                   help="scenario / group names, comma-separated (default: all)")
    p.add_argument("--routes", type=int, default=1, help="routes per scenario (default 1)")
    p.add_argument("--seed", type=int, default=0, help="first route seed (default 0)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--preset", default=None,
                     help=f"camera sizes of this preset (default {DEFAULT_PRESET})")
    src.add_argument("--checkpoint", default=None,
                     help="camera sizes of this checkpoint's config.json")
    p.add_argument("--noise", type=float, default=0.5,
                   help="DART perturbation rate P: a perturbation starts with probability P/20 "
                        "per tick (default 0.5; 0 = none)")
    p.add_argument("--notices", action=argparse.BooleanOptionalAction, default=True,
                   help="let the navigator give notices (default on)")
    p.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    p.add_argument("--route-m", type=float, default=None,
                   help="cut every route to its first metres")
    p.add_argument("--max-steps", type=int, default=None, help="end a route after N ticks")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality (default 90)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.add_argument("--relabel", action="store_true",
                   help="collect nothing: replay every junction route already under --out "
                        "(no rendering; checked against its measurements) and write its "
                        "counterfactual labels (apps.data.counterfactual)")
    pol = p.add_mutually_exclusive_group()
    pol.add_argument("--policy-checkpoint", default=None,
                     help="DAgger: this checkpoint drives (served in this process), the expert "
                          "labels and takes over off the route")
    pol.add_argument("--policy-url", default=None,
                     help="DAgger: the model behind this running server drives "
                          "(grpc host:port, or http://host:port for REST)")
    # the served policy only chooses which states are visited (the expert labels every frame),
    # so bf16's rounding costs the data nothing; measured (bench/dagger_cost.py) it gains only
    # x1.04 a frame: the policy's ~33 ms a frame are not its matmuls
    p.add_argument("--policy-dtype", default="fp32", choices=["fp32", "bf16"],
                   help="DAgger: --policy-checkpoint served in this dtype (default fp32)")
    p.add_argument("--policy-threads", type=int, default=1,
                   help="DAgger: torch threads of --policy-checkpoint's engine (default 1)")
    p.add_argument("--takeover-m", type=float, default=TAKEOVER_M,
                   help=f"DAgger: the expert drives while the car is this far off its route "
                        f"(default {TAKEOVER_M:g} m)")
    p.add_argument("--takeover-rad", type=float, default=TAKEOVER_RAD,
                   help=f"DAgger: … or this far off its heading (default {TAKEOVER_RAD:g})")


def run(args) -> int:
    from sim.scenarios import expand
    if args.relabel:
        from .counterfactual import relabel
        _check(os.path.isdir(args.out), f"--out: {args.out} is not a directory")
        _check(args.workers >= 1, f"--workers: must be >= 1, got {args.workers}")
        r = relabel(args.out, workers=args.workers, progress=not args.quiet)
        if not args.quiet:
            print(f"[collect] relabelled {r['routes']} junction routes: {r['labelled_routes']} "
                  f"with counterfactual labels, {r['labelled_frames']} labelled frames "
                  f"({len(r['skipped_policy_routes'])} DAgger routes skipped), "
                  f"{r['wall_s']:.1f} s -> {args.out}", file=sys.stderr, flush=True)
        return 0
    try:
        names = expand(args.scenarios)
    except ValueError as e:
        raise ValueError(f"--scenarios: {str(e).split(': ', 1)[-1]}") from None
    _check(bool(names), "--scenarios: no scenario given")
    _check(args.routes >= 1, f"--routes: must be >= 1, got {args.routes}")
    _check(args.seed >= 0, f"--seed: must be >= 0, got {args.seed}")
    _check(0.0 <= args.noise <= NOISE_MAX,
           f"--noise: must be in [0, {NOISE_MAX:g}], got {args.noise}")
    _check(args.workers >= 1, f"--workers: must be >= 1, got {args.workers}")
    _check(args.route_m is None or args.route_m > 0, f"--route-m: must be > 0, got {args.route_m}")
    _check(args.max_steps is None or args.max_steps >= 1,
           f"--max-steps: must be >= 1, got {args.max_steps}")
    _check(1 <= args.quality <= 100, f"--quality: must be in [1, 100], got {args.quality}")
    _check(args.policy_threads >= 1, f"--policy-threads: must be >= 1, got {args.policy_threads}")
    for k in ("takeover_m", "takeover_rad"):
        v = getattr(args, k)
        _check(math.isfinite(v) and v > 0, f"--{k.replace('_', '-')}: must be > 0, got {v}")
    server = None
    policy = None
    try:
        if args.policy_checkpoint or args.policy_url:
            from sim.client import Client
            url = args.policy_url
            if args.policy_checkpoint:
                cfg = os.path.join(args.policy_checkpoint, "config.json")
                if not os.path.isfile(cfg):
                    raise FileNotFoundError(f"--policy-checkpoint: {cfg} not found")
                from apps.evaluate import InProcessServer
                server = InProcessServer(args.policy_checkpoint, "grpc",
                                         threads=args.policy_threads,
                                         dtype=args.policy_dtype).start()
                url = server.url
            transport = "rest" if url.startswith(("http://", "https://")) else "grpc"
            with Client(url, transport=transport) as c:
                served_spec = c.model_info().sensor_spec
            policy = {"url": url, "transport": transport, "takeover_m": args.takeover_m,
                      "takeover_rad": args.takeover_rad,
                      "checkpoint": os.path.basename(os.path.normpath(args.policy_checkpoint))
                      if args.policy_checkpoint else None}
            if args.policy_checkpoint:          # how it was served: part of what the data is
                policy.update(dtype=args.policy_dtype, threads=args.policy_threads)
        # the model's own camera sizes unless --preset / --checkpoint says otherwise
        spec = resolve_sensor_spec(args.preset, args.checkpoint) \
            if policy is None or args.preset or args.checkpoint else served_spec
        collect(args.out, names, routes=args.routes, seed=args.seed, sensor_spec=spec,
                noise=args.noise, notices=args.notices, workers=args.workers,
                route_m=args.route_m, max_steps=args.max_steps, quality=args.quality,
                progress=not args.quiet, policy=policy)
    finally:
        if server is not None:
            server.stop()
    return 0
