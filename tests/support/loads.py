"""The demo flown in virtual time with the load monitor in the loop: issue 16.4's no-false-alarm runs
(tests/unit/control/test_fouling.py, and the 10-minute soak, ``python3 -m tests.bench.soak``)."""

from tvc.control.status import FaultRaised
from tvc.faults import FaultKind
from tvc.tools.demo_flight import demo_script


def demo_thrust(t_s: float) -> float:
    """Thrust steps 0 → 100 → 200 → 150 N, 5 s each, over and over."""
    return (0.0, 100.0, 200.0, 150.0)[int(t_s // 5.0) % 4]


def fly(rig, seconds, setpoint, thrust=None, t0_ns=None):
    """Tick for ``seconds``: ``setpoint(t_s)`` a Setpoint (or None), ``thrust(t_s)`` the propeller's, t from ``t0_ns``."""
    t0_ns = rig.now_ns if t0_ns is None else t0_ns
    end = rig.now_ns + int(seconds * 1e9)
    outs = []
    while rig.now_ns < end:
        t_s = (rig.now_ns - t0_ns) / 1e9
        if thrust is not None:
            rig.sim.set_thrust(thrust(t_s))
        outs.append(rig.tick(setpoint(t_s)))
    return outs


def demo(rig, t0_ns):
    src = demo_script()
    return lambda t_s: src.at(t_s % src.duration_s, rig.now_ns)


def load_kinds(outs):
    return {
        (e.kind, e.leg)
        for o in outs
        for e in o.events
        if isinstance(e, FaultRaised) and e.kind in (FaultKind.DUCT_FOULING, FaultKind.LEG_FRICTION)
    }
