"""The kernel CAN stack is real: separate processes, kernel-side filters, can-utils, a flood."""

import subprocess
import sys
import textwrap
import time

import can
import pytest

pytestmark = pytest.mark.vcan

ECHO = textwrap.dedent("""
    import sys, can
    bus = can.Bus(interface="socketcan", channel=sys.argv[1])
    print("ready", flush=True)
    n = 0
    while n < int(sys.argv[2]):
        m = bus.recv(timeout=10)
        if m is None:
            break
        if m.arbitration_id == 0x100:
            bus.send(can.Message(arbitration_id=0x101, data=m.data, is_extended_id=False))
            n += 1
    bus.shutdown()
""")


def test_two_processes_exchange_frames(vcan):
    with subprocess.Popen([sys.executable, "-c", ECHO, vcan, "200"], stdout=subprocess.PIPE, text=True) as p:
        assert p.stdout.readline().strip() == "ready"
        with can.Bus(interface="socketcan", channel=vcan, can_filters=[{"can_id": 0x101, "can_mask": 0x7FF}]) as bus:
            got = []
            for k in range(200):
                bus.send(can.Message(arbitration_id=0x100, data=k.to_bytes(2, "little"), is_extended_id=False))
                m = bus.recv(timeout=5)
                assert m is not None, f"no echo for frame {k}"
                got.append(int.from_bytes(m.data, "little"))
        assert got == list(range(200))
        assert p.wait(10) == 0


def test_kernel_side_filters(vcan):
    with (
        can.Bus(interface="socketcan", channel=vcan, can_filters=[{"can_id": 0x200, "can_mask": 0x7F0}]) as rx,
        can.Bus(interface="socketcan", channel=vcan) as tx,
    ):
        for aid in range(0x1F0, 0x220):
            tx.send(can.Message(arbitration_id=aid, data=b"\x01", is_extended_id=False))
        seen = []
        while (m := rx.recv(timeout=0.5)) is not None:
            seen.append(m.arbitration_id)
    assert seen == list(range(0x200, 0x210))


def test_candump_sees_the_traffic(vcan):
    """Two frames, one from cansend and one from python-can, sent again until candump (listening for those two
    ids, through kernel filters) has heard two frames and exits."""
    dump = subprocess.Popen(["candump", "-L", "-n", "2", f"{vcan},123:7FF,456:7FF"], stdout=subprocess.PIPE, text=True)
    try:
        with can.Bus(interface="socketcan", channel=vcan) as tx:
            end = time.monotonic() + 30
            while dump.poll() is None and time.monotonic() < end:
                subprocess.run(["cansend", vcan, "123#DEADBEEF"], check=True)
                tx.send(can.Message(arbitration_id=0x456, data=b"\x01\x02", is_extended_id=False))
                time.sleep(0.1)
    finally:
        if dump.poll() is None:
            dump.terminate()
    out = dump.communicate(timeout=5)[0]
    assert f"{vcan} 123#DEADBEEF" in out
    assert f"{vcan} 456#0102" in out


def test_a_cangen_flood_does_not_lose_the_frames_we_filter_for(vcan, capsys):
    """cangen floods the bus; a receiver with a kernel filter still gets every frame of ours."""
    flood = subprocess.Popen(["cangen", vcan, "-g", "0", "-I", "7A0", "-L", "8", "-n", "20000"])
    sent = 2000
    with (
        can.Bus(interface="socketcan", channel=vcan, can_filters=[{"can_id": 0x555, "can_mask": 0x7FF}]) as rx,
        can.Bus(interface="socketcan", channel=vcan) as tx,
        can.Bus(interface="socketcan", channel=vcan) as unfiltered,
    ):
        got = 0
        t0 = time.monotonic()
        for k in range(sent):
            while True:
                try:
                    tx.send(can.Message(arbitration_id=0x555, data=k.to_bytes(4, "little"), is_extended_id=False))
                    break
                except can.CanOperationError:  # ENOBUFS while cangen fills the queue
                    time.sleep(0.0005)
            while rx.recv(timeout=0) is not None:
                got += 1
        while rx.recv(timeout=0.5) is not None:
            got += 1
        seconds = time.monotonic() - t0
        flood.wait(30)
        total = 0
        while unfiltered.recv(timeout=0.2) is not None:
            total += 1
    assert got == sent
    with capsys.disabled():
        print(
            f"\n[report] flood: {sent} filtered frames all received in {seconds:.2f} s; an unfiltered, unread socket "
            f"kept {total} of about {20000 + sent} frames (the rest overflowed its receive buffer)"
        )
