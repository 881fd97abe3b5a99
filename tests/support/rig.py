"""The driver's one step and the simulator in virtual time (``tvc.tools.virtual_time``), with a setpoint
mailbox and the outputs kept, for the tests."""

from __future__ import annotations

import math
from collections.abc import Callable

from tvc.config import load_config
from tvc.control.driver import Retune, StepOutput
from tvc.control.setpoint import Setpoint, SetpointMode
from tvc.control.status import LoadsRecord, ServiceState
from tvc.control.tick import Requests
from tvc.io.mailbox import SetpointMailbox
from tvc.tools.demo_flight import script
from tvc.tools.virtual_time import VirtualLoop

MS = 1_000_000


class Rig:
    def __init__(self, rate_hz: float = 200.0, monitor: bool = False, **overrides):
        """``monitor``: the load monitor runs in the step (``control.load_monitor``), its findings go into the next."""
        control = overrides.setdefault("control", {})
        control["rate_hz"] = rate_hz
        control["load_monitor"] = monitor
        self.cfg = load_config(overrides=overrides)
        self.loop = VirtualLoop(self.cfg)
        self.sim = self.loop.sim
        self.driver = self.loop.driver
        self.core = self.driver.core
        self.bus = self.driver.bus
        self.monitor = self.driver.loads
        self.mailbox = SetpointMailbox()
        self.outputs: list[StepOutput] = []
        self.bus_ok = True
        self.drop_tx = False
        self.adapter_faults: tuple = ()  # the service's supervisor's faults, into every tick
        self.retune: Retune | None = None  # applied by the next tick
        self.monitor_slack: Callable[[], bool] | None = None  # False: no share for the monitor in this step, the half waits
        self.loads: list[LoadsRecord] = []

    def tick(self, setpoint: Setpoint | None = None, requests: Requests | None = None, periods: int = 1) -> StepOutput:
        """One tick, ``periods`` periods after the last (more than one: a late tick, the plant ran on meanwhile)."""
        if setpoint is not None:
            self.mailbox.put(setpoint)
        retune, self.retune = self.retune, None
        out = self.loop.tick(
            self.mailbox.latest(),
            requests or Requests(),
            periods=periods,
            retune=retune,
            bus_ok=self.bus_ok,
            loads_share=self._slack(),
            deliver=not self.drop_tx,
            adapter_faults=self.adapter_faults,
        )
        if out.loads is not None:
            self.loads.append(out.loads)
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
    def now_ns(self) -> int:
        return self.loop.now_ns

    @now_ns.setter
    def now_ns(self, value: int) -> None:
        self.loop.now_ns = value

    @property
    def period_ns(self) -> int:
        """The time from one tick to the next (a test sets it longer for late ticks)."""
        return self.loop.period_ns

    @period_ns.setter
    def period_ns(self, value: int) -> None:
        self.loop.period_ns = value

    @property
    def state(self) -> ServiceState:
        return self.core.state


class RunningService:
    """`tvc run --with-sim` built in this process from config overrides, its loop in a thread (a context manager)."""

    def __init__(self, tmp_path, overrides: dict, script_name: str | None = None, sim_inputs=None):
        """The recording and the MAVLink state go below ``tmp_path`` unless ``overrides`` say where (the
        defaults, ``recordings`` and ``state``, are relative: the checkout, were they left)."""
        overrides.setdefault("telemetry", {}).setdefault("record_dir", str(tmp_path / "rec"))
        overrides.setdefault("mavlink", {}).setdefault("state_dir", str(tmp_path / "state"))
        self.overrides = overrides
        self.script_name = script_name
        self.sim_inputs = sim_inputs  # firmware_sim.inputs.SimInputs: what --thrust / --extra-load would give
        self.log_file = open(tmp_path / "tvc.log", "a")

    def __enter__(self):
        import threading

        from tvc.io.log import EventLog
        from tvc.service.app import build

        cfg = load_config(overrides=self.overrides)
        try:
            self.built = build(
                cfg,
                with_sim=True,
                script=script(self.script_name) if self.script_name else None,
                log=EventLog("tvc", self.log_file),
                sim_inputs=self.sim_inputs,
            )
        except BaseException:
            self.log_file.close()  # the with-block never runs: __exit__ would not close it
            raise
        self.service = self.built.service
        self.thread = threading.Thread(target=self.service.run, daemon=True)
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.service.requests.stop()
        self.thread.join(10)
        self.built.close()
        self.log_file.close()
