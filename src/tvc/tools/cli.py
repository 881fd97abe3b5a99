"""The ``tvc`` command line. Every command takes ``--config``; ``--json`` prints one JSON object.

Exit status: 0 success, 1 the request cannot be met (outside the workspace, no FK solution),
2 bad usage or configuration.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import math
import os
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from tvc import __version__
from tvc.config import Config, load_config
from tvc.errors import ConfigError, InputError, KinematicsError, TvcError
from tvc.mechanism.kinematics import Kinematics, limit_violations

if TYPE_CHECKING:
    from tvc.io.counts import CpuView
    from tvc.service.loop import Service

EXIT_OK = 0
EXIT_UNREACHABLE = 1
EXIT_USAGE = 2


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _failed(args: argparse.Namespace, rc: int, message: str) -> int:
    """An end without a result: the message on stderr and, with --json, ``{"exit", "error"}`` on stdout."""
    print(message, file=sys.stderr)
    if getattr(args, "json", False) and not getattr(args, "json_written", False):
        print(json.dumps({"exit": rc, "error": message}))
    return rc


def _emit(args: argparse.Namespace, data: dict[str, Any], lines: list[str]) -> None:
    if args.json:
        print(json.dumps(data, allow_nan=False))
    else:
        print("\n".join(lines))


def _fmt(v: Any) -> str:
    return ", ".join(f"{x:.6f}" for x in v)


def cmd_ik(cfg: Config, args: argparse.Namespace) -> int:
    kin = Kinematics(cfg.geometry)
    pose = kin.inverse(math.radians(args.alpha_deg), math.radians(args.beta_deg), args.h_mm)
    violations = limit_violations(kin, cfg.limits, pose)
    joints = kin.joint_angles(pose)
    data = {
        "alpha_deg": args.alpha_deg,
        "beta_deg": args.beta_deg,
        "h_mm": pose.p_mm[2],
        "legs_mm": list(pose.legs_mm),
        "p_mm": list(pose.p_mm),
        "R": [list(r) for r in pose.R],
        "gamma_deg": math.degrees(pose.gamma_rad),
        "revolute_deg": list(joints.revolute_deg),
        "spherical_deg": list(joints.spherical_deg),
        "within_limits": not violations,
        "violations": list(violations),
    }
    _emit(
        args,
        data,
        [
            f"legs_mm   {_fmt(pose.legs_mm)}",
            f"p_mm      {_fmt(pose.p_mm)}",
            f"gamma_deg {math.degrees(pose.gamma_rad):.6f}",
            "R         " + " | ".join(_fmt(r) for r in pose.R),
            f"revolute_deg  {_fmt(joints.revolute_deg)}",
            f"spherical_deg {_fmt(joints.spherical_deg)}",
            "within limits" if not violations else "OUTSIDE LIMITS: " + "; ".join(violations),
        ],
    )
    return _limits_status(violations)


def _limits_status(violations: tuple[str, ...]) -> int:
    """Outside the workspace is an answer (printed) and a failure (exit 1, reason on stderr)."""
    if violations:
        print("tvc: outside the workspace: " + "; ".join(violations), file=sys.stderr)
        return EXIT_UNREACHABLE
    return 0


def cmd_fk(cfg: Config, args: argparse.Namespace) -> int:
    kin = Kinematics(cfg.geometry)
    sol = kin.forward(tuple(args.legs_mm))
    pose = sol.pose
    violations = limit_violations(kin, cfg.limits, pose)
    data = {
        "legs_mm": list(pose.legs_mm),
        "alpha_deg": math.degrees(pose.alpha_rad),
        "beta_deg": math.degrees(pose.beta_rad),
        "gamma_deg": math.degrees(pose.gamma_rad),
        "p_mm": list(pose.p_mm),
        "R": [list(r) for r in pose.R],
        "residual_mm": sol.residual_mm,
        "iterations": sol.iterations,
        "branch": sol.branch,
        "within_limits": not violations,
        "violations": list(violations),
    }
    _emit(
        args,
        data,
        [
            f"alpha_deg {data['alpha_deg']:.6f}",
            f"beta_deg  {data['beta_deg']:.6f}",
            f"gamma_deg {data['gamma_deg']:.6f}",
            f"p_mm      {_fmt(pose.p_mm)}",
            f"residual_mm {sol.residual_mm:.3g} after {sol.iterations} iterations, branch {sol.branch}",
            "within limits" if not violations else "OUTSIDE LIMITS: " + "; ".join(violations),
        ],
    )
    return _limits_status(violations)


def cmd_statics(cfg: Config, args: argparse.Namespace) -> int:
    from tvc.mechanism.dynamics import Dynamics

    over: dict[str, Any] = {}
    if args.gravity is not None:
        if math.sqrt(sum(g * g for g in args.gravity)) < 1e-9:
            raise InputError("--gravity needs a direction of non-zero length")
        over.setdefault("environment", {})["gravity_direction"] = list(args.gravity)
    if args.flow_speed_ms is not None:
        over.setdefault("environment", {})["flow_speed_ms"] = args.flow_speed_ms
    if args.thrust_n is not None:
        over.setdefault("platform", {})["thrust_n"] = args.thrust_n
    if over:
        cfg = load_config(args.config, overrides=over)
    dyn = Dynamics(cfg)
    q = np.array([math.radians(args.alpha_deg), math.radians(args.beta_deg), dyn.kin.h_mm * 1e-3])
    pose = dyn.kin.inverse(float(q[0]), float(q[1]))
    violations = limit_violations(dyn.kin, cfg.limits, pose)
    eq = dyn.equilibrium(q)
    forces = dyn.statics(q)
    data = {
        "alpha_deg": args.alpha_deg,
        "beta_deg": args.beta_deg,
        "forces_n": [float(f) for f in forces],
        "revolute_constraint_n": [float(f) for f in eq.constraint_n],
        "legs_mm": list(pose.legs_mm),
        "gravity_direction": list(cfg.environment.gravity_direction),
        "thrust_n": cfg.platform.thrust_n,
        "flow_speed_ms": cfg.environment.flow_speed_ms,
        "within_limits": not violations,
        "violations": list(violations),
    }
    _emit(
        args,
        data,
        [
            f"forces_n  {_fmt(forces)}   (positive: the leg pushes the platform away from the base)",
            f"revolute constraint forces (perpendicular to each leg's plane) N  {_fmt(eq.constraint_n)}",
            "within limits" if not violations else "OUTSIDE LIMITS: " + "; ".join(violations),
        ],
    )
    return _limits_status(violations)


def cmd_workspace(cfg: Config, args: argparse.Namespace) -> int:
    from tvc.mechanism.workspace import Workspace

    kin = Kinematics(cfg.geometry)
    ws = Workspace(kin, cfg.limits, directions=args.directions)
    boundary = ws.boundary()
    rho = [r for _, r in boundary]
    k_min = int(np.argmin(rho))
    data = {
        "directions": len(boundary),
        "phi_deg": [math.degrees(p) for p, _ in boundary],
        "max_tilt_deg": [math.degrees(r) for r in rho],
        "min_max_tilt_deg": math.degrees(min(rho)),
        "min_at_phi_deg": math.degrees(boundary[k_min][0]),
        "max_max_tilt_deg": math.degrees(max(rho)),
        "limits": cfg.to_dict()["limits"],
    }
    if args.plot:
        from tvc.tools.analysis import plot_workspace

        plot_workspace(ws, Path(args.plot))
        data["plot"] = str(args.plot)
    lines = [
        f"reachable tilt |(α, β)| over {len(boundary)} directions: "
        f"{data['min_max_tilt_deg']:.3f}° (at φ = {data['min_at_phi_deg']:.1f}°) to {data['max_max_tilt_deg']:.3f}°",
    ]
    for deg in range(0, 360, 30):
        phi = math.radians(deg)
        lines.append(f"  φ {deg:3d}°  {math.degrees(ws.max_tilt(phi)):7.3f}°  bound by: {'; '.join(ws.binding_limits(phi))}")
    if args.plot:
        lines.append(f"plot written to {args.plot}")
    _emit(args, {k: v for k, v in data.items()}, lines)
    return 0


def cmd_analyze(cfg: Config, args: argparse.Namespace) -> int:
    from tvc.tools.analysis import run_analyses

    result = run_analyses(cfg, Path(args.out), closed_loop=not args.no_closed_loop)
    lines = [f"wrote {len(result.files)} files to {args.out}; see {Path(args.out) / 'index.md'}"]
    for s in result.closed_loop:
        lines.append(
            f"Fig. 24/25 closed loop {'with' if s.feedforward else 'without'} the feedforward: "
            f"legs ±{s.length_error_max_mm:.3f} mm (RMS {s.length_error_rms_mm:.3f}), tilt RMS {s.tilt_error_rms_deg:.3f}°, "
            f"past the reach {s.reach_overshoot_deg:.3f}°, forces vs inverse dynamics RMS {s.force_vs_model_rms_n:.2f} N"
        )
    _emit(
        args,
        {
            "out": str(args.out),
            "files": [str(p) for p in result.files],
            "closed_loop": [s.as_dict() for s in result.closed_loop],
        },
        lines,
    )
    return 0


def cmd_check_config(cfg: Config, args: argparse.Namespace) -> int:
    data = {"source": cfg.source, "config": cfg.to_dict()}
    if args.json:
        print(json.dumps(data))
    else:
        print(f"configuration OK ({cfg.source})")
        for section, values in cfg.to_dict().items():
            if section == "source":
                continue
            print(f"[{section}]")
            for key, value in values.items():
                print(f"{key} = {json.dumps(value)}")
    return 0


_PROTOCOL_HELP = "the actuators' protocol: dbc (the project's own) or cia402 (CANopen drives) (default: [actuators].protocol)"


def cmd_run(cfg: Config, args: argparse.Namespace) -> int:
    from firmware_sim.cli import sim_inputs
    from tvc.service.app import build, install_signal_handlers
    from tvc.tools.demo_flight import script

    if (args.thrust is not None or args.extra_load) and not args.with_sim:
        return _failed(args, EXIT_USAGE, "tvc run: --thrust and --extra-load set the simulator's loads: they need --with-sim")

    overrides: dict[str, dict[str, Any]] = {}
    if args.no_mavlink:
        overrides["mavlink"] = {"enabled": False}
    if args.foxglove is not None:
        overrides["telemetry"] = {"foxglove": args.foxglove}
    if args.protocol is not None:
        overrides["actuators"] = {"protocol": args.protocol}
    if overrides:
        cfg = load_config(args.config, overrides=overrides)
    built = build(
        cfg,
        with_sim=args.with_sim,
        sim_inputs=sim_inputs(args) if args.with_sim else None,
        interface=args.interface,
        channel=args.channel,
        script=script(args.script) if args.script else None,
        mavlink=None if args.no_mavlink else args.mavlink,
        zenoh_connect=tuple(args.zenoh_connect) if args.zenoh_connect else None,
        record_dir=args.record_dir,
    )
    install_signal_handlers(built.service)
    cpu = None
    rc, error = 1, None
    try:
        rc = built.service.run(args.duration_s)
        cpu = built.service.cpu.view(time.monotonic_ns())  # before the adapters' threads end
    except BaseException as exc:  # the summary is still written (then the exception goes on)
        error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        built.close()
        if args.json:
            print(json.dumps(service_summary(built.service, rc, error, cpu), default=str))
            args.json_written = True  # one JSON object: an error that follows is told on stderr only
    return rc


def service_summary(svc: Service, rc: int, error: str | None, cpu: CpuView | None) -> dict[str, Any]:
    """``tvc run --json`` (and ``tvc demo --json``'s ``service``): how it ended, whatever the end (faults active,
    the e-stop latched, adapters failed)."""
    from tvc.io.records import to_json

    sup = svc.supervision
    adapters = None if sup is None else sup.counts()
    return {
        "exit": rc,
        "error": error,
        "state": svc.core.state.value,
        "faults": [f.kind.value for f in svc.core.faults],
        "fault_details": [to_json(f) for f in svc.core.faults],
        "estop_latched": svc.core.estop_latched,
        "adapters": [] if adapters is None else [to_json(a) for a in adapters.adapters],
        "critical_lost": adapters is not None and adapters.critical_lost,
        "ticks": svc.stats.ticks,
        "late_ticks": svc.stats.late_ticks,
        "resyncs": svc.stats.resyncs,
        "max_tick_work_us": svc.stats.max_tick_work_ns / 1e3,
        "cpu": None if cpu is None else to_json(cpu),
        "residual_map": None if svc.reference_report is None else to_json(svc.reference_report),
    }


def cmd_commission(cfg: Config, args: argparse.Namespace) -> int:
    """`tvc commission`: the load monitor's reference map, recorded on a sweep the service flies (tvc.tools.commission)."""
    from firmware_sim.cli import sim_inputs
    from tvc.io.records import to_json
    from tvc.tools.commission import SweepSource, commission

    if (args.thrust is not None or args.extra_load) and not args.with_sim:
        return _failed(
            args, EXIT_USAGE, "tvc commission: --thrust and --extra-load set the simulator's loads: they need --with-sim"
        )
    if args.protocol is not None:
        cfg = load_config(args.config, overrides={"actuators": {"protocol": args.protocol}})
    try:
        source = SweepSource(args.reach_deg, args.step_deg, args.speed_deg_s, args.passes)
    except ValueError as exc:
        return _failed(args, EXIT_USAGE, f"tvc commission: {exc}")
    out = commission(
        cfg,
        source,
        args.accept_findings,
        with_sim=args.with_sim,
        sim_inputs=sim_inputs(args) if args.with_sim else None,
        interface=args.interface,
        channel=args.channel,
        record_dir=args.record_dir,
    )
    data = {"exit": EXIT_OK if out.written else EXIT_UNREACHABLE, **to_json(out)}
    frozen = f"{out.nodes_frozen} poses frozen as the reference ({out.nodes_learned} learned), {out.estimates} estimates"
    written = [f"residual map written: {out.path}", f"config hash {out.config_hash}", frozen, out.flight]
    if out.findings:
        written.append(f"warning: the monitor found {', '.join(out.findings)} during the flight (accepted)")
    lines = written if out.written else [f"tvc commission: no file written: {out.reason}"]
    _emit(args, data, lines)
    return int(data["exit"])


