"""The vcan harness's own failure paths: no route (skipped with the reason, or failed under CI=true), a hung guest."""

import os
import subprocess
import sys
import time

import pytest

from tests.support import ROOT, vcan_harness

REASON = "no CAN here: this reason is the test's own"


NODE = "tests/vcan/test_vcan.py::test_kernel_side_filters"


def pytest_on_a_machine_without_any_route(ci: bool) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("CI", vcan_harness.CHANNEL_ENV)}
    env[vcan_harness.UNAVAILABLE_ENV] = REASON
    if ci:
        env["CI"] = "true"
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", NODE],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_without_a_route_the_vcan_tests_are_skipped_with_the_reason():
    r = pytest_on_a_machine_without_any_route(ci=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"vcan route: {REASON}" in r.stdout and "1 skipped" in r.stdout and "SKIPPED [1] tests/vcan/test_vcan.py" in r.stdout
    assert REASON in r.stdout.split("SKIPPED")[1]


def test_without_a_route_ci_fails_instead_of_skipping():
    r = pytest_on_a_machine_without_any_route(ci=True)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "CI=true forbids skipping them" in r.stdout and REASON in r.stdout and "1 error" in r.stdout


def test_a_guest_that_hangs_is_killed_after_its_timeout():
    route = vcan_harness.choose_route(log=lambda s: None)
    if route.kind != "guest":
        if os.environ.get("CI", "").lower() in ("1", "true", "yes") and route.kind == "unavailable":
            pytest.fail(f"the guest route is needed here: {route.description}")
        pytest.skip(f"this machine takes the {route.kind} route: no guest to hang")
    t0 = time.monotonic()
    res = vcan_harness.run_in_guest(route.uml, ["sleep", "600"], ROOT, {"PATH": "/usr/bin:/bin"}, 8.0)
    took_s = time.monotonic() - t0
    assert res.timed_out and res.returncode != 0
    assert 8.0 <= took_s < 20.0  # killed at the timeout, not when the command would have ended
