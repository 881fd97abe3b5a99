"""``python -m firmware_sim`` and ``tvc sim``: the three simulated actuators on a CAN bus."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path

from firmware_sim.inputs import SimInputs, ThrustProfile, ThrustProfileError, extra_load_onset, parse_extra_load
from firmware_sim.plant import ExtraLoads, ExtraLoadsError
from tvc.config import load_config
from tvc.errors import ConfigError
from tvc.io.log import EventLog
from tvc.protocol.codec import FaultMode

FOLLOWING_ERROR = "following_error"  # firmware_sim.cia402's own fault mode (not imported here: canopen is slow to import)


def _fault(text: str) -> tuple[int, FaultMode | None, float]:
    """NODE:MODE[:VALUE]; the mode None: following_error (CiA 402 drives only)."""
    parts = text.split(":")
    if len(parts) == 2 and parts[1].lower() == FOLLOWING_ERROR and parts[0].isdigit():
        return int(parts[0]), None, 0.0
    try:
        node = int(parts[0])
        mode = FaultMode[parts[1].upper()]
        value = float(parts[2]) if len(parts) > 2 else 0.0
    except (IndexError, KeyError, ValueError):
        modes = ", ".join(m.name.lower() for m in FaultMode) + f" ({FOLLOWING_ERROR} with --protocol cia402)"
        raise argparse.ArgumentTypeError(f"{text!r}: expected NODE:MODE[:VALUE], MODE one of {modes}") from None
    if mode in (FaultMode.COULOMB_FRICTION, FaultMode.VISCOUS_FRICTION) and not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"{text!r}: friction must be >= 0 (N or N·s/m)")
    return node, mode, value


def _thrust(text: str) -> ThrustProfile:
    try:
        return ThrustProfile.parse(text)
    except ThrustProfileError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _extra_load(text: str) -> str:
    """One item, checked alone; ``sim_inputs`` lays the items over each other (which cannot fail then)."""
    try:
        parse_extra_load(extra_load_onset(text)[0])
    except ExtraLoadsError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_input_arguments(p: argparse.ArgumentParser) -> None:
    """``--thrust`` and ``--extra-load``: shared by ``tvc sim`` / ``python -m firmware_sim`` and ``tvc run --with-sim``."""
    p.add_argument(
        "--thrust",
        type=_thrust,
        default=None,
        metavar="PROFILE",
        help="the propeller thrust over time (s from the start : N), steps or ramps, e.g. 0:0,2:100,4:200 or "
        "0:200,3:200,4.5:0:ramp; @T starts the profile T s after the start (0:0,2:100@5) "
        "(default: [platform].thrust_n, constant)",
    )
    p.add_argument(
        "--extra-load",
        type=_extra_load,
        action="append",
        default=[],
        metavar="KIND:...",
        help="a load the driver's model does not know: lateral:FI:FJ (N at the duct, platform i/j axes), "
        "coulomb:LEG:N or viscous:LEG:NSM (friction on leg 1..3); @T applies it T s after the start, e.g. "
        "lateral:-20:-15@12 or coulomb:2:35@8 (repeatable)",
    )


def sim_inputs(args: argparse.Namespace) -> SimInputs:
    """The parsed ``--thrust`` and ``--extra-load`` items as one SimInputs."""
    extra: ExtraLoads | None = None
    later: list[tuple[float, str]] = []
    for text in args.extra_load:
        item, onset_s = extra_load_onset(text)
        if "@" in text:
            later.append((onset_s, item))
        else:
            extra = parse_extra_load(item, extra)
    later.sort(key=lambda x: x[0])  # stable: items with the same onset keep their order
    return SimInputs(args.thrust, extra, tuple(later))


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
    add_input_arguments(p)
    p.add_argument(
        "--protocol",
        default=None,
        choices=("dbc", "cia402"),
        help="dbc: the project's firmware; cia402: CANopen drives (config/tvc_drive.eds) (default: [actuators].protocol)",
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
    inputs = sim_inputs(args)
    log = EventLog("firmware_sim")
    try:
        cfg = load_config(args.config, overrides={"actuators": {"protocol": args.protocol}} if args.protocol else None)
    except ConfigError as exc:
        print(f"{prog}: configuration error: {exc}", file=sys.stderr)
        return 2
    if cfg.actuators.protocol != "cia402" and any(mode is None for _, mode, _ in args.fault):
        print(f"{prog}: --fault NODE:{FOLLOWING_ERROR} needs --protocol cia402", file=sys.stderr)
        return 2
    if args.offline and cfg.actuators.protocol == "cia402":
        print(f"{prog}: --offline flies the plant through the DBC firmware alone; it has no CiA 402 form", file=sys.stderr)
        return 2
    if args.offline:
        from firmware_sim.offline import run_offline

        print(json.dumps(run_offline(cfg, args.duration_s or 10.0, inputs=inputs).as_dict()))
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

    sim: Simulator
    if cfg.actuators.protocol == "cia402":
        from firmware_sim.cia402 import Cia402Simulator

        sim = Cia402Simulator(cfg, start_ns=time.monotonic_ns())
    else:
        sim = Simulator(cfg, start_ns=time.monotonic_ns())
    for node, mode, value in args.fault:
        if node not in sim.by_node:
            print(f"{prog}: --fault names node {node}; the nodes are {sorted(sim.by_node)}", file=sys.stderr)
            return 2
        if mode is None:
            from firmware_sim.cia402 import Cia402Simulator

            assert isinstance(sim, Cia402Simulator)
            sim.inject_following_error(node)
            log.event("fault_injected", node=node, mode=FOLLOWING_ERROR, value=0.0)
            continue
        sim.inject(node, mode, value)
        log.event("fault_injected", node=node, mode=mode.name, value=value)
    sim.apply_inputs(inputs)
    if inputs.text():
        log.event("sim_inputs", options=inputs.text())
    filters = sim.acceptance_filters()
    if filters is not None and interface == "socketcan":  # in the kernel: the flood of other ids never wakes the runner
        bus.set_filters([{"can_id": can_id, "can_mask": mask, "extended": False} for can_id, mask in filters])
    runner = SimRunner(sim, bus, log)
    signal.signal(signal.SIGTERM, lambda *_: runner._stop.set())
    signal.signal(signal.SIGINT, lambda *_: runner._stop.set())
    log.event(
        "started",
        interface=interface,
        channel=channel,
        nodes=list(sim.by_node),
        physics_rate_hz=cfg.sim.physics_rate_hz,
        protocol=cfg.actuators.protocol,
    )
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
            bad_sim_inputs=sim.bad_sim_inputs,
        )
    return 0