def cmd_demo(cfg: Config, args: argparse.Namespace) -> int:
    from tvc.tools.demo import run_demo

    try:
        return run_demo(args.out, args.duration_s, args.config, as_json=args.json, foxglove=args.foxglove, protocol=args.protocol)
    except Exception as exc:  # with --json, still one JSON object on stdout (the traceback follows on stderr)
        if args.json:
            print(json.dumps({"exit": 1, "error": f"{type(exc).__name__}: {exc}"}))
        raise


def cmd_review(cfg: Config, args: argparse.Namespace) -> int:
    from tvc.io.recorder import ReviewError, read
    from tvc.tools.review import plots, render_text, summarize, write_csv

    try:
        rec = read(list(args.files))
    except ReviewError as exc:
        return _failed(args, EXIT_USAGE, f"tvc review: {exc}")
    summary = summarize(rec)
    if args.plot:
        written = plots(rec, args.plot, (cfg.limits.stroke_min_mm, cfg.limits.stroke_max_mm))
        summary.update({k: str(v) for k, v in written.items()})
    if args.csv:
        summary["csv"] = [str(p) for p in write_csv(rec, args.csv)]
    if args.layout_png:
        from tvc.config import data_path
        from tvc.tools.foxglove_preview import render

        render(rec, data_path("foxglove-layout.json"), args.layout_png, args.at_s)
        summary["layout_png"] = str(args.layout_png)
    if args.json:
        print(json.dumps(summary, default=str))
    else:
        print(render_text(summary))
        if args.plot:
            print(f"plot: {args.plot}")
        if "plot_steps" in summary:
            print(f"step responses plot: {summary['plot_steps']}")
        if "plot_loads" in summary:
            print(f"loads plot: {summary['plot_loads']}")
    return 0


