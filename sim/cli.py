"""`vldrive-sim`: the client-side command line (no torch).

    vldrive-sim load  --url URL [--transport rest|grpc] --vehicles N --rate HZ
                      (--duration S | --ramp SPEC [--duration S per step]) [--mode replay|closed]
                      [--late queue|skip] [--churn PER_S] [--deadline-ms 100] [--report DIR]
    vldrive-sim drive --url URL [--transport rest|grpc] --scenario NAME[,NAME] --routes N
                      [--seed S] [--driver model|expert] [--instructions normal|empty|misleading]
                      [--report DIR]
    (`vldrive drive` is the same command with --driver expert-controller too: the expert's
    waypoints through the model core's controller, which this torch-free package cannot hold)

`--url` is `http://host:port` for REST and `host:port` for gRPC; `--transport` overrides the
guess (adding or dropping the scheme). The API key defaults to $VLDRIVE_API_KEY.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def _positive_float(s: str) -> float:
    v = float(s)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{s!r}: must be > 0")
    return v


def _nonneg_float(s: str) -> float:
    v = float(s)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{s!r}: must be >= 0")
    return v


def _positive_int(s: str) -> int:
    v = int(s)
    if v < 1:
        raise argparse.ArgumentTypeError(f"{s!r}: must be >= 1")
    return v


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=os.environ.get("VLDRIVE_SIM_URL"),
                   help="http://host:port (REST) or host:port (gRPC) [$VLDRIVE_SIM_URL]")
    p.add_argument("--transport", choices=("rest", "grpc"), default=None,
                   help="default: from the URL (a scheme means REST)")
    p.add_argument("--api-key", default=os.environ.get("VLDRIVE_API_KEY") or None,
                   help="bearer key [$VLDRIVE_API_KEY]")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="write the report (JSON, Markdown, PNG) into DIR")
    p.add_argument("--seed", type=int, default=0)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--progress", dest="progress", action="store_true", default=None,
                   help="an updating progress line on stderr (default: when it is a terminal;"
                        " otherwise a line every 5 s)")
    g.add_argument("--no-progress", dest="progress", action="store_false")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="vldrive-sim", description="VLDrive client side: "
                                 "closed-loop driving and load generation against a server.")
    sub = ap.add_subparsers(dest="command", required=True)

    ld = sub.add_parser(
        "load", help="offer N vehicles x R Hz (fixed or a ramp) and report latency/throughput",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Open-loop load: every vehicle sends a frame at its fixed rate whether or "
                    "not the previous answer came back; latency is measured from the "
                    "scheduled time (no coordinated omission).",
        epilog="ramp SPEC: '4x10,8x10,16x10' (vehicles x Hz), '4,8,16' (vehicles at --rate),"
               "\n  '4..64' (doubling), '4..64:+4' (adding 4), '4..64:x1.5'. Each step runs "
               "--duration s;\n  the ramp stops at the first saturated step (achieved < 90% "
               "of offered or p99 > deadline)\n  unless --no-stop.\n"
               "late modes: queue = every due frame is sent, in order, once its session is "
               "free;\n  skip = only the newest due frame is sent, older queued ones are "
               "skipped (counted).")
    _common(ld)
    ld.add_argument("--vehicles", type=_positive_int, default=4)
    ld.add_argument("--rate", type=_positive_float, default=10.0, help="frames/s per vehicle")
    ld.add_argument("--duration", type=_positive_float, default=10.0,
                    help="seconds (per step with --ramp)")
    ld.add_argument("--ramp", metavar="SPEC", default=None, help="step the offered load")
    ld.add_argument("--no-stop", action="store_true",
                    help="run every ramp step even after saturation")
    ld.add_argument("--mode", choices=("replay", "closed"), default="replay",
                    help="replay pre-rendered frames (fast) or a closed-loop simulator per "
                         "vehicle")
    ld.add_argument("--late", choices=("queue", "skip"), default="queue")
    ld.add_argument("--churn", type=_nonneg_float, default=0.0, metavar="PER_S",
                    help="vehicles leaving (session closed) and a new one joining, per second")
    ld.add_argument("--deadline-ms", type=_positive_float, default=100.0,
                    help="goodput deadline from the scheduled time (one 10 Hz frame)")
    ld.add_argument("--drain-s", type=_nonneg_float, default=5.0,
                    help="after a step, keep sending queued frames this long")
    ld.add_argument("--timeout-s", type=_positive_float, default=10.0, help="per request")
    ld.add_argument("--server-deadline-ms", type=_nonneg_float, default=0.0,
                    help="StepRequest.deadline_ms (0: the server's default)")
    ld.add_argument("--frames", type=_positive_int, default=16,
                    help="distinct pre-rendered frames (replay)")
    ld.add_argument("--frames-from", choices=("auto", "sim", "synthetic"), default="auto",
                    help="render replay frames with the simulator or synthetically (auto: the "
                         "simulator when it imports)")
    ld.add_argument("--image-format", choices=("jpeg", "raw"), default="jpeg")
    ld.add_argument("--lidar-points", type=_positive_int, default=20000,
                    help="points per synthetic LiDAR sweep")
    ld.add_argument("--scenario", action="append", default=None,
                    help="closed mode / simulator frames: scenario or group (repeatable, "
                         "comma list; default all)")
    ld.add_argument("--instructions", choices=("normal", "empty", "misleading"),
                    default="normal", help="closed mode: instruction style")
    ld.add_argument("--notices", action="store_true", help="closed mode: send the "
                    "navigator's notices too")
    ld.add_argument("--instruction", default="Follow the road and keep your lane.",
                    help="replay: the sessions' instruction")
    ld.add_argument("--http-client", choices=("raw", "httpx"), default="raw",
                    help="REST: the SDK's keep-alive HTTP/1.1 lane per vehicle (fast) or its "
                         "httpx pool")
    ld.add_argument("--grpc-channels", type=_positive_int, default=1)
    ld.add_argument("--sim-threads", type=_positive_int, default=2,
                    help="closed mode: threads rendering frames")
    ld.add_argument("--json", action="store_true", help="print the JSON report on stdout")

    add_drive_arguments(sub.add_parser("drive", help="drive routes closed-loop and score them"))
    return ap


DRIVER_HELP = {"model": "the server drives", "expert": "the reference driver (no server)",
               "expert-controller": "the expert's waypoints through the model core's "
                                    "controller (no server)"}


def add_drive_arguments(dr: argparse.ArgumentParser, drivers=("model", "expert")) -> None:
    """The `drive` command's flags; `vldrive drive` (apps/) adds the drivers that need the
    model core (expert-controller)."""
    _common(dr)
    dr.add_argument("--scenario", action="append", default=None,
                    help="scenario or group name (repeatable, comma list; default all)")
    dr.add_argument("--routes", type=_positive_int, default=1, help="routes per scenario")
    dr.add_argument("--driver", choices=drivers, default="model",
                    help="; ".join(f"{d}: {DRIVER_HELP[d]}" for d in drivers))
    dr.add_argument("--notices", action="store_true", help="send notices along the routes")
    dr.add_argument("--instructions", choices=("normal", "empty", "misleading"),
                    default="normal")
    dr.add_argument("--max-steps", type=_positive_int, default=None)


def _scenarios(values) -> list[str]:
    return [p.strip() for v in (values or ["all"]) for p in v.split(",") if p.strip()]


def cmd_load(a) -> int:
    from .load import LoadConfig, LoadError, LoadGenerator, LoadStep, parse_ramp, raise_fd_limit

    import asyncio

    try:
        steps = (parse_ramp(a.ramp, a.rate, a.duration) if a.ramp
                 else [LoadStep(a.vehicles, a.rate, a.duration)])
        cfg = LoadConfig(url=a.url, steps=steps, transport=a.transport, api_key=a.api_key,
                         mode=a.mode, late=a.late, churn_per_s=a.churn,
                         deadline_ms=a.deadline_ms, stop_on_saturation=not a.no_stop,
                         drain_s=a.drain_s, timeout_s=a.timeout_s, frames=a.frames,
                         frames_from=a.frames_from, image_format=a.image_format,
                         lidar_points=a.lidar_points, scenarios=_scenarios(a.scenario),
                         instructions=a.instructions, notices=a.notices,
                         instruction=a.instruction, seed=a.seed,
                         http_client=a.http_client, grpc_channels=a.grpc_channels,
                         server_deadline_ms=a.server_deadline_ms, progress=a.progress,
                         sim_threads=a.sim_threads).validate()
    except ValueError as e:
        print(f"vldrive-sim load: {e}", file=sys.stderr)
        return 2
    raise_fd_limit(max(s.vehicles for s in steps))
    gen = LoadGenerator(cfg)
    rc = 0
    try:
        rep = asyncio.run(gen.run())
    except LoadError as e:
        print(f"vldrive-sim load: {e}", file=sys.stderr)
        return 1
    except (KeyboardInterrupt, asyncio.CancelledError):      # Ctrl-C or SIGTERM
        rep = gen.report
        if rep is None:
            return 130
        rep.stopped = (rep.stopped + "; " if rep.stopped else "") + "interrupted"
        rc = 130
    print(rep.table(), file=sys.stderr if a.json else sys.stdout)
    if a.report:
        paths = rep.write(a.report)
        print("report: " + ", ".join(str(p) for p in paths.values()), file=sys.stderr)
    if a.json:
        print(json.dumps(rep.to_json(), indent=2))
    if rc == 0 and not any(s["ok"] for s in rep.steps):
        print("vldrive-sim load: no step was answered", file=sys.stderr)
        rc = 1
    return rc


def cmd_drive(a, controller_factory=None) -> int:
    """Run the `drive` command (`controller_factory`: for --driver expert-controller)."""
    from .load import parse_url

    if not a.url and a.driver == "model":
        print("drive: --url is required for --driver model (or $VLDRIVE_SIM_URL)",
              file=sys.stderr)
        return 2
    try:
        transport, target = parse_url(a.url, a.transport) if a.url else (None, None)
    except ValueError as e:
        print(f"drive: {e}", file=sys.stderr)
        return 2
    from pathlib import Path

    from .client import Client
    from .drive import run_routes
    from .scenarios import expand

    try:
        scenarios = expand(_scenarios(a.scenario))
    except ValueError as e:
        print(f"vldrive-sim drive: {e}", file=sys.stderr)
        return 2
    client = (Client(target, transport=transport, api_key=a.api_key)
              if a.url and a.driver == "model" else None)
    try:
        rep = run_routes(client, scenarios, a.routes, seed=a.seed, driver=a.driver,
                         instructions=a.instructions,
                         report_dir=Path(a.report) if a.report else None,
                         progress=a.progress is not False, max_steps=a.max_steps,
                         notices=a.notices, controller_factory=controller_factory)
    finally:
        if client is not None:
            client.close()
    print(rep.table())
    if a.report:
        print(f"report: {a.report}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    if not a.url and (a.command == "load" or a.driver == "model"):
        ap.error("--url is required (or $VLDRIVE_SIM_URL)")
    from .load import parse_url
    try:
        if a.url:
            parse_url(a.url, a.transport)
    except ValueError as e:
        ap.error(str(e))
    return cmd_load(a) if a.command == "load" else cmd_drive(a)


if __name__ == "__main__":
    sys.exit(main())
