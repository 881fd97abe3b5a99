"""COMMAND_LONG and COMMAND_INT alike: the same commands, params and ACKs (param1 is a float in both).

- MAV_CMD_REQUEST_MESSAGE(GIMBAL_DEVICE_INFORMATION) → COMMAND_ACK ACCEPTED + the message, to the requester;
  another message id → UNSUPPORTED; param1 not a whole 24-bit id → DENIED.
- MAV_CMD_DO_FLIGHTTERMINATION: param1 > 0.5 → e-stop, exactly 0 → clear, any other value → DENIED.
- every other command → UNSUPPORTED.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeAlias

from pymavlink.dialects.v20 import common as mavlink2

from tvc.io.mavlink.backend import Backend, finite

GIMBAL_DEVICE_INFORMATION: int = mavlink2.MAVLINK_MSG_ID_GIMBAL_DEVICE_INFORMATION
_MESSAGE_ID_END = 1 << 24  # MAVLink 2 message ids have 24 bits

Command: TypeAlias = mavlink2.MAVLink_command_long_message | mavlink2.MAVLink_command_int_message


class Commands:
    def __init__(
        self,
        backend: Backend,
        information: Callable[[], None],
        on_estop: Callable[[], None],
        on_clear: Callable[[], None],
    ) -> None:
        self.b = backend
        self.information = information
        self.on_estop = on_estop
        self.on_clear = on_clear

    def _ack(self, msg: Command, result: int) -> None:
        with self.b.reply():
            self.b.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def handle(self, msg: Command) -> None:
        if not self.b.for_me(msg):
            return
        p1 = float(msg.param1)
        if msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            # param1 is a message id: a whole number of 24 bits, else the request is invalid (DENIED)
            if not (finite(p1) and p1 == math.floor(p1) and 0 <= p1 < _MESSAGE_ID_END):
                self.b.refused("request_message_invalid", param1=p1)
                self._ack(msg, mavlink2.MAV_RESULT_DENIED)
            elif int(p1) == GIMBAL_DEVICE_INFORMATION:
                self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED)
                with self.b.reply():
                    self.information()
            else:
                self.b.refused("request_message_unsupported", param1=p1)
                self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED)
        elif msg.command == mavlink2.MAV_CMD_DO_FLIGHTTERMINATION:
            # MAVLink: "Flight termination activated if > 0.5"; only an exact 0 clears; anything else is ambiguous
            if finite(p1) and p1 > 0.5:
                self.on_estop()
                self.b.log.event("estop_requested", origin="mavlink", system=msg.get_srcSystem())
                self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED)
            elif p1 == 0.0:
                self.on_clear()
                self.b.log.event("clear_requested", origin="mavlink", system=msg.get_srcSystem())
                self._ack(msg, mavlink2.MAV_RESULT_ACCEPTED)
            else:
                self.b.refused("flight_termination_ambiguous", param1=p1)
                self._ack(msg, mavlink2.MAV_RESULT_DENIED)
        else:
            self.b.refused("unsupported_command", command=msg.command)
            self._ack(msg, mavlink2.MAV_RESULT_UNSUPPORTED)
