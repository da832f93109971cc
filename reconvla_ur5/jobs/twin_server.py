"""``reconvla-ur5 twin-server``: one MuJoCo twin in wall-clock mode behind UR's network ports
(:mod:`reconvla_ur5.twin.server`), on one loopback address, until SIGINT / SIGTERM.

::

    reconvla-ur5 twin-server --host 127.0.0.2 --series cb --gripper
    reconvla-ur5 twin-server --host 127.0.0.2 --config configs/sim.toml   # the sim cell's safety
    kill -USR1 <pid>   # press the emergency stop; kill -USR2 <pid> releases it

A factory-default UR5's safety configuration unless ``--config`` / ``--safety-config`` ask for
another (:mod:`reconvla_ur5.twin.server.safety_config`).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from reconvla_ur5.robot import ur5
from reconvla_ur5.twin.server import READY_LINE


def resolve_safety(config, safety_config):
    """What ``--config`` and ``--safety-config`` ask for: the factory default, a twin cell's
    (``ValueError`` for a real cell's configuration), a file's changes to either. Here, not in
    ``twin.server``, because reading a cell configuration is the control layer's."""
    from reconvla_ur5.control.config import load_config
    from reconvla_ur5.twin.controller import ProtectiveStopLimits
    from reconvla_ur5.twin.server.safety_config import (
        factory_safety,
        read_safety_config,
    )

    if config is None:
        base = factory_safety()
    elif (kind := load_config(config).robot.kind) != "twin":
        raise ValueError(f"{config}: [robot] kind = {kind!r}; --config takes a twin cell (kind = \"twin\"): "
                         "a real cell's safety lives on its controller (describe it with --safety-config)")
    else:
        base = ProtectiveStopLimits()  # what the twin cell runs in-process
    return read_safety_config(safety_config, base) if safety_config is not None else base


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="reconvla-ur5 twin-server",
        description="Serve the MuJoCo UR5 twin over RTDE (30004), dashboard (29999) and script (30003) "
                    "on one loopback address.")
    parser.add_argument("--host", default="127.0.0.1",
                        help="loopback address to listen on, 127.x.x.x (default 127.0.0.1); one twin per address")
    parser.add_argument("--series", choices=tuple(ur5.CONTROL_RATE_HZ), default="e",
                        help="controller generation to emulate: e (PolyScope 5.11, 500 Hz) or cb (3.15, 125 Hz)")
    parser.add_argument("--unlock-delay-s", type=float, default=ur5.UNLOCK_DELAY_S,
                        help="seconds after a protective stop before the dashboard may unlock it "
                             f"(real: {ur5.UNLOCK_DELAY_S:g})")
    parser.add_argument("--local-control", action="store_true",
                        help="answer 'is in remote control' with false (ur_rtde then refuses hosts other "
                             "than 127.0.0.1, as with a real robot in local mode)")
    parser.add_argument("--gripper", action="store_true",
                        help="also serve the twin's gripper as the Robotiq URCap socket on 63352 (the ur5 "
                             "backend of `reconvla-ur5 run` connects to it)")
    parser.add_argument("--config", metavar="CELL.toml",
                        help="a twin cell's configuration (e.g. configs/sim.toml): enforce that cell's controller "
                             "safety (its TCP box) instead of a factory-default UR5's")
    parser.add_argument("--safety-config", metavar="FILE.toml",
                        help="a safety configuration (joint limits, TCP box, planes, force limit; "
                             "docs/twin-server.md) whose keys override the factory defaults, or --config's")
    parser.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    return parser


def main(argv: list[str]) -> int:
    """Entry point of ``reconvla-ur5 twin-server``: serve until SIGINT / SIGTERM."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="twin-server %(levelname)s %(name)s: %(message)s")
    if not (args.unlock_delay_s >= 0 and args.unlock_delay_s < 3600):
        print(f"twin-server: --unlock-delay-s must be in [0, 3600) s, got {args.unlock_delay_s}", file=sys.stderr)
        return 2
    from reconvla_ur5.twin.server.net import loopback_host
    from reconvla_ur5.twin.server.server import TwinServer
    from reconvla_ur5.twin.twin import Twin

    try:
        loopback_host(args.host)
        safety = resolve_safety(args.config, args.safety_config)
    except ValueError as exc:
        print(f"twin-server: {exc}", file=sys.stderr)
        return 2
    asked = [f"cell safety of {args.config}" if args.config else "",
             f"safety from {args.safety_config}" if args.safety_config else ""]
    safety_text = " + ".join(filter(None, asked)) or "factory-default safety"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    with Twin(clock="wall", control_rate_hz=ur5.CONTROL_RATE_HZ[args.series], limits=safety) as twin:
        # An arm's emergency-stop button is wired to its controller, not to any port: here a
        # signal presses it (SIGUSR1) or twists it back out (SIGUSR2; then recover on the dashboard).
        signal.signal(signal.SIGUSR1, lambda *_: twin.press_emergency_stop())
        signal.signal(signal.SIGUSR2, lambda *_: twin.release_emergency_stop())
        try:
            server = TwinServer(twin, host=args.host, series=args.series, unlock_delay_s=args.unlock_delay_s,
                                remote_control=not args.local_control, gripper=args.gripper)
        except OSError as exc:
            print(f"twin-server: {exc}", file=sys.stderr)
            return 1
        with server:
            gripper = ", gripper 63352" if args.gripper else ""
            print(f"{READY_LINE} on {args.host}: RTDE 30004, dashboard 29999, script 30003{gripper} "
                  f"({args.series}-series, {server.box.rate_hz:.0f} Hz, {safety_text})", flush=True)
            while not stop.wait(0.5):
                pass
    return 0
