"""The composition root: one function builds the service from the validated configuration."""

from __future__ import annotations

import signal
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from tvc.config import Config
from tvc.control.fouling import monitor_settings
from tvc.control.setpoint import ScriptedSource
from tvc.errors import ConfigError
from tvc.io.can_adapter import ActuatorBus, open_bus
from tvc.io.counts import Rejected
from tvc.io.foxglove_views import SceneBuilder
from tvc.io.log import EventLog
from tvc.io.mailbox import SetpointMailbox
from tvc.io.notify import Notifier
from tvc.io.param_store import ParamStore
from tvc.io.recorder import McapRecorder
from tvc.io.residual_file import ReferenceReport, load_reference
from tvc.io.script_player import ScriptPlayer
from tvc.io.telemetry import TOPICS, TelemetryHub
from tvc.protocol.codec import Codec
from tvc.service.loop import RequestBox, Service
from tvc.service.supervise import Slot, SupervisorThread, Verdict

if TYPE_CHECKING:
    from firmware_sim.inputs import SimInputs
    from tvc.io.foxglove_ws import FoxgloveServer
    from tvc.io.mavlink.device import GimbalDevice
    from tvc.io.zenoh_pub import ZenohPublisher


@dataclass
class Built:
    """The service and the adapters built around it (None: not configured), and how to close them. ``zenoh`` and
    ``foxglove`` are the instances built first: after a restart the current one is the supervisor's
    (``service.supervision.slot(name).current``)."""

    service: Service
    cleanups: list[Callable[[], None]] = field(default_factory=list)
    zenoh: ZenohPublisher | None = None
    foxglove: FoxgloveServer | None = None
    mavlink: GimbalDevice | None = None
    sim_bus: tuple[str, str] | None = None  # (interface, channel) of the simulator built in, for its SimLoad frames

    def close(self) -> None:
        for fn in reversed(self.cleanups):
            try:
                fn()
            except Exception as exc:  # cleanup must go on
                self.service.log.event("cleanup_failed", level="warning", error=repr(exc))


def build(
    cfg: Config,
    *,
    with_sim: bool = False,
    sim_inputs: SimInputs | None = None,
    interface: str | None = None,
    channel: str | None = None,
    script: ScriptedSource | None = None,
    mavlink: str | None = None,
    zenoh_connect: tuple[str, ...] | None = None,
    record_dir: str | None = None,
    log: EventLog | None = None,
    residual_reference: bool = True,
) -> Built:
    """``residual_reference``: load the commissioned residual map (``tvc.io.residual_file``) for the load monitor
    (``tvc commission`` builds without it: it records a new one from empty)."""
    log = log or EventLog("tvc")
    codec = Codec.from_file()
    sim_threads: frozenset[str] = frozenset()
    cleanups: list[Callable[[], None]] = []
    if with_sim:
        from firmware_sim.runner import SimRunner
        from firmware_sim.sim import Simulator

        interface, channel = "virtual", f"tvc-sim-{uuid.uuid4().hex[:8]}"
        sim_bus = open_bus(interface, channel)
        sim: Simulator
        if cfg.actuators.protocol == "cia402":
            from firmware_sim.cia402 import Cia402Simulator

            sim = Cia402Simulator(cfg, start_ns=time.monotonic_ns())
        else:
            sim = Simulator(cfg, codec, start_ns=time.monotonic_ns())
        if sim_inputs is not None and sim_inputs.text():
            sim.apply_inputs(sim_inputs)
            log.event("sim_inputs", options=sim_inputs.text())
        runner = SimRunner(sim, sim_bus, EventLog("firmware_sim", log.stream)).start()
        cleanups += [sim_bus.shutdown, runner.stop]
        sim_threads = frozenset({SimRunner.thread_name})
    bus_interface, bus_channel = interface or cfg.can.interface, channel or cfg.can.channel
    if bus_interface == "udp_multicast":
        open_bus(bus_interface, bus_channel)  # refused at build time, not at the first reopen
    if cfg.actuators.protocol == "cia402":
        _boot_cia402(cfg, bus_interface, bus_channel, log, cleanups)
    actuators = ActuatorBus(lambda: open_bus(bus_interface, bus_channel), log)
    cleanups.append(actuators.close)
    mailbox = SetpointMailbox()
    reference, report = None, None
    if cfg.control.load_monitor and residual_reference:
        reference, report = load_reference(cfg, monitor_settings(cfg))
        _log_reference(log, report)
    service = Service(cfg, actuators, mailbox, log, Notifier(), RequestBox(), codec, reference)
    service.reference_report = report
    service.cpu.simulator_threads = sim_threads
    supervision = service.supervision = SupervisorThread(cfg.adapters, log, on_verdict=lambda v: _notify_verdict(service, v))
    supervision.add(Slot("can", actuators))
    service.io_sources["supervisor"] = supervision.counts
    params = ParamStore(
        cfg.control, cfg.mavlink.status_rate_hz, Path(cfg.mavlink.state_dir) / "params.json", cfg.limits.tilt_max_deg
    )
    for problem in params.load_errors:
        log.event("params_file_problem", level="warning", detail=problem)
    service.params = params
    device: GimbalDevice | None = None
    if cfg.mavlink.enabled or mavlink:
        from tvc.io.mavlink.device import GimbalDevice

        device = GimbalDevice(
            cfg,
            mailbox,
            service.status,
            service.core.ws,
            params,
            service.requests.estop,
            service.requests.clear,
            log,
            connection=mavlink,
        ).start()
        supervision.add(Slot("mavlink", device))
        service.counter_sources["mavlink"] = device.snapshot_counters
        cleanups.append(device.stop)
    zenoh, foxglove = _telemetry(cfg, service, mailbox, actuators, log, cleanups, zenoh_connect, record_dir)
    if script is not None:
        source = script

        def play() -> ScriptPlayer:
            return ScriptPlayer(source, mailbox, 50.0).start()

        player = supervision.add(Slot("script", play(), play))
        cleanups.append(lambda: player.current.stop())
    supervision.start()
    cleanups.append(supervision.stop)  # the first to stop: no restart while the adapters close
    return Built(service, cleanups, zenoh, foxglove, device, (bus_interface, bus_channel) if with_sim else None)