def cmd_zenoh_command(cfg: Config, args: argparse.Namespace) -> int:
    """`tvc estop [--clear]` and `tvc tare`: one command query to a running service over Zenoh."""
    from tvc.errors import ZenohUnreachable
    from tvc.io.zenoh_pub import query

    connect = tuple(args.zenoh_connect or cfg.telemetry.zenoh_connect)
    if not connect:
        raise InputError(
            "no Zenoh endpoint to reach the service: give --zenoh-connect ENDPOINT "
            "(a router, or the service's telemetry.zenoh_listen) or set telemetry.zenoh_connect"
        )
    command = "tare" if args.command == "tare" else "clear" if args.clear else "estop"
    key = f"{cfg.telemetry.key_prefix}/cmd/{command}"
    try:
        # the payload names the command: the service acts on nothing else (no wildcard, no empty get)
        replies = query(cfg.telemetry, connect, key, args.timeout_s, payload=command.encode())
    except ZenohUnreachable as exc:
        return _failed(args, EXIT_UNREACHABLE, f"tvc {args.command}: {exc}")
    if not replies:
        hint = " (a service answers cmd/tare only with control.load_monitor on)" if command == "tare" else ""
        return _failed(
            args,
            EXIT_UNREACHABLE,
            f"tvc {args.command}: no service answered {key} through {', '.join(connect)} within {args.timeout_s:g} s{hint}",
        )
    answers = [json.loads(r) for r in replies]
    _emit(
        args,
        {"key": key, "replies": answers},
        [
            f"{key}: accepted (service state was {a.get('state')})"
            if a.get("accepted")
            else f"{key}: refused ({a.get('reason')})"
            for a in answers
        ],
    )
    return 0 if any(a.get("accepted") for a in answers) else EXIT_UNREACHABLE


