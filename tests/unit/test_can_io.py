"""``FrameIO``'s own send paths against python-can's: the SocketCAN frame it packs, the virtual bus's delivery."""

from __future__ import annotations

import uuid

import can
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame

from tvc.io.can_io import FrameIO, can_frame

pytestmark = pytest.mark.parallel

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc", "data", "is_fd", "is_rx", "channel")


def test_the_packed_frame_is_the_one_python_can_builds():
    for arbitration_id in (0x000, 0x021, 0x123, 0x7FF):
        for n in range(9):
            data = bytes(range(1, n + 1))
            msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
            assert can_frame(arbitration_id, data) == build_can_frame(msg), (arbitration_id, n)


def _fields(msg: can.Message) -> tuple:
    return tuple(getattr(msg, f) for f in FIELDS)


def test_a_virtual_send_delivers_what_python_cans_own_send_delivers_to_every_peer_but_the_sender():
    channel = f"frame-io-{uuid.uuid4().hex[:8]}"
    sender, ours, theirs, peer = (can.Bus(interface="virtual", channel=channel) for _ in range(4))
    try:
        io = FrameIO(ours)
        msg = can.Message(arbitration_id=0x21, data=b"\x01\x02\x03", is_extended_id=False)
        sender.send(msg)  # python-can's: a deepcopy for each peer
        expected = [_fields(b.recv(1.0)) for b in (ours, theirs, peer)]
        io.send(msg)
        io.send_frame(0x21, b"\x01\x02\x03")
        for _ in range(2):
            got = [_fields(b.recv(1.0)) for b in (sender, theirs, peer)]
            assert got == [expected[0], expected[1], expected[2]]
        assert io.recv_nowait() is None  # not to itself (receive_own_messages is off)
        assert sender.recv(0.0) is None and theirs.recv(0.0) is None
        sender.send(msg)
        assert _fields(io.recv_nowait()) == expected[0] and io.recv_nowait() is None  # as python-can's recv gives it
    finally:
        for b in (sender, ours, theirs, peer):
            b.shutdown()


def test_a_virtual_send_to_a_full_peer_or_from_a_closed_bus_fails_as_python_cans_does():
    channel = f"frame-io-{uuid.uuid4().hex[:8]}"
    ours = can.Bus(interface="virtual", channel=channel)
    full = can.Bus(interface="virtual", channel=channel, rx_queue_size=1)
    try:
        io = FrameIO(ours)
        io.send_frame(0x21, b"\x01")
        with pytest.raises(can.CanOperationError, match="one or more recipients"):
            io.send_frame(0x21, b"\x02")
        assert full.recv(0.0).data == bytearray(b"\x01")
        ours.shutdown()
        with pytest.raises(can.CanOperationError, match="closed bus"):
            io.send_frame(0x21, b"\x03")
        with pytest.raises(can.CanOperationError, match="closed bus"):
            io.recv_nowait()
    finally:
        full.shutdown()
        ours.shutdown()
