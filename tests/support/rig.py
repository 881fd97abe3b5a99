"""The driver's pure core and the simulator wired together in virtual time (no threads, no clock)."""

from __future__ import annotations

import math
from collections.abc import Callable

from firmware_sim.sim import Frame, Simulator
from tvc.config import load_config
from tvc.control.bus_state import BusState
from tvc.control.fouling import LoadMonitor
from tvc.control.setpoint import Setpoint, SetpointMailbox, SetpointMode
from tvc.control.status import LoadsRecord, ServiceState
from tvc.control.tick import ControlCore, Requests, TickInput

MS = 1_000_000


class Rig:
    def __init__(self, rate_hz: float = 200.0, monitor: bool = False, **overrides):
        """``monitor``: the service's load monitor runs after each tick, its findings go into the next (``loads``)."""
        overrides.setdefault("control", {})["rate_hz"] = rate_hz
        self.cfg = load_config(overrides=overrides)
        self.sim = Simulator(self.cfg)
        self.core = ControlCore(self.cfg)
        self.bus = BusState(self.sim.codec, self.cfg)
        self.mailbox = SetpointMailbox()
        self.period_ns = round(1e9 / rate_hz)
        self.now_ns = 0
        self.outputs = []
        self.requests = Requests()
        self.bus_ok = True
        self.drop_tx = False
        self.monitor = LoadMonitor(self.cfg) if monitor else None
        self.monitor_slack: Callable[[], bool] | None = None  # False: no slack after this tick, the half waits
        self.loads: list[LoadsRecord] = []

    def tick(self, setpoint: Setpoint | None = None, requests: Requests | None = None, periods: int = 1):
        """One tick, ``periods`` periods after the last (more than one: a late tick, the plant ran on meanwhile)."""
        self.now_ns += periods * self.period_ns
        for f in self.sim.advance(self.now_ns):
            self.bus.ingest(f.arbitration_id, f.data, f.timestamp_ns, f.is_extended_id)
        if setpoint is not None:
            self.mailbox.put(setpoint)
        fb, hb = self.bus.snapshot()
        findings = self.monitor.findings if self.monitor is not None else ()
        out = self.core.tick(
            TickInput(
                self.now_ns,
                periods * self.period_ns,
                fb,
                hb,
                self.mailbox.latest(),
                requests or Requests(),
                self.bus_ok,
                self.bus.gains(),
                findings,
            )
        )
        if self.monitor is not None and self.monitor.push(self.now_ns, out.status) and self._slack():
            record = self.monitor.step()
            if record is not None:
                self.loads.append(record)
        for aid, data in self.bus.frames_for(out):
            if not self.drop_tx:
                self.sim.receive(Frame(aid, data))
        self.outputs.append(out)
        return out

    def _slack(self) -> bool:
        return self.monitor_slack is None or self.monitor_slack()

    def angle(self, alpha_deg: float, beta_deg: float) -> Setpoint:
        return Setpoint(SetpointMode.ANGLE, self.now_ns, "test", math.radians(alpha_deg), math.radians(beta_deg))

    def run(self, seconds: float, setpoint=None, until=None):
        """Tick for ``seconds``; ``setpoint`` is a Setpoint, a function of time (s) returning one, or None."""
        outs = []
        end = self.now_ns + int(seconds * 1e9)
        while self.now_ns < end:
            sp = setpoint(self.now_ns / 1e9) if callable(setpoint) else setpoint
            if isinstance(sp, Setpoint):
                sp = Setpoint(sp.mode, self.now_ns, sp.origin, sp.alpha_rad, sp.beta_rad, sp.alpha_rate_rads, sp.beta_rate_rads)
            outs.append(self.tick(sp))
            if until is not None and until(outs[-1]):
                break
        return outs

    def active(self, max_s: float = 2.0):
        self.run(max_s, until=lambda o: self.core.state == ServiceState.ACTIVE)
        assert self.core.state == ServiceState.ACTIVE, self.core.state
        return self

    @property
    def state(self) -> ServiceState:
        return self.core.state


class RunningService:
    """`tvc run --with-sim` built in this process from config overrides, its loop in a thread (a context manager)."""

    def __init__(self, tmp_path, overrides: dict, script_name: str | None = None):
        """The recording and the MAVLink state go below ``tmp_path`` unless ``overrides`` say where (the
        defaults, ``recordings`` and ``state``, are relative: the checkout, were they left)."""
        overrides.setdefault("telemetry", {}).setdefault("record_dir", str(tmp_path / "rec"))
        overrides.setdefault("mavlink", {}).setdefault("state_dir", str(tmp_path / "state"))
        self.overrides = overrides
        self.script_name = script_name
        self.log_file = open(tmp_path / "tvc.log", "a")

    def __enter__(self):
        import threading

        from tvc.io.log import EventLog
        from tvc.service.app import build

        cfg = load_config(overrides=self.overrides)
        self.built = build(cfg, with_sim=True, script_name=self.script_name, log=EventLog("tvc", self.log_file))
        self.service = self.built.service
        self.thread = threading.Thread(target=self.service.run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.service.requests.stop()
        self.thread.join(10)
        self.built.close()
        self.log_file.close()
