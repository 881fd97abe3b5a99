"""One step: the running service's loop calls the same pure ``Driver.step`` as the virtual-time rig.

The service runs in real time with the simulator on a virtual bus and the MAVLink parameter protocol's retune
path in use; every input it hands to the step and every output it gets back are recorded. A fresh driver fed
the same inputs, as the rig feeds them (``tvc.tools.virtual_time``), must produce identical records: frames,
status, events, load records and notes. Nothing else reaches the driver from the service, and nothing the
host's speed does can change what the step makes of its inputs.
"""

from __future__ import annotations

import threading
import time

from tvc.config import load_config
from tvc.control.driver import Driver, StepInput, StepOutput
from tvc.control.status import ServiceState
from tvc.io.log import EventLog
from tvc.service.app import build
from tvc.tools.demo_flight import script


def test_the_service_and_a_fresh_driver_make_identical_records_from_identical_inputs(tmp_path):
    overrides = {
        "control": {"load_monitor": True},
        "mavlink": {"enabled": False, "state_dir": str(tmp_path)},
        "telemetry": {"zenoh_enabled": False, "record": False},
    }
    cfg = load_config(overrides=overrides)
    recorded: list[tuple[StepInput, StepOutput]] = []
    with open(tmp_path / "tvc.log", "w") as log_file:
        built = build(cfg, with_sim=True, script=script("circle"), log=EventLog("tvc", log_file))
        service = built.service
        step = service.driver.step

        def recording(inp: StepInput) -> StepOutput:
            out = step(inp)
            recorded.append((inp, out))
            return out

        service.driver.step = recording  # type: ignore[method-assign]  # before the loop's first tick
        thread = threading.Thread(target=service.run, daemon=True)
        thread.start()
        try:
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and not any(o.loads is not None for _, o in recorded[-50:]):
                time.sleep(0.05)
            # a retune through the service's parameter path, as the MAVLink device sets it: the step takes it
            assert service.params is not None and service.params.set("TVC_RATE_MAX", 45.0)[0]
            while time.monotonic() < deadline and not any(i.retune is not None for i, _ in recorded):
                time.sleep(0.05)
            n = len(recorded) + 100
            while time.monotonic() < deadline and len(recorded) < n:
                time.sleep(0.05)
        finally:
            service.requests.stop()
            thread.join(10.0)
            built.close()
    assert not thread.is_alive()
    assert len(recorded) >= 100, len(recorded)
    assert any(o.status.state == ServiceState.ACTIVE for _, o in recorded)
    assert any(o.loads is not None for _, o in recorded), "the load monitor made no record: nothing of it was compared"
    assert sum(len(i.frames) for i, _ in recorded) > len(recorded), "the step got almost no frames: nothing was compared"
    retunes = [i.retune for i, _ in recorded if i.retune is not None]
    tuned = retunes[-1].control  # the first is the parameter store's own at start
    assert tuned is not None and tuned.tilt_rate_max_deg_s == 45.0
    assert recorded[-1][1].status.state == ServiceState.STOPPED  # the whole run, from the first tick to the stop

    # the load monitor ran in its process (control.load_monitor_process): its results are in the inputs' feeds
    replayed = Driver(cfg, loads_elsewhere=cfg.control.load_monitor_process)
    differ = [k for k, (inp, out) in enumerate(recorded) if repr(replayed.step(inp)) != repr(out)]
    assert not differ, f"{len(differ)} of {len(recorded)} steps differ, the first at step {differ[0]}"
