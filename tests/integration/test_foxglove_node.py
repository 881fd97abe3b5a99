"""Recordings of ``tvc run`` (a process) read by Foxglove's own libraries in Node (tests/js/).

@mcap/core (the reader Foxglove Studio uses) reads a finished file through its index and agrees with a
streaming read; a file of a SIGKILLed service streams; ajv validates every message against its channel's
embedded schema and every ``foxglove.*`` message against the official schema of @foxglove/schemas;
Studio's field-list rules hold for every channel's schema.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.support import ROOT
from tests.support.node import NodeChecks
from tvc.io.telemetry import TOPICS, channel_topic

RUN_S = 4.0
KILL_AFTER_S = 4.0
STATE_RATE_HZ = 20.0
EXPECTED_TOPICS = {channel_topic(t) for t in TOPICS}
OLD_SCHEMAS = ROOT / "tests" / "js" / "fixtures" / "schemas-e76c776.json"


def _tvc_run(tmp: Path, duration_s: float | None) -> subprocess.Popen:
    override = tmp / "record.toml"
    # every topic carries messages: the CAN frames recorded, the load monitor on (/tvc/loads)
    override.write_text(
        "[telemetry]\nrecord_can = true\nzenoh_enabled = false\n[mavlink]\nenabled = false\n[control]\nload_monitor = true\n"
    )
    cmd = [sys.executable, "-m", "tvc", "run", "--config", str(override), "--with-sim", "--script", "circle"]
    cmd += ["--record-dir", str(tmp / "rec")]
    if duration_s is not None:
        cmd += ["--duration-s", str(duration_s)]
    with (tmp / "tvc.log").open("w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log, cwd=tmp)


@pytest.fixture(scope="module")
def finished(tmp_path_factory, node_checks: NodeChecks) -> dict:
    tmp = tmp_path_factory.mktemp("finished")
    p = _tvc_run(tmp, RUN_S)
    assert p.wait(RUN_S + 30) == 0, (tmp / "tvc.log").read_text()[-3000:]
    (path,) = sorted((tmp / "rec").glob("*.mcap"))
    return node_checks.run("check_mcap.mjs", str(path))


@pytest.fixture(scope="module")
def killed(tmp_path_factory, node_checks: NodeChecks) -> dict:
    tmp = tmp_path_factory.mktemp("killed")
    p = _tvc_run(tmp, None)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list((tmp / "rec").glob("*.mcap")):
        time.sleep(0.05)
    assert p.poll() is None, (tmp / "tvc.log").read_text()[-3000:]
    time.sleep(KILL_AFTER_S)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    (path,) = sorted((tmp / "rec").glob("*.mcap"))
    return node_checks.run("check_mcap.mjs", str(path))


def test_finished_recording_reads_through_its_index_and_agrees_with_a_streaming_read(finished):
    ix, st = finished["indexed"], finished["streamed"]
    assert ix["error"] is None and st["error"] is None
    assert st["complete"] and st["bytesRemaining"] == 0
    stats = ix["statistics"]
    assert set(stats["channelMessageCounts"]) == EXPECTED_TOPICS == set(st["perTopic"])
    assert stats["messageCount"] == ix["messages"] == st["messages"] > 0
    assert stats["channelMessageCounts"] == ix["perTopic"] == st["perTopic"]
    assert stats["messageStartTime"] == st["messageStartTime"] and stats["messageEndTime"] == st["messageEndTime"]
    assert stats["chunkCount"] == ix["chunkIndexes"] == st["records"]["Chunk"] == st["records"]["ChunkIndex"]
    assert stats["channelCount"] == stats["schemaCount"] == len(TOPICS) and stats["metadataCount"] == 1
    assert ix["outOfOrder"] == 0 and ix["library"] == "tvc"
    span_s = (stats["messageEndTime"] - stats["messageStartTime"]) / 1e9
    assert RUN_S - 3.0 < span_s < RUN_S + 3.0  # the run's, from its first message to its stop
    # the state sample at its rate on the loop's clock (generously here: 1 % in virtual time,
    # tests/unit/test_telemetry_schemas.py), events and setpoints
    assert stats["channelMessageCounts"]["/tvc/state"] / span_s == pytest.approx(STATE_RATE_HZ, rel=0.2)
    assert stats["channelMessageCounts"]["/tvc/events"] >= 3  # at least waiting → enabling → active
    # the script's thread plays at 50 Hz at most: each setpoint once, none made up
    assert 0 < stats["channelMessageCounts"]["/tvc/setpoints"] / span_s <= 50 * 1.1
    assert stats["channelMessageCounts"]["/tvc/can"] > stats["channelMessageCounts"]["/tvc/state"] * 10


def test_killed_recording_streams_up_to_its_last_flush(killed):
    ix, st = killed["indexed"], killed["streamed"]
    assert ix["error"] and "magic" in ix["error"].lower(), ix["error"]  # no footer: the indexed reader refuses
    assert st["error"] is None and not st["complete"]  # the stream stops short of the end magic, without a bad record
    assert "Footer" not in st["records"] and "DataEnd" not in st["records"]
    span_s = (st["messageEndTime"] - st["messageStartTime"]) / 1e9
    assert span_s >= KILL_AFTER_S - 3.0  # about a second (two flushes) lost; generously here
    assert st["perTopic"]["/tvc/state"] >= 0.8 * STATE_RATE_HZ * span_s
    assert set(st["perTopic"]) == EXPECTED_TOPICS


@pytest.mark.parametrize("which", ["finished", "killed"])
def test_every_message_validates_against_its_channels_embedded_schema(which, request):
    result = request.getfixturevalue(which)
    bad = {
        t: (c["invalid"], c["unparsable"], c["errors"])
        for t, c in result["channels"].items()
        if c["invalid"] or c["unparsable"] or c["errors"]
    }
    assert bad == {}
    counts = {t: c["messages"] for t, c in result["channels"].items()}
    assert all(n > 0 for n in counts.values()), counts
    assert sum(counts.values()) == result["streamed"]["messages"]
    assert all(c["messageEncoding"] == "json" and c["schemaEncoding"] == "jsonschema" for c in result["channels"].values())


@pytest.mark.parametrize("which", ["finished", "killed"])
def test_every_foxglove_message_validates_against_the_official_schema(which, request):
    channels = request.getfixturevalue(which)["channels"]
    foxglove = {t: c for t, c in channels.items() if c["schemaName"].startswith("foxglove.")}
    assert "/tf" in foxglove
    assert {t: c["official"] for t, c in foxglove.items()} == {t: c["schemaName"] for t, c in foxglove.items()}
    assert {t: (c["officialInvalid"], c["officialErrors"]) for t, c in foxglove.items()} == {t: (0, []) for t in foxglove}
    assert all(c["messages"] > 0 for c in foxglove.values())


def test_every_channels_schema_passes_studios_field_list_rules(finished):
    problems = {t: c["fieldListProblems"] for t, c in finished["channels"].items()}
    assert set(problems) == EXPECTED_TOPICS
    unreadable = {t: p for t, p in problems.items() if p}
    assert not unreadable, "Studio drops these topics:\n" + "\n".join(f"{t}: {'; '.join(p)}" for t, p in unreadable.items())


def test_the_field_list_rules_accept_every_official_schema_and_find_the_known_defects(node_checks: NodeChecks):
    """The rules are not looser than Studio (the schemas of commit e76c776 fail exactly as Studio failed them,
    issue 13) nor stricter (every official Foxglove schema passes)."""
    out = node_checks.run("check_schemas.mjs", "--official", stdin=OLD_SCHEMAS.read_text())
    assert len(out["official"]) >= 40 and {k: v for k, v in out["official"].items() if v} == {}
    assert out["problems"] == {
        "/tvc/state": [
            'faults[].leg: one string type expected, found ["integer","null"]',
            'setpoint: one string type expected, found ["object","null"]',
            'limited: one string type expected, found ["object","null"]',
            'correction_deg: one string type expected, found ["array","null"]',
            'estimate: one string type expected, found ["object","null"]',
            'legs_target_mm: one string type expected, found ["array","null"]',
            'legs_measured_mm[]: one string item type expected, found ["number","null"]',
            'forces_n[]: one string item type expected, found ["number","null"]',
            'actuators: array without "items"',
            'heartbeats: array without "items"',
            'counters: object without "properties"',
            'loop: object without "properties"',
            'rejected: object without "properties"',
            'telemetry: object without "properties"',
            'io: object without "properties"',
        ],
        "/tvc/events": [
            'leg: one string type expected, found ["integer","null"]',
            'origin: one string type expected, found ["string","null"]',
            'faults: array without "items"',
        ],
        "/tvc/setpoints": [],
        "/tvc/legs": ['target_mm: one string type expected, found ["array","null"]', 'stroke_mm: array without "items"'],
        "/tvc/can": [],
        "/tf": [],
    }


def _pytest_without_node(ci: bool) -> subprocess.CompletedProcess:
    """This file's quickest test in a pytest whose PATH has no node (only the virtual environment's bin)."""
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["PATH"] = str(Path(sys.executable).parent)
    if ci:
        env["CI"] = "true"
    quickest = test_the_field_list_rules_accept_every_official_schema_and_find_the_known_defects
    test = f"{Path(__file__).relative_to(ROOT)}::{quickest.__name__}"
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider", test],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_without_node_the_checks_are_skipped_with_the_reason():
    r = _pytest_without_node(ci=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 skipped" in r.stdout and "node and npm not on PATH" in r.stdout.split("SKIPPED")[1]


def test_without_node_ci_fails_instead_of_skipping():
    r = _pytest_without_node(ci=True)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "CI=true forbids skipping them" in r.stdout and "node and npm not on PATH" in r.stdout and "1 error" in r.stdout
