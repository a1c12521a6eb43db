"""`vldrive drive`: drive routes closed-loop and score them — `vldrive-sim drive` (sim/cli.py,
the same flags and output) with one more driver that needs the model core:

  --driver expert-controller   the simulator's expert plans the waypoints and the model
                               core's controller (`vldrive.control.Controller`, LMDrive's PID
                               pipeline, one per route) turns them into steer / throttle /
                               brake: checks the waypoint frame and the control mapping
                               end to end without a server or a checkpoint.

sim/ cannot import vldrive (the layering), so the controller is handed to the simulator's run
loop (`sim.drive.run_routes(controller_factory=...)`) from here.
"""
from __future__ import annotations

import argparse

DRIVERS = ("model", "expert", "expert-controller")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sim.cli import add_drive_arguments
    add_drive_arguments(p, drivers=DRIVERS)


def run(args) -> int:
    from sim.cli import cmd_drive
    factory = None
    if args.driver == "expert-controller":
        from vldrive.control import Controller
        factory = Controller
    return cmd_drive(args, controller_factory=factory)