def _log_reference(log: EventLog, r: ReferenceReport) -> None:
    """The commissioned residual map, loaded or not: a rejected file is a warning naming the field (the service then
    runs as without one, its map learned online from empty)."""
    if r.status == "loaded":
        log.event("residual_map_loaded", path=r.path, config_hash=r.config_hash, nodes_frozen=r.nodes_frozen, made_utc=r.made_utc)
    elif r.status == "rejected":
        log.event("residual_map_rejected", level="warning", path=r.path, field=r.field, detail=r.detail)
    else:
        log.event("residual_map_absent", path=r.path)


def _boot_cia402(cfg: Config, interface: str, channel: str, log: EventLog, cleanups: list[Callable[[], None]]) -> None:
    """The CiA 402 drives' boot, before the loop: a refusal stops the start (what was started is closed)."""
    from tvc.io.cia402_boot import BootError, boot_on_bus

    try:
        report = boot_on_bus(cfg, interface, channel)
    except BootError as exc:
        log.event("cia402_boot_failed", level="error", node=exc.node, object=exc.what, error=str(exc))
        for fn in reversed(cleanups):
            fn()
        raise
    for n in report.nodes:
        log.event(
            "cia402_booted",
            node=n.node,
            vendor_id=f"0x{n.vendor_id:08X}",
            product_code=f"0x{n.product_code:08X}",
            revision=f"0x{n.revision:08X}",
            serial=n.serial,
            boot_up_s=round(n.boot_up_s, 3),
            attempts=n.attempts,
        )
    log.event("cia402_boot_done", duration_s=round(report.duration_s, 3), mode=cfg.actuators.cia402.mode)


