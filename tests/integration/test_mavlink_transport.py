"""The device's UDP transport against hostile traffic: one datagram at a time, a bounded set of live peers, bounded
memory (over real UDP on loopback against the running service; the peer table's expiry on a real socket with
injected time)."""

import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from tests.integration.test_mavlink import Autopilot, Device, acked, discover, of
from tvc.io.mavlink.link import MAX_PEERS, PEER_TIMEOUT_S, UdpLink
from tvc.units import NS_PER_S

SIGNED_FLAG_NO_SIGNATURE = bytes.fromhex("fd0401000001011400000000019ab781")  # incompat flag "signed", 16 bytes
CLAIMS_255 = bytes.fromhex("fdff000000010114000000") + bytes(20)  # a header claiming 255 payload bytes


@pytest.fixture
def device(tmp_path):
    with Device(tmp_path) as d:
        yield d


def gimbal(d):
    return d.built.mavlink


def rss_kb():
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


def wait_for(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.001)
    return pred()


def test_a_malformed_datagram_costs_that_datagram_only(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    for bad in (SIGNED_FLAG_NO_SIGNATURE, CLAIMS_255, b"\xfd", SIGNED_FLAG_NO_SIGNATURE[:-3]):
        for _ in range(2):  # each bad datagram, then a valid command in the next one: answered every time
            ap.c.write(bad)
            ap.c.mav.command_long_send(1, 154, mav.MAV_CMD_DO_SET_SERVO, 0, 1, 1500, 0, 0, 0, 0, 0)
            got = ap.collect_until(lambda m: acked(m, mav.MAV_CMD_DO_SET_SERVO)) + ap.collect(0.02)
            assert acked(got, mav.MAV_CMD_DO_SET_SERVO) == [mav.MAV_RESULT_UNSUPPORTED], bad.hex()
    assert gimbal(device).counters["truncated_datagram"] >= 8


def test_output_goes_to_live_peers_only_and_answers_to_the_requester(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    one_byte = closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
    one_byte.bind(("127.0.0.1", 0))
    one_byte.settimeout(0.05)
    one_byte.sendto(b"\x00", ("127.0.0.1", device.port))  # not a MAVLink message: not a peer
    gcs = closing(Autopilot(device.port, system=255, component=190))  # a second peer (its heartbeat makes it one)
    ap.c.mav.param_request_list_send(1, 154)  # answered to the requester only
    listed = lambda m: len(of(m, "PARAM_VALUE")) >= 10 and len(of(m, "GIMBAL_DEVICE_ATTITUDE_STATUS")) >= 3  # noqa: E731
    got = ap.collect_until(listed, 30.0, every=ap.heartbeat, period=0.5)
    at_gcs = gcs.collect(0.3)
    reflected = 0
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        try:
            one_byte.recv(65535)
            reflected += 1
        except TimeoutError:
            pass
    assert reflected == 0  # the issue: 55 datagrams in 5 s
    assert len(of(got, "PARAM_VALUE")) >= 10 and of(at_gcs, "PARAM_VALUE") == []
    statuses = of(got, "GIMBAL_DEVICE_ATTITUDE_STATUS")
    assert len(statuses) >= 3 and {(m.target_system, m.target_component) for m in statuses} == {(0, 0)}
    assert of(gcs.collect_until(lambda m: of(m, "HEARTBEAT"), 10.0), "HEARTBEAT")  # periodic output goes to every live peer
    assert len(gimbal(device).peers()) == 2


def test_the_peer_table_is_bounded_keeps_the_talking_peers_and_expires_the_silent(closing):
    link = closing(UdpLink("udpin:127.0.0.1:0", max_peers=3, peer_timeout_s=PEER_TIMEOUT_S))
    receivers = [closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(5)]
    for r in receivers:
        r.bind(("127.0.0.1", 0))
        r.setblocking(False)
    addrs = [r.getsockname() for r in receivers]
    t = time.monotonic_ns() - int((PEER_TIMEOUT_S + 0.5) * NS_PER_S)  # `later` below is now
    for a in addrs:
        link.heard(a, t)
    assert list(link.peers) == addrs[:3] and link.counters["peers_refused"] == 2  # full: the new ones wait
    link.heard(addrs[0], t + 4 * NS_PER_S)  # the first keeps talking; the other two go silent
    later = t + int((PEER_TIMEOUT_S + 0.5) * NS_PER_S)
    link.heard(addrs[3], later)
    assert set(link.peers) == {addrs[0], addrs[3]}  # the silent expired, making room
    assert set(link.targets(later)) == {addrs[0], addrs[3]}
    link.write(b"x")
    got = []
    for r in receivers:
        try:
            got.append(r.recv(10))
        except BlockingIOError:
            got.append(None)
    assert got == [b"x", None, None, b"x", None]
    with link.replying(addrs[4]):
        link.write(b"y")
    assert receivers[4].recv(10) == b"y"


def test_memory_stays_bounded_for_50000_unknown_ids_and_2000_sources(device, closing):
    ap = closing(Autopilot(device.port))
    discover(ap)
    dev = gimbal(device)
    raw = closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))

    def unknown_ids(first, count):
        """12-byte MAVLink 2 frames, no payload, counting ids no dialect knows (no CRC check is possible)."""
        sent = 0
        for msg_id in range(first, first + count):
            raw.sendto(bytes([0xFD, 0, 0, 0, msg_id & 0xFF, 1, 1]) + msg_id.to_bytes(3, "little") + b"\x10\x79", ap_addr)
            sent += 1
            if sent % 50 == 0:  # paced (at most 100 in flight): none is lost to a full socket buffer
                target = before + sent - 50
                wait_for(lambda target=target: dev.counters["unknown_message"] >= target)
            if sent % 5000 == 0:
                ap.heartbeat()  # the autopilot keeps talking, as ArduPilot does
        before_end = before + sent
        assert wait_for(lambda: dev.counters["unknown_message"] >= before_end)

    ap_addr = ("127.0.0.1", device.port)
    before = dev.counters["unknown_message"]
    unknown_ids(1_000_000, 5_000)  # warm-up: the allocator's arenas, the first counters
    start_kb = rss_kb()
    before = dev.counters["unknown_message"]
    unknown_ids(2_000_000, 50_000)
    for i in range(2_000):  # 2,000 source addresses (127.0.x.y) and MAVLink sources, each a valid heartbeat
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((f"127.0.{1 + i // 200}.{1 + i % 200}", 0))
        m = mav.MAVLink(None, srcSystem=2 + i % 250, srcComponent=1 + i // 250)
        s.sendto(m.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(m), ap_addr)
        s.close()
        if i % 200 == 199:
            ap.heartbeat()
            time.sleep(0.02)
    time.sleep(0.5)
    grown_kb = rss_kb() - start_kb
    print(f"RSS growth for 50,000 unknown ids and 2,000 sources: {grown_kb} kB")
    assert grown_kb < 3 * 1024, f"RSS grew {grown_kb} kB"  # the issue: ~0.5 kB per id, 25 MB for 50,000
    assert len(dev.link.peers) <= MAX_PEERS and dev.counters["internal_errors"] == 0
    served = lambda m: len(of(m, "GIMBAL_DEVICE_ATTITUDE_STATUS")) >= 10  # noqa: E731
    msgs = ap.collect_until(served, 30.0, every=lambda: ap.set_attitude(4.0, -3.0))  # the autopilot, heard first, still served
    assert served(msgs)
