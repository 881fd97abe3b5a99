"""``python -m firmware_sim`` and ``tvc sim``: the three simulated actuators on a CAN bus."""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from tvc.config import load_config
from tvc.errors import ConfigError
from tvc.io.log import EventLog
from tvc.protocol.codec import FaultMode


def _fault(text: str) -> tuple[int, FaultMode, float]:
    parts = text.split(":")
    try:
        node = int(parts[0])
        mode = FaultMode[parts[1].upper()]
        value = float(parts[2]) if len(parts) > 2 else 0.0
    except (IndexError, KeyError, ValueError):
        modes = ", ".join(m.name.lower() for m in FaultMode)
        raise argparse.ArgumentTypeError(f"{text!r}: expected NODE:MODE[:VALUE], MODE one of {modes}") from None
    return node, mode, value


def build_parser(prog: str = "firmware_sim") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Simulated actuator firmware (three legs) on a CAN bus.")
    p.add_argument("--config", type=Path, default=None, help="TOML file laid over the packaged config/tvc.toml")
    p.add_argument("--interface", default=None, help="python-can interface (default: [can].interface)")
    p.add_argument("--channel", default=None, help="CAN channel (default: [can].channel)")
    p.add_argument(
        "--fault",
        type=_fault,
        action="append",
        default=[],
        metavar="NODE:MODE[:VALUE]",
        help="inject a fault at start, e.g. 2:jam or 1:sensor_drift:0.5 (repeatable)",
    )
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: run until SIGTERM)")
    p.add_argument(
        "--offline",
        action="store_true",
        help="no bus: fly the paper's trajectory as fast as possible and print the tracking as JSON",
    )
    return p


def main(argv: list[str] | None = None, prog: str = "firmware_sim") -> int:
    args = build_parser(prog).parse_args(argv)
    log = EventLog("firmware_sim")
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"{prog}: configuration error: {exc}", file=sys.stderr)
        return 2
    if args.offline:
        from firmware_sim.offline import run_offline

        print(json.dumps(run_offline(cfg, args.duration_s or 10.0).as_dict()))
        return 0

    import can

    from firmware_sim.runner import SimRunner
    from firmware_sim.sim import Simulator

    interface = args.interface or cfg.can.interface
    channel = args.channel or cfg.can.channel
    if interface == "udp_multicast":
        print(f"{prog}: the udp_multicast interface would leave this machine; use socketcan or virtual", file=sys.stderr)
        return 2
    try:
        bus = can.Bus(interface=interface, channel=channel)
    except (can.CanError, OSError, ValueError) as exc:
        print(f"{prog}: cannot open CAN {interface} {channel}: {exc}", file=sys.stderr)
        return 1
    import time

    sim = Simulator(cfg, start_ns=time.monotonic_ns())
    for node, mode, value in args.fault:
        if node not in sim.by_node:
            print(f"{prog}: --fault names node {node}; the nodes are {sorted(sim.by_node)}", file=sys.stderr)
            return 2
        sim.inject(node, mode, value)
        log.event("fault_injected", node=node, mode=mode.name, value=value)
    runner = SimRunner(sim, bus, log)
    signal.signal(signal.SIGTERM, lambda *_: runner._stop.set())
    signal.signal(signal.SIGINT, lambda *_: runner._stop.set())
    log.event("started", interface=interface, channel=channel, nodes=list(sim.by_node), physics_rate_hz=cfg.sim.physics_rate_hz)
    try:
        runner.run(args.duration_s)
    finally:
        bus.shutdown()
        log.event(
            "stopped",
            frames_in=runner.frames_in,
            frames_out=runner.frames_out,
            send_errors=runner.send_errors,
            recv_errors=runner.recv_errors,
            backlog_dropped=runner.backlog_dropped,
            foreign_frames=sim.foreign_frames,
        )
    return 0