def _telemetry(
    cfg: Config,
    service: Service,
    mailbox: SetpointMailbox,
    actuators: ActuatorBus,
    log: EventLog,
    cleanups: list[Callable[[], None]],
    zenoh_connect: tuple[str, ...] | None,
    record_dir: str | None,
) -> tuple[ZenohPublisher | None, FoxgloveServer | None]:
    """The telemetry hub and its consumers: MCAP recorder, Zenoh publisher, Foxglove live view."""
    tel = cfg.telemetry
    hub = TelemetryHub(tel.state_rate_hz, (cfg.limits.stroke_min_mm, cfg.limits.stroke_max_mm), tel.queue_size, SceneBuilder(cfg))
    service.add_sink(hub)
    service.load_sinks.append(hub.loads_sink)
    mailbox.listeners.append(hub.setpoint_sink)
    topics = tuple(t for t in TOPICS if t != "can" or tel.record_can)
    if tel.record_can and (tel.record or tel.foxglove):
        actuators.raw_sink = hub.can_sink
    supervision = service.supervision
    assert supervision is not None
    if tel.record:
        mcap_queue = hub.queue("mcap")

        def record() -> McapRecorder:
            return McapRecorder(
                Path(record_dir or tel.record_dir),
                mcap_queue,
                log,
                topics,
                int(tel.rotate_size_mb * 2**20),
                tel.rotate_duration_s,
                metadata={"config": cfg.source, "rate_hz": str(cfg.control.rate_hz)},
            ).start()

        recorder = supervision.add(Slot("mcap", record(), record))
        service.io_sources["recorder"] = lambda: recorder.current.counters()
        cleanups.append(lambda: recorder.current.stop())
    publisher: ZenohPublisher | None = None
    if tel.zenoh_enabled:
        from tvc.io.zenoh_pub import ZenohPublisher

        def counters() -> Rejected | None:
            status = service.status()
            return None if status is None else status.rejected

        commands: dict[str, Callable[[], None]] | None = None
        if tel.zenoh_commands:
            commands = {"estop": service.requests.estop, "clear": service.requests.clear}
            if cfg.control.load_monitor:  # no monitor, no tare: `tvc tare` then finds no service to answer it
                commands["tare"] = service.requests.tare
        zenoh_queue = hub.queue("zenoh")

        def publish() -> ZenohPublisher:
            return ZenohPublisher(
                tel, zenoh_queue, service.status, cfg.to_dict, counters, log, connect=zenoh_connect, commands=commands
            ).start()

        zslot = supervision.add(Slot("zenoh", publish(), publish))
        publisher = zslot.current
        service.io_sources["zenoh"] = lambda: zslot.current.snapshot()
        service.counter_sources["zenoh"] = lambda: zslot.current.refusals()
        cleanups.append(lambda: zslot.current.stop())
    live: FoxgloveServer | None = None
    if tel.foxglove:
        try:
            from tvc.io.foxglove_ws import FoxgloveServer
        except ImportError as exc:
            raise ConfigError("telemetry.foxglove", f"the live view needs foxglove-sdk: pip install 'tvc[live]' ({exc})") from exc
        fox_queue = hub.queue("foxglove")

        def serve() -> FoxgloveServer:
            return FoxgloveServer(tel.foxglove, fox_queue, log, topics, tel.foxglove_backlog).start()

        fslot = supervision.add(Slot("foxglove", serve(), serve))
        live = fslot.current
        service.io_sources["foxglove"] = lambda: fslot.current.snapshot()
        cleanups.append(lambda: fslot.current.stop())
    return publisher, live


def _notify_verdict(service: Service, v: Verdict) -> None:
    """systemd's STATUS line for an adapter that failed or became sound again."""
    if v.fault is None:
        service.notifier.notify(STATUS=f"{v.adapter} sound again")
    elif v.restart_in_s is not None:
        service.notifier.notify(STATUS=f"{v.fault.kind.value} ({v.fault.detail}): restart in {v.restart_in_s:g} s")
    else:
        service.notifier.notify(STATUS=f"{v.fault.kind.value} ({v.fault.detail})")


def install_signal_handlers(service: Service) -> None:
    """SIGTERM and SIGINT: a clean stop; SIGUSR1: e-stop (latched); SIGUSR2: clear the e-stop."""
    signal.signal(signal.SIGTERM, lambda *_: service.requests.stop())
    signal.signal(signal.SIGINT, lambda *_: service.requests.stop())
    signal.signal(signal.SIGUSR1, lambda *_: service.requests.estop())
    signal.signal(signal.SIGUSR2, lambda *_: service.requests.clear())
