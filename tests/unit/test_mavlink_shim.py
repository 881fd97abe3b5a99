"""The pymavlink internals ``tvc.io.mavlink.shim`` reaches into, against the pinned pymavlink: any of these failing
means pymavlink changed under the shim (update the shim and the pin together)."""

import importlib.metadata
import inspect
import socket

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from tvc.io.mavlink import shim

pytestmark = pytest.mark.parallel
KEY = bytes(range(32))


def heartbeat(sender, **kw):
    return bytes(sender.heartbeat_encode(mav.MAV_TYPE_SUBMARINE, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0).pack(sender, **kw))


def test_the_pinned_version():
    assert importlib.metadata.version("pymavlink") == shim.PINNED_VERSION


def test_the_parser_state_the_shim_resets():
    p = mav.MAVLink(None)
    assert p.buf == bytearray() and p.buf_index == 0 and p.have_prefix_error is False
    assert p.expected_length == mav.HEADER_LEN_V1 + 2
    assert list(inspect.signature(mav.MAVLink.parse_char).parameters) == ["self", "c"]
    assert list(inspect.signature(mav.MAVLink.check_signature).parameters) == ["self", "msgbuf", "srcSystem", "srcComponent"]


def test_a_datagram_is_parsed_from_a_clean_state_and_its_messages_bounded():
    sender = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    one = heartbeat(sender)
    p = shim.protocol(None, 1, 154)
    msgs, leftover, bounded = p.parse_datagram(one * 3, 2)  # parse_char(b"") yields the next buffered message
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] * 2 and leftover == len(one) and bounded
    msgs, leftover, bounded = p.parse_datagram(one[:-3], 8)  # cut short: nothing carries over ...
    assert msgs == [] and leftover == len(one) - 3 and not bounded
    msgs, leftover, bounded = p.parse_datagram(one, 8)  # ... so the next datagram parses whole
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and leftover == 0 and not bounded
    assert (p.buf, p.buf_index, p.expected_length) == (bytearray(), 0, mav.HEADER_LEN_V1 + 2)
    bad = p.parse_datagram(b"\x01\x02\x03" + one, 8)[0]
    assert bad[0].get_type() == "BAD_DATA" and shim.bad_data_reason(bad[0]) == "Bad prefix"
    assert isinstance(bad[0], mav.MAVLink_bad_data) and bad[1].get_type() == "HEARTBEAT"


def test_signing_fields_and_the_signature_checked_before_the_timestamp():
    fields = vars(mav.MAVLinkSigning())
    for name in ("secret_key", "timestamp", "link_id", "sign_outgoing", "allow_unsigned_callback", "stream_timestamps"):
        assert name in fields
    assert {"reject_count", "goodsig_count"} <= set(fields)
    device = shim.protocol(None, 1, 154)
    shim.setup_signing(device, KEY, lambda msg_id: False, 1_000)
    assert shim.signing_state(device) == (True, 1_000, 0, 0)
    peer = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    peer.signing.secret_key, peer.signing.sign_outgoing, peer.signing.timestamp = KEY, True, 2_000
    forger = mav.MAVLink(None, srcSystem=1, srcComponent=1)  # the peer's stream, a wrong key, a future timestamp
    forger.signing.secret_key, forger.signing.sign_outgoing, forger.signing.timestamp = bytes(32), True, 10**9
    assert device.parse_datagram(heartbeat(forger), 8)[0][0].get_type() == "BAD_DATA"
    got = device.parse_datagram(heartbeat(peer), 8)[0]
    assert got[0].get_type() == "HEARTBEAT" and got[0].get_signed()  # not locked out by the forged timestamp
    on, timestamp, rejected, good = shim.signing_state(device)
    assert on and timestamp >= 2_000 and rejected == 1 and good == 1


def test_the_connection_speaks_mavlink2_from_the_first_byte():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    conn = shim.mavlink2_connection(f"udpout:127.0.0.1:{s.getsockname()[1]}", 1, 1)
    try:
        assert isinstance(conn, mavutil.mavfile) and isinstance(conn.mav, shim.Protocol)
        assert conn.WIRE_PROTOCOL_VERSION == "2.0" and conn.first_byte is False
        plain = mavutil.mavlink_connection(f"udpout:127.0.0.1:{s.getsockname()[1]}")
        assert plain.first_byte is True  # the auto-switch the shim turns off
        plain.close()
        conn.mav.heartbeat_send(mav.MAV_TYPE_GIMBAL, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert s.recv(512)[0] == mav.PROTOCOL_MARKER_V2
    finally:
        conn.close()
        s.close()
