"""The parameter protocol over ``tvc.control.params``: PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET.

List and read answers go to the requester only; every PARAM_SET is answered with a PARAM_VALUE to every peer (the
protocol broadcasts a change), with the value in force when the write was refused. Unknown names are counted.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

from tvc.io.mavlink.backend import Backend
from tvc.io.param_store import ParamStore


def _name(param_id: str | bytes) -> str:
    return (param_id if isinstance(param_id, str) else param_id.decode(errors="replace")).rstrip("\x00")


class Params:
    def __init__(self, backend: Backend, params: ParamStore) -> None:
        self.b = backend
        self.params = params

    def _value(self, name: str, index: int) -> None:
        value = self.params.get(name)
        self.b.mav.param_value_send(
            name.encode(),
            float(value if value is not None else math.nan),
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(self.params.names()),
            index,
        )

    def request_list(self, msg: mavlink2.MAVLink_param_request_list_message) -> None:
        if not self.b.for_me(msg):
            return
        with self.b.reply():
            for i, name in enumerate(self.params.names()):
                self._value(name, i)

    def request_read(self, msg: mavlink2.MAVLink_param_request_read_message) -> None:
        if not self.b.for_me(msg):
            return
        names = self.params.names()
        name = _name(msg.param_id)
        if 0 <= msg.param_index < len(names):
            name = names[msg.param_index]
        if name in names:
            with self.b.reply():
                self._value(name, names.index(name))
        else:
            self.b.refused("param_unknown", name=name[:16], index=msg.param_index)

    def set(self, msg: mavlink2.MAVLink_param_set_message) -> None:
        if not self.b.for_me(msg):
            return
        names = self.params.names()
        name = _name(msg.param_id)
        if name not in names:
            self.b.refused("param_unknown", name=name[:16])
            return
        ok, reason = self.params.set(name, float(msg.param_value))
        if not ok:
            self.b.refused("param_refused", event="param_refused", name=name, value=float(msg.param_value), why=reason)
        else:
            self.b.log.event("param_set", name=name, value=float(msg.param_value))
        self._value(name, names.index(name))
