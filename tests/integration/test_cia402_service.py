"""`tvc run --with-sim --protocol cia402` built in this process (real time, python-can's virtual bus): the drives
boot over SDO, the service goes active and flies the circle, and stops cleanly; a drive of another vendor stops
the start with the boot's error. Lifecycle only: the precision is proven in virtual time (test_cia402.py)."""

from __future__ import annotations

import json
import time

import pytest

from firmware_sim.cli import main as sim_main
from tests.support.rig import RunningService
from tvc.config import load_config
from tvc.control.status import ServiceState
from tvc.io.cia402_boot import BootError
from tvc.service.app import build

# the simulated drives answer SDOs from a thread of this process: on a host whose cores are busy elsewhere an answer
# can take longer than a real drive's few ms (the default timeout, 0.3 s, is for the vehicle's bus); 5 s is the
# generous wall-time bound of a real-time test, not a figure
OVERRIDES = {
    "actuators": {"protocol": "cia402", "cia402": {"sdo_timeout_s": 5.0}},
    "mavlink": {"enabled": False},
    "telemetry": {"zenoh_enabled": False},
}


def test_the_service_boots_the_drives_and_flies_the_circle(tmp_path):
    with RunningService(tmp_path, json.loads(json.dumps(OVERRIDES)), script_name="circle") as rs:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and rs.service.core.state != ServiceState.ACTIVE:
            time.sleep(0.05)
        assert rs.service.core.state == ServiceState.ACTIVE
        time.sleep(1.0)
        status = rs.service.status()
        assert status is not None and status.estimate is not None
    events = [json.loads(line) for line in (tmp_path / "tvc.log").read_text().splitlines()]
    booted = [e for e in events if e["event"] == "cia402_booted"]
    assert [e["node"] for e in booted] == [1, 2, 3] and all(e["vendor_id"] == "0x00000C1A" for e in booted)
    assert any(e["event"] == "cia402_boot_done" and e["mode"] == "csp" for e in events)
    assert rs.service.core.state == ServiceState.STOPPED


def test_a_drive_of_another_vendor_stops_the_start_with_the_boot_error(tmp_path):
    over = json.loads(json.dumps(OVERRIDES))
    over["actuators"]["cia402"].update(vendor_id=0x1234, boot_retries=0)
    over["telemetry"].update(record=False)
    over["mavlink"]["state_dir"] = str(tmp_path)
    with pytest.raises(BootError, match=r"node 1, 0x1018:01: vendor id 0x00000C1A, configured 0x00001234"):
        build(load_config(overrides=over), with_sim=True)


@pytest.mark.parallel
def test_the_following_error_fault_needs_the_cia402_drives(capsys):
    assert sim_main(["--interface", "virtual", "--channel", "x", "--fault", "2:following_error"]) == 2
    assert "needs --protocol cia402" in capsys.readouterr().err
    assert sim_main(["--protocol", "cia402", "--offline"]) == 2
    assert "no CiA 402 form" in capsys.readouterr().err
