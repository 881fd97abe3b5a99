"""Shared fixtures, and the vcan route (tests/support/vcan_harness.py): native, or the vcan tests run in a UML guest."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import pytest
from hypothesis import settings

from tests.support import ROOT, node, vcan_harness
from tvc.config import Config, load_config
from tvc.mechanism.kinematics import Kinematics
from tvc.mechanism.workspace import Workspace

_GUEST_SUMMARY: list[str] = []
# hypothesis keeps no example database: nothing is written into the checkout (its default is ./.hypothesis)
settings.register_profile("tvc", database=None)
settings.load_profile("tvc")


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() in ("1", "true", "yes")


@pytest.fixture(scope="session")
def cfg() -> Config:
    return load_config()


@pytest.fixture(scope="session")
def kin(cfg: Config) -> Kinematics:
    return Kinematics(cfg.geometry)


@pytest.fixture(scope="session")
def ws(cfg: Config, kin: Kinematics) -> Workspace:
    return Workspace(kin, cfg.limits)


@pytest.fixture(scope="session")
def vcan(request) -> str:
    """The name of a live vcan interface (the tests marked ``vcan`` use it)."""
    route: vcan_harness.Route | None = getattr(request.config, "_tvc_vcan_route", None)
    if route is None or route.channel is None:
        reason = route.description if route else "the vcan route was not chosen"
        if in_ci():
            pytest.fail(f"vcan tests cannot run and CI=true forbids skipping them: {reason}")
        pytest.skip(reason)
    return route.channel


@pytest.fixture(scope="session")
def node_checks() -> node.NodeChecks:
    """Node.js with Foxglove's libraries (tests/js/), installed into the cache; a clear skip, or a failure under CI."""
    checks = node.install()
    if checks.unavailable:
        if in_ci():
            pytest.fail(f"the Foxglove Node checks cannot run and CI=true forbids skipping them: {checks.unavailable}")
        pytest.skip(checks.unavailable)
    return checks


class GuestSuite(pytest.Item):
    """All vcan tests of this run, executed by pytest inside the user-mode Linux guest."""

    def __init__(self, *, nodeids: list[str], route: vcan_harness.Route, **kwargs) -> None:
        super().__init__(**kwargs)
        self.nodeids = nodeids
        self.route = route
        self.add_marker(pytest.mark.vcan)

    def runtest(self) -> None:
        venv_bin = Path(sys.executable).parent
        # PYTHONPATH too: run from a worktree (PYTHONPATH=$PWD/src:$PWD), the guest must import this checkout's
        # code, not the one the venv's editable install points at
        keep = ("CI", "HOME", "LANG", "PYTHONPATH", "PYTEST_ADDOPTS")
        env = {k: v for k, v in os.environ.items() if k.startswith(("TVC_", "HYPOTHESIS")) or k in keep}
        env.update(
            {
                "PATH": f"{venv_bin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
                vcan_harness.CHANNEL_ENV: "vcan0",
                vcan_harness.ROUTE_ENV: self.route.description,
                "PYTHONUNBUFFERED": "1",
            }
        )
        cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "--color=no", "-q", "-rfEs", *self.nodeids]
        timeout = float(os.environ.get(vcan_harness.TIMEOUT_ENV, "900"))
        res = vcan_harness.run_in_guest(self.route.uml, cmd, ROOT, env, timeout)  # type: ignore[arg-type]
        inner = re.findall(r"in ([0-9.]+)s", res.output)
        inner_s = float(inner[-1]) if inner else float("nan")
        last = [ln for ln in res.output.splitlines() if re.search(r"\d+ (passed|failed|error)", ln)]
        _GUEST_SUMMARY.append(
            f"vcan tests in the guest: {last[-1].strip(' =') if last else 'no summary'}; "
            f"guest run {res.seconds:.1f} s, of which the guest's pytest {inner_s:.1f} s"
        )
        _GUEST_SUMMARY.extend(ln.strip() for ln in res.output.splitlines() if ln.startswith("[report]"))
        log = Path("/tmp/tvc-vcan-guest.log")
        log.write_text(res.output)
        # pytrace=False: the guest's own report, not this item's frames, which say nothing
        if res.timed_out:
            pytest.fail(
                f"the guest hung and was killed after {timeout:.0f} s ({vcan_harness.TIMEOUT_ENV}); "
                f"its console is in {log}:\n{res.output[-4000:]}",
                pytrace=False,
            )
        if res.returncode != 0:
            summary = (
                res.output[res.output.rfind("short test summary info") :][:4000]
                if "short test summary info" in res.output
                else ""
            )
            pytest.fail(
                f"vcan tests in the guest exited {res.returncode} (console in {log})\n"
                f"--- the guest's summary:\n{summary}\n--- the end of its console:\n{res.output[-12000:]}",
                pytrace=False,
            )

    def reportinfo(self):
        return self.path, None, f"vcan tests in the user-mode Linux guest ({len(self.nodeids)} tests)"


def pytest_itemcollected(item):
    """The pure unit tests run beside other tests (``./test``'s first phase), as the modules marked ``parallel`` do."""
    if (ROOT / "tests" / "unit") in item.path.parents:
        item.add_marker(pytest.mark.parallel)


@pytest.hookimpl(trylast=True)  # after ``-m`` has deselected: a run without vcan tests never chooses a route
def pytest_collection_modifyitems(session, config, items):
    vcan_items = [i for i in items if i.get_closest_marker("vcan")]
    if not vcan_items:
        return
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    say = (lambda s: reporter.write_line(s)) if reporter else print
    route = vcan_harness.choose_route(log=say)
    config._tvc_vcan_route = route
    say(f"vcan route: {route.description}")
    if route.kind != "guest":
        return
    for item in vcan_items:
        items.remove(item)
    items.append(
        GuestSuite.from_parent(
            session,
            name="vcan-guest",
            nodeids=[i.nodeid for i in vcan_items],
            route=route,
            path=ROOT / "tests" / "support" / "vcan_harness.py",
        )
    )


def pytest_terminal_summary(terminalreporter):
    for line in _GUEST_SUMMARY:
        terminalreporter.write_line(line)
