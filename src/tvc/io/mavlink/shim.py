"""Every reach into pymavlink's internals, in one place (pinned: pymavlink 2.4.50; tests/unit/test_mavlink_shim.py
fails when one of them changes).

- The parser's state (``buf``, ``buf_index``, ``expected_length``, ``have_prefix_error``): reset before and after
  each UDP datagram, so nothing carries over from one datagram to the next; ``parse_char(b"")`` pulls one more
  message out of what is buffered, so a datagram's messages can be bounded.
- ``check_signature``: the signature is checked before a stream's timestamp is recorded.
- ``MAVLinkSigning``'s fields (as ``mavfile.setup_signing`` sets them) and its counters.
- ``mavfile``'s dialect switch (``mav``, ``WIRE_PROTOCOL_VERSION``, ``first_byte``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import TypeAlias

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

Message: TypeAlias = mavlink2.MAVLink_message
PINNED_VERSION = "2.4.50"


class Protocol(mavlink2.MAVLink):
    """pymavlink's protocol object, with the signature checked before a stream's timestamp is recorded.

    pymavlink records the timestamp first, so a frame with a wrong key that claims a real peer's stream and
    a future timestamp would make that peer's valid frames look like replays. Here a bad signature changes
    nothing.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        h = hashlib.new("sha256")
        h.update(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return bool(super().check_signature(msgbuf, srcSystem, srcComponent))

    def parse_datagram(self, data: bytes, max_messages: int) -> tuple[list[Message], int, bool]:
        """At most ``max_messages`` messages of one datagram, parsed from a clean state; how many bytes were left
        unparsed, and whether the bound left them (else they are a frame cut short). Nothing carries over."""
        self.reset_parser()
        msgs: list[Message] = []
        m = self.parse_char(data)
        while m is not None:
            msgs.append(m)
            if len(msgs) >= max_messages:
                break
            m = self.parse_char(b"")
        leftover = self.buf_len()
        self.reset_parser()
        return msgs, leftover, leftover > 0 and len(msgs) >= max_messages

    def parse_stream(self, data: bytes) -> list[Message]:
        """The messages completed by the next bytes of a stream (the parser keeps its state between reads)."""
        return self.parse_buffer(data) or []

    def reset_parser(self) -> None:
        self.buf = bytearray()
        self.buf_index = 0
        self.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.have_prefix_error = False


def protocol(file: object, system_id: int, component_id: int) -> Protocol:
    """A MAVLink 2 protocol object writing to ``file``; bad bytes become BAD_DATA messages, not exceptions."""
    mav = Protocol(file, srcSystem=system_id, srcComponent=component_id)
    mav.robust_parsing = True
    return mav


def setup_signing(mav: Protocol, key: bytes, allow_unsigned: Callable[[int], bool], timestamp: int) -> None:
    """As ``mavfile.setup_signing`` does it, on the protocol object; ``allow_unsigned(msg_id)``."""
    signing = mav.signing
    signing.secret_key = key
    signing.sign_outgoing = True
    signing.allow_unsigned_callback = lambda _mav, msg_id: allow_unsigned(msg_id)
    signing.link_id = 0
    signing.timestamp = timestamp


def signing_state(mav: Protocol) -> tuple[bool, int, int, int]:
    """(signing on, the timestamp the next frame is sent with, frames rejected, frames with a good signature)."""
    s = mav.signing
    return bool(s.secret_key), int(s.timestamp), int(s.reject_count), int(s.goodsig_count)


def bad_data_reason(msg: Message) -> str:
    """Why pymavlink made a BAD_DATA message ("" for any other message)."""
    return str(getattr(msg, "reason", ""))


def mavlink2_connection(url: str, system_id: int, component_id: int) -> mavutil.mavfile:
    """A pymavlink connection that speaks MAVLink 2 from the first byte, without touching os.environ.

    pymavlink's default dialect is MAVLink 1; its auto-switch on the first v2 frame sets MAVLINK20 for the
    whole process and replaces ``conn.mav`` (losing any signing setup). So the v2 protocol object is put in
    place here and the auto-switch is turned off.
    """
    conn = mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)
    conn.mav = protocol(conn, system_id, component_id)
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    conn.first_byte = False
    return conn


def stream_connection(url: str, system_id: int, component_id: int) -> mavutil.mavfile:
    """tcp or serial through pymavlink's ``mavfile``, used for its bytes only (``recv``, ``write``, ``select``)."""
    return mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id)