def cmd_protocol_doc(cfg: Config, args: argparse.Namespace) -> int:
    from tvc.protocol.document import render

    text = render()
    if args.out:
        Path(args.out).write_text(text)
    else:
        print(text, end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tvc", description="Thrust-vector control driver for a 3-RPS vectored thruster.")
    parser.add_argument("--version", action="version", version=f"tvc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    def add(name: str, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--config", type=Path, default=None, help="TOML file laid over the packaged config/tvc.toml")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        return p

    p = add("ik", "inverse kinematics: tilt → leg lengths and pose")
    p.add_argument("--alpha-deg", type=_finite_float, required=True)
    p.add_argument("--beta-deg", type=_finite_float, required=True)
    p.add_argument("--h-mm", type=_finite_float, default=None)
    p.set_defaults(func=cmd_ik)

    p = add("fk", "forward kinematics: leg lengths → pose")
    p.add_argument("--legs-mm", type=_finite_float, nargs=3, required=True, metavar=("L1", "L2", "L3"))
    p.set_defaults(func=cmd_fk)

    p = add("statics", "quasi-static actuator forces at a tilt")
    p.add_argument("--alpha-deg", type=_finite_float, required=True)
    p.add_argument("--beta-deg", type=_finite_float, required=True)
    p.add_argument(
        "--gravity",
        type=_finite_float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        default=None,
        help="gravity direction in the base frame",
    )
    p.add_argument("--thrust-n", type=_finite_float, default=None)
    p.add_argument("--flow-speed-ms", type=_finite_float, default=None)
    p.set_defaults(func=cmd_statics)

    p = add("workspace", "the reachable tilt set")
    p.add_argument("--plot", type=Path, default=None, metavar="FILE.png")
    p.add_argument("--directions", type=int, default=720)
    p.set_defaults(func=cmd_workspace)

    p = add("analyze", "reproduce the paper's analyses as PNG plots and CSV files")
    p.add_argument("--out", type=Path, default=Path("analysis"))
    p.add_argument(
        "--no-closed-loop",
        action="store_true",
        help="skip Fig. 24/25 through the simulator (the driver in the loop, some seconds)",
    )
    p.set_defaults(func=cmd_analyze)

    p = add("protocol-doc", "print the actuator CAN protocol document generated from config/actuators.dbc")
    p.add_argument("--out", type=Path, default=None, help="write it to this file instead of stdout")
    p.set_defaults(func=cmd_protocol_doc)

    sub.add_parser("sim", help="the simulated actuators on a CAN bus (tvc sim --help)", add_help=False)

    p = add("run", "the driver service: control loop, supervisor, setpoints, telemetry")
    p.add_argument("--with-sim", action="store_true", help="simulated actuators in this process on a virtual bus")
    from firmware_sim.cli import add_input_arguments

    add_input_arguments(p)  # --thrust, --extra-load: the simulator's, so only with --with-sim
    p.add_argument("--interface", default=None, help="python-can interface (default: [can].interface)")
    p.add_argument("--channel", default=None, help="CAN channel (default: [can].channel)")
    p.add_argument("--script", default=None, choices=("circle", "demo"), help="play a local setpoint script")
    p.add_argument(
        "--mavlink",
        default=None,
        metavar="CONNECTION",
        help="MAVLink endpoint, e.g. udpin:127.0.0.1:14600 (default: [mavlink].connection)",
    )
    p.add_argument("--no-mavlink", action="store_true", help="no MAVLink endpoint")
    p.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--record-dir", default=None, metavar="DIR", help="MCAP recordings go here")
    p.add_argument(
        "--foxglove",
        default=None,
        metavar="HOST:PORT",
        help='live view for Foxglove/Lichtblick over the Foxglove WebSocket protocol, e.g. 127.0.0.1:8765 ("" = off; '
        "default: [telemetry].foxglove)",
    )
    p.add_argument("--duration-s", type=_finite_float, default=None, help="stop (cleanly) after this long")
    p.add_argument("--protocol", default=None, choices=("dbc", "cia402"), help=_PROTOCOL_HELP)
    p.set_defaults(func=cmd_run)

    p = add(
        "commission",
        "record the load monitor's reference (its residual map) on a sweep of the workspace the service flies; "
        "written beside the parameters (mavlink.state_dir), loaded by the service at its start",
    )
    p.add_argument("--with-sim", action="store_true", help="simulated actuators in this process on a virtual bus")
    add_input_arguments(p)
    p.add_argument("--interface", default=None, help="python-can interface (default: [can].interface)")
    p.add_argument("--channel", default=None, help="CAN channel (default: [can].channel)")
    p.add_argument("--protocol", default=None, choices=("dbc", "cia402"), help=_PROTOCOL_HELP)
    p.add_argument("--record-dir", default=None, metavar="DIR", help="the flight's MCAP recording goes here")
    p.add_argument("--reach-deg", type=_finite_float, default=21.0, help="the raster spans ±this in α and β (default 21)")
    p.add_argument("--step-deg", type=_finite_float, default=3.0, help="between rows (default 3: the map's grid)")
    p.add_argument("--speed-deg-s", type=_finite_float, default=10.0, help="along the rows (default 10)")
    p.add_argument("--passes", type=int, default=2, choices=(1, 2), help="1: rows; 2: rows, then columns (default)")
    p.add_argument(
        "--accept-findings",
        action="store_true",
        help="write the map even if the load monitor found something during the flight (by default none is written)",
    )
    p.set_defaults(func=cmd_commission)

    p = add("demo", "the whole product on this machine: simulator, driver, scripted autopilot, recording, review")
    p.add_argument("--out", type=Path, default=Path("demo-out"))
    p.add_argument("--duration-s", type=_finite_float, default=None, help="scale the script to this long (default 35 s)")
    p.add_argument(
        "--foxglove",
        default=None,
        metavar="HOST:PORT",
        help="also serve the live view at ws://HOST:PORT (Foxglove WebSocket protocol), e.g. 127.0.0.1:8765",
    )
    p.add_argument("--protocol", default=None, choices=("dbc", "cia402"), help=_PROTOCOL_HELP)
    p.set_defaults(func=cmd_demo)

    p = add("estop", "e-stop a running service over Zenoh (latched), or clear it with --clear")
    p.add_argument("--clear", action="store_true", help="clear a latched e-stop")
    tare = add("tare", "zero a running service's load readings over Zenoh: at rest in the water, the propeller stopped")
    for q in (p, tare):
        q.add_argument(
            "--zenoh-connect",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help="where the service is reachable, e.g. tcp/127.0.0.1:7447 (default: telemetry.zenoh_connect)",
        )
        q.add_argument("--timeout-s", type=_finite_float, default=2.0)
        q.set_defaults(func=cmd_zenoh_command)

    p = add("review", "summarize MCAP recordings; plot, CSV, JSON")
    p.add_argument("files", type=Path, nargs="+", metavar="FILE.mcap")
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png")
    p.add_argument("--csv", type=Path, default=None, metavar="DIR")
    p.add_argument(
        "--layout-png", type=Path, default=None, metavar="OUT.png", help="config/foxglove-layout.json's panels, drawn here"
    )
    p.add_argument("--at-s", type=_finite_float, default=None, help="the 3D panel's instant (default: the largest tilt)")
    p.set_defaults(func=cmd_review)

    p = add("check-config", "validate a configuration file and print the effective configuration")
    p.add_argument("file", type=Path, nargs="?", default=None)
    p.set_defaults(func=cmd_check_config)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["sim"]:
        from firmware_sim.cli import main as sim_main

        return sim_main(argv[1:], prog="tvc sim")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _dispatch(args)
    except BrokenPipeError:  # the reader went away (tvc ik ... | head -2): end quietly, as cat does
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_OK


def entry(argv: list[str] | None = None) -> NoReturn:
    """The process entry (``tvc``, ``python -m tvc``): ``main``, then an exit that skips interpreter finalisation.

    By the time ``main`` returns every adapter is closed (the recording finalised, the CAN bus shut down, the
    Zenoh session closed), so finalisation has nothing left to do but race: a thread that is not Python's
    (Zenoh's runtime) or a daemon thread whose stop timed out can wake into a finalising interpreter, and
    CPython then aborts the process. A clean stop would end in SIGABRT, a failed unit for systemd (CI saw
    ``tvc run`` exit -6 after SIGTERM once). A thread still alive is a defect: it is named in the log.
    A native crash before that prints every thread's Python stack to stderr (faulthandler), for the journal.
    """
    faulthandler.enable()
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse: --help and usage errors
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
        rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except KeyboardInterrupt:  # Ctrl-C in a command other than `tvc run` (which stops on SIGINT by itself)
        rc = 130
    except BaseException:  # a defect: the traceback, as Python would print it, and the same status
        traceback.print_exc()
        rc = 1
    left = [t.name for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive()]
    if left:
        from tvc.io.log import EventLog

        EventLog("tvc").event("threads_left", level="warning", threads=left, exit=rc)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can reach the reader
            pass
    os._exit(rc)


def _dispatch(args: argparse.Namespace) -> int:
    try:
        path = args.file if args.command == "check-config" and args.file is not None else args.config
        cfg = load_config(path)
        return int(args.func(cfg, args))
    except ConfigError as exc:
        return _failed(args, EXIT_USAGE, f"tvc: configuration error: {exc}")
    except InputError as exc:
        return _failed(args, EXIT_USAGE, f"tvc: invalid input: {exc}")
    except KinematicsError as exc:
        return _failed(args, EXIT_UNREACHABLE, f"tvc: {exc}")
    except TvcError as exc:
        return _failed(args, EXIT_UNREACHABLE, f"tvc: {exc}")


if __name__ == "__main__":
    sys.exit(main())
