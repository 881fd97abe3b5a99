"""The demo's flight and the named local scripts (``tvc run --script``), out of the production modules.

``demo_script`` is flown by ``tvc demo``'s scripted autopilot over MAVLink (``tvc.tools.demo_autopilot``) and by
``--script demo`` locally (``tvc.io.script_player`` plays any ``ScriptedSource`` it is given).
"""

from __future__ import annotations

import math

from tvc.control.setpoint import ScriptedSource, ScriptStep
from tvc.errors import InputError


def script(name: str) -> ScriptedSource:
    """Named local scripts: 'circle' flies the paper's circle; 'demo' adds steps, a link loss and the return."""
    if name == "circle":
        return ScriptedSource([ScriptStep(1e9, "circle")])
    if name == "demo":
        return demo_script()
    raise InputError(f"unknown script {name!r}: 'circle' or 'demo'")


def demo_script() -> ScriptedSource:
    """The demo's flight, flown by ``tvc demo``'s autopilot over MAVLink and by ``--script demo`` locally:
    neutral, the paper's circle, three steps, a link loss and the return."""
    steps = [
        (2.0, "hold", 0.0, 0.0, "neutral"),
        (4 * math.pi, "circle", 0.0, 0.0, "paper circle α=(π/9)sin t, β=(π/9)cos t (clamped to the reachable set)"),
        (3.0, "hold", 0.0, 10.0, "step: β +10°"),
        (3.0, "hold", -12.0, 0.0, "step: α -12°"),
        (3.0, "hold", 8.0, -8.0, "step: α +8°, β -8°"),
        (3.0, "silence", 0.0, 0.0, "link loss: the autopilot goes quiet"),
        (3.0, "hold", 6.0, 6.0, "link back: α +6°, β +6°"),
        (4.0, "hold", 0.0, 0.0, "neutral"),
    ]
    out, until_s = [], 0.0
    for seconds, kind, alpha_deg, beta_deg, label in steps:
        until_s += seconds
        out.append(ScriptStep(until_s, kind, alpha_deg, beta_deg, label))
    return ScriptedSource(out)
