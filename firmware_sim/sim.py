"""Three actuator firmwares on one plant, speaking the DBC protocol. Pure: frames in, frames out, time as an argument."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_sim.firmware import ActuatorFirmware
from firmware_sim.plant import ExtraLoads, Plant
from tvc.config import Config
from tvc.protocol.codec import GROUP_NODE, Codec, CodecError, FaultMode, Feedback, split_id
from tvc.units import NS_PER_S


@dataclass(frozen=True)
class Frame:
    """A CAN frame as the simulator sees it (no python-can here)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_error_frame: bool = False
    timestamp_ns: int = 0


class Simulator:
    def __init__(
        self, cfg: Config, codec: Codec | None = None, node_ids: tuple[int, int, int] | None = None, start_ns: int = 0
    ) -> None:
        self.cfg = cfg
        self.codec = codec or Codec.from_file()
        self.plant = Plant(cfg)
        self.rng = np.random.default_rng(cfg.sim.seed)
        ids = node_ids or cfg.can.node_ids
        self.nodes = [ActuatorFirmware(cfg, i, n, self.rng, start_ns) for i, n in enumerate(ids)]
        self.by_node = {fw.node: fw for fw in self.nodes}
        self.step_ns = round(NS_PER_S / cfg.sim.physics_rate_hz)
        self.now_ns = start_ns
        self.inbox: list[Frame] = []
        self.foreign_frames = 0
        self.error_frames = 0
        for fw, L in zip(self.nodes, self.plant.legs_mm):
            fw.sense(start_ns, float(L), 0.0)

    def inject(self, node: int, mode: FaultMode, value: float = 0.0) -> None:
        """Fault injection from the host side (what a SimFault frame does, without the bus)."""
        self.by_node[node].inject(mode, value, self.now_ns)

    def set_thrust(self, thrust_n: float) -> None:
        """The propeller's thrust, host side (a simulator input; no frame carries it yet)."""
        self.plant.set_thrust(thrust_n)

    def set_extra_loads(self, extra: ExtraLoads) -> None:
        """A lateral load at the duct and friction on the legs, host side (``ExtraLoads()``: none)."""
        self.plant.set_extra_loads(extra)

    def receive(self, frame: Frame) -> None:
        self.inbox.append(frame)

    def _dispatch(self, frame: Frame) -> None:
        if frame.is_error_frame:
            self.error_frames += 1
            return
        node, _ = split_id(frame.arbitration_id)
        targets = self.nodes if node == GROUP_NODE else [self.by_node[node]] if node in self.by_node else []
        if not targets or frame.is_extended_id:
            self.foreign_frames += 1
            return
        try:
            msg = self.codec.decode(frame.arbitration_id, frame.data, frame.is_extended_id)
        except CodecError as exc:
            for fw in targets:
                fw.bad_frame(exc.reason)
            return
        holding = self.plant.holding_forces_n()
        for fw in targets:
            fw.handle(msg, self.now_ns, float(holding[fw.leg]))

    def advance(self, until_ns: int) -> list[Frame]:
        """Run physics steps up to ``until_ns``; the frames the actuators sent, stamped with their time."""
        out: list[Frame] = []
        while self.now_ns + self.step_ns <= until_ns:
            out.extend(self.step())
        return out

    def step(self) -> list[Frame]:
        inbox, self.inbox = self.inbox, []
        for frame in inbox:
            self._dispatch(frame)
        dt_s = self.step_ns / NS_PER_S
        plant = self.plant
        velocities = plant.leg_velocities_list_mms()
        now = self.now_ns
        plant.step([fw.command(now, velocities[fw.leg], dt_s) for fw in self.nodes])
        self.now_ns = now = now + self.step_ns
        legs_m, forces, ends = plant._legs_m, plant._forces, plant.at_end_stop
        velocities = plant.leg_velocities_list_mms()
        out: list[Frame] = []
        for fw in self.nodes:
            leg = fw.leg
            fw.sense(now, legs_m[leg] / 1e-3, dt_s)
            for msg in fw.outgoing(now, velocities[leg], forces[leg], ends[leg]):
                arbitration_id, data = self.codec.encode(msg)
                p = fw.faults.corrupt_probability
                if p > 0.0 and self.rng.random() < p:
                    data = self._corrupt(msg, data)
                out.append(Frame(arbitration_id, data, timestamp_ns=now))
        return out

    def _corrupt(self, msg: object, data: bytes) -> bytes:
        """A damaged frame: truncated, or a feedback whose counter does not match any command."""
        if isinstance(msg, Feedback) and self.rng.random() < 0.5:
            return data[:7] + bytes([(data[7] & 0x0F) | (((data[7] >> 4) + 7) & 0x0F) << 4])
        return data[: max(0, len(data) - 1 - int(self.rng.integers(0, 3)))]
