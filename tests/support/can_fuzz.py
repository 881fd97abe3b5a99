"""Seeded hostile CAN frames in the protocol's identifier space (node << 5 | command), for the CAN fuzz tests.

The same generator feeds the vcan fuzz (``tests/vcan/test_fuzz_can.py``, separate processes) and its in-process
variant on python-can's virtual bus (``tests/integration/test_fuzz_can_virtual.py``). Every kind is a method
returning ``(arbitration_id, data, is_extended_id)``:
- ``junk``: any node (the group, the three legs, unknown nodes up to 63) and any of the 32 commands, with a
  random payload whose length is never the one the protocol gives that id, and some 29-bit ids;
- ``foreign_heartbeat``: well-formed heartbeats from nodes that are not on the vehicle;
- ``forged_feedback``: well-formed feedback for a leg with a wild length (0 mm, the 20-bit maximum, random);
  the length is a 20-bit fixed-point field, so it cannot be NaN or infinite: non-finite values go where the
  protocol has float32 fields (``forged_param_answer``);
- ``stale`` / ``replay``: a real frame heard earlier, sent again as it was or with its rolling counter changed;
- ``to_actuators``: well-formed frames in the driver's direction (targets, controls, parameter reads and writes
  with NaN/inf/huge values) with random fields, for the simulator. SimFault (command 0x1F) is the simulator's
  out-of-band test channel, not protocol traffic: only ``junk`` (wrong lengths) uses it.
"""

from __future__ import annotations

import math
import random
import struct

from tvc.protocol.codec import GROUP_NODE, MAX_NODE, Codec, Command, FirmwareState, frame_id, split_id

Frame = tuple[int, bytes, bool]
WILD_LENGTHS_MM = (0.0, 1048.575, 0.001, 150.0, 500.0)
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0)
FRAME_BITS = 135  # an 8-byte standard frame with worst-case bit stuffing (the benchmarks' figure)


def frames_per_s(load: float, bitrate: int = 1_000_000) -> float:
    """Frames per second that make ``load`` (0..1) of a bus at ``bitrate``, 8-byte frames."""
    return load * bitrate / FRAME_BITS


class CanFuzzer:
    def __init__(self, seed: int, codec: Codec, node_ids: tuple[int, int, int]) -> None:
        self.rng = random.Random(seed)
        self.codec = codec
        self.node_ids = node_ids
        self.unknown_nodes = [n for n in range(1, MAX_NODE + 1) if n not in node_ids]
        self._length = {m.frame_id: m.length for m in codec.db.messages}
        for node in range(1, MAX_NODE + 1):  # the DBC names nodes 1-3; the layout is the same for every node
            for cmd in Command:
                template = self._length.get(frame_id(1, cmd))
                if template is not None:
                    self._length.setdefault(frame_id(node, cmd), template)

    def _bytes(self, n: int) -> bytes:
        return bytes(self.rng.randrange(256) for _ in range(n))

    def junk(self) -> Frame:
        rng = self.rng
        if rng.random() < 0.05:
            return rng.randrange(1 << 29), self._bytes(rng.randrange(9)), True
        node = rng.choice([GROUP_NODE, *self.node_ids, *rng.sample(self.unknown_nodes, 3), MAX_NODE])
        aid = frame_id(node, rng.randrange(32))
        wrong = [n for n in range(9) if n != self._length.get(aid)]
        return aid, self._bytes(rng.choice(wrong)), False

    def foreign_heartbeat(self) -> Frame:
        rng = self.rng
        node = rng.choice(self.unknown_nodes)
        state = rng.choice(list(FirmwareState))
        data = bytes([int(state) | 1 << 4]) + self._bytes(7)  # protocol version 1, any flags, counter, uptime
        return frame_id(node, Command.HEARTBEAT), data, False

    def forged_feedback(self, node: int, length_mm: float | None = None) -> Frame:
        rng = self.rng
        length = rng.choice(WILD_LENGTHS_MM) if length_mm is None else length_mm
        raw = round(length / 0.001) & 0xFFFFF
        velocity = rng.randrange(1 << 16)
        force = rng.randrange(1 << 16)
        bits = raw | velocity << 20 | force << 36 | int(FirmwareState.ENABLED) << 52 | rng.randrange(16) << 60
        return frame_id(node, Command.FEEDBACK), bits.to_bytes(8, "little"), False

    def forged_param_answer(self, node: int) -> Frame:
        rng = self.rng
        value = struct.pack("<f", rng.choice(HOSTILE_FLOATS))
        return frame_id(node, Command.PARAM_ANSWER), bytes([rng.randrange(1, 13), rng.randrange(8)]) + value, False

    def stale(self, heard: Frame) -> Frame:
        """A frame heard earlier with its rolling counter (the top nibble of the last byte) changed."""
        aid, data, ext = heard
        if split_id(aid)[1] != Command.FEEDBACK or len(data) != 8:
            return heard
        last = (data[7] & 0x0F) | ((data[7] >> 4) + self.rng.randrange(1, 16)) % 16 << 4
        return aid, data[:7] + bytes([last]), ext

    def to_actuators(self) -> Frame:
        rng = self.rng
        node = rng.choice([GROUP_NODE, *self.node_ids])
        cmds = [Command.CONTROL, Command.TARGET] if node == GROUP_NODE else [*range(2, 7)]
        aid = frame_id(node, rng.choice(cmds))
        data = self._bytes(self._length[aid])
        if split_id(aid)[1] == Command.PARAM_WRITE:
            data = data[:1] + struct.pack("<f", rng.choice(HOSTILE_FLOATS))
        return aid, data, False
