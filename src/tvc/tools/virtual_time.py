"""The driver's step and the simulated actuators in virtual time: one process, no threads, no clock, no bus.

Each tick the simulator advances to the tick's time, its frames go into ``Driver.step`` stamped with that time
and the simulator's own send time (as the CAN adapter stamps them with the wake and the kernel's time), and the
step's frames go back into the simulator: ``tvc run --with-sim`` with a virtual clock. ``tvc analyze``'s closed
loop, the tests' rig and the benchmarks tick through this.
"""

from __future__ import annotations

from firmware_sim.sim import Frame, Simulator
from tvc.config import Config
from tvc.control.driver import Driver, Retune, RxFrame, StepInput, StepOutput
from tvc.control.setpoint import Setpoint
from tvc.control.status import Fault
from tvc.control.tick import NO_REQUESTS, Requests
from tvc.io.cia402_boot import BootReport, boot_virtual
from tvc.units import NS_PER_S


def rx_frames(frames: list[Frame], now_ns: int) -> tuple[RxFrame, ...]:
    """The simulator's frames as the CAN adapter hands them to the step: taken at ``now_ns``, sent at their own time."""
    return tuple(
        RxFrame(f.arbitration_id, f.data, now_ns, f.is_extended_id, f.is_error_frame, False, f.timestamp_ns) for f in frames
    )


def boot_simulated(cfg: Config, sim: Simulator) -> BootReport:
    """The CiA 402 boot (``tvc.io.cia402_boot``) against simulated drives, in virtual time: their clock runs on
    while the boot waits, and each SDO request is answered within it."""
    from firmware_sim.cia402 import Cia402Simulator

    assert isinstance(sim, Cia402Simulator)

    def deliver(aid: int, data: bytes) -> list[tuple[int, bytes]]:
        sim.receive(Frame(aid, data))
        return [(f.arbitration_id, f.data) for f in sim.take_immediate()]

    def advance(seconds: float) -> list[tuple[int, bytes]]:
        return [(f.arbitration_id, f.data) for f in sim.advance(sim.now_ns + round(seconds * NS_PER_S))]

    return boot_virtual(cfg, deliver, advance, lambda: sim.now_ns)


class VirtualLoop:
    def __init__(self, cfg: Config, sim: Simulator | None = None) -> None:
        """With ``actuators.protocol = "cia402"`` the simulated drives are booted first (``boot``), in virtual time."""
        self.cfg = cfg
        self.boot: BootReport | None = None
        if cfg.actuators.protocol == "cia402":
            from firmware_sim.cia402 import Cia402Simulator

            self.sim = sim or Cia402Simulator(cfg)
            self.boot = boot_simulated(cfg, self.sim)
        else:
            self.sim = sim or Simulator(cfg)
        self.driver = Driver(cfg, self.sim.codec)
        self.period_ns = round(NS_PER_S / cfg.control.rate_hz)
        self.now_ns = self.sim.now_ns

    def tick(
        self,
        setpoint: Setpoint | None,
        requests: Requests = NO_REQUESTS,
        *,
        periods: int = 1,
        retune: Retune | None = None,
        bus_ok: bool = True,
        loads_share: bool = True,
        deliver: bool = True,
        adapter_faults: tuple[Fault, ...] = (),
    ) -> StepOutput:
        """One tick, ``periods`` periods after the last (more than one: a late tick, the plant ran on meanwhile);
        ``deliver``: the step's frames reach the simulator; ``adapter_faults``: the service's supervisor's."""
        self.now_ns += periods * self.period_ns
        frames = rx_frames(self.sim.advance(self.now_ns), self.now_ns)
        inp = StepInput(
            self.now_ns, periods * self.period_ns, frames, setpoint, requests, retune, bus_ok, loads_share, adapter_faults
        )
        out = self.driver.step(inp)
        if deliver:
            for aid, data in out.frames:
                self.sim.receive(Frame(aid, data))
        return out
