"""The frontend: the thruster as a MAVLink Gimbal Protocol v2 gimbal device, wiring the parts of this package.

Like ArduPilot's AP_Mount frontend it owns the thread and the schedule and hands each message to the part whose
job it is (``attitude_in``, ``commands``, ``params``); the parts share a ``Backend``. The control loop never
waits for it. A cycle:

1. **Output first**: HEARTBEAT (``heartbeat_rate_hz``), GIMBAL_DEVICE_ATTITUDE_STATUS (``TVC_ATT_HZ``), the
   STATUSTEXT policy and the signing timestamp, whichever is due; none waits for input.
2. **Bounded input**: at most ``MAX_DATAGRAMS_PER_CYCLE`` datagrams (reads, on a stream) and about
   ``MAX_MESSAGES_PER_CYCLE`` messages; a datagram's messages beyond ``MAX_MESSAGES_PER_DATAGRAM`` are dropped.
   What is not read stays in the socket's buffer for the next cycle; what overflows it the kernel drops.
   Counted: ``flood_cycles`` (the bound was hit: the next cycle starts at once, after yielding the interpreter),
   ``datagram_cut`` (messages dropped from one datagram), ``kernel_dropped`` (UDP: the socket's overflow),
   ``messages`` (handled). While the bound is hit no peer expires (``UdpLink.hold_peers``).
3. With nothing left to read, block on the link until the next due send (at most ``MAX_WAIT_S``): the thread
   wakes for a datagram or a due send only, not at a polling rate.

The thread calls ``_beat`` once a cycle; an exception it catches and survives (a receive, parse, handler or
send job that raised) is counted (``internal_errors``, ``receive_errors``, ``send_errors``), logged rate-limited
and passed to ``_note_error``. Refused input of any kind is counted by reason and logged through
``EventLog.limited`` (the first at once, then one record per reason every 10 s with the count).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from tvc.config import Config
from tvc.control.status import TickStatus
from tvc.io.log import EventLog
from tvc.io.mailbox import SetpointMailbox
from tvc.io.mavlink import shim
from tvc.io.mavlink.attitude_in import AttitudeIn, VehicleState
from tvc.io.mavlink.attitude_out import AttitudeOut
from tvc.io.mavlink.backend import Backend, Clock
from tvc.io.mavlink.commands import Commands
from tvc.io.mavlink.link import Address, Link, UdpLink, open_link
from tvc.io.mavlink.params import Params
from tvc.io.mavlink.signing import Signing
from tvc.io.mavlink.statustext import StatusText
from tvc.io.param_store import ParamStore
from tvc.io.worker import Worker
from tvc.mechanism.gimbal_map import GimbalMap
from tvc.mechanism.workspace import Workspace
from tvc.units import NS_PER_S

MAX_WAIT_S = 0.1  # the longest the thread blocks on the link (how fast it sees a stop request)
MAX_DATAGRAMS_PER_CYCLE = 32  # then the due output gets its turn again
MAX_MESSAGES_PER_CYCLE = 64
MAX_MESSAGES_PER_DATAGRAM = 32  # an autopilot packs a few frames a datagram; the rest of a bigger one is dropped
MAX_INPUT_S_PER_CYCLE = 0.005  # input work of one cycle, at most (then the cycle ends after the datagram in hand)
_RECEIVE_RETRY_S = 0.05  # after a broken link's error
_CONE_MARGIN_RAD = 0.017453292519943295  # 1°: a request is turned onto the cone this much beyond the reachable set


class GimbalDevice(Worker):
    thread_name = "mavlink"

    def __init__(
        self,
        cfg: Config,
        mailbox: SetpointMailbox,
        status: Callable[[], TickStatus | None],
        workspace: Workspace,
        params: ParamStore,
        on_estop: Callable[[], None],
        on_clear: Callable[[], None],
        log: EventLog,
        connection: str | None = None,
        link: Link | None = None,
        clock: Clock = time.monotonic_ns,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.mcfg = mcfg = cfg.mavlink
        self.status = status
        self.params = params
        self.log = log
        self.clock = clock
        self.url = connection or mcfg.connection
        self.link = link if link is not None else open_link(self.url, mcfg.system_id, mcfg.component_id)
        self.mav = shim.protocol(self.link, mcfg.system_id, mcfg.component_id)
        b = self.backend = Backend(cfg, self.link, self.mav, log, clock, self._note_error)
        self.counters = b.counters
        self.signing = Signing(mcfg, self.mav, log, self._note_error)
        self.map = GimbalMap(mcfg.mount_rpy_deg, workspace.reach_rad() + _CONE_MARGIN_RAD)
        self.vehicle = VehicleState(b)
        self.text = StatusText(b)
        self.attitude_in = AttitudeIn(b, mailbox, self.map, self.vehicle, status, self.text.earth_frame_refused)
        self.attitude_out = AttitudeOut(b, self.map, workspace, self.vehicle)
        self.commands = Commands(b, lambda: self.attitude_out.information(self.status()), on_estop, on_clear)
        self.param_protocol = Params(b, params)
        self._handlers: dict[type, Callable[[Any], None]] = {
            mavlink2.MAVLink_command_long_message: self.commands.handle,
            mavlink2.MAVLink_command_int_message: self.commands.handle,
            mavlink2.MAVLink_gimbal_device_set_attitude_message: self.attitude_in.handle,
            mavlink2.MAVLink_autopilot_state_for_gimbal_device_message: self.vehicle.handle,
            mavlink2.MAVLink_param_request_list_message: self.param_protocol.request_list,
            mavlink2.MAVLink_param_request_read_message: self.param_protocol.request_read,
            mavlink2.MAVLink_param_set_message: self.param_protocol.set,
        }

    @property
    def refusal_log_interval_s(self) -> float:
        """One log record per refusal reason at most this often."""
        return self.backend.refusal_log_interval_s

    @refusal_log_interval_s.setter
    def refusal_log_interval_s(self, value: float) -> None:
        self.backend.refusal_log_interval_s = value

    def _after_stop(self) -> None:
        self.signing.persist()
        self.link.close()

    # ------------------------------------------------------------------ the cycle
    def _run(self) -> None:
        now = self.clock()
        next_hb = next_status = now
        while not self._stop.is_set():
            self._beat()
            now = self.clock()
            status: TickStatus | None = self._job("status", self.status)
            if now >= next_hb:  # on the period's grid, so a late cycle does not lower the rate
                next_hb = max(next_hb + int(NS_PER_S / self.mcfg.heartbeat_rate_hz), now)
                self._job("heartbeat", self.backend.send, partial(self.attitude_out.heartbeat, status))
            if status is not None and now >= next_status:
                next_status = max(next_status + int(NS_PER_S / self._status_rate_hz()), now)
                self._job("attitude_status", self.backend.send, partial(self.attitude_out.status, status))
            self._job("statustext", self.text.update, status)
            if self.signing.due(now):
                self._job("signing", self.signing.persist)
            if self.receive_batch():
                due_ns = min(next_hb, next_status if status is not None else now + int(MAX_WAIT_S * NS_PER_S))
                self.link.wait(min(max((due_ns - self.clock()) / NS_PER_S, 0.0), MAX_WAIT_S))
            else:  # a flood: the rest waits in the socket's buffer (the kernel drops what overflows it)
                self.counters["flood_cycles"] += 1
                self.link.hold_peers(time.monotonic_ns())
                time.sleep(0)  # the interpreter to a thread that waits for it (the control loop), then on at once

    def _status_rate_hz(self) -> float:
        return self.params.get("TVC_ATT_HZ") or self.mcfg.status_rate_hz

    def _job(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one periodic job; an exception is counted, logged and noted, and the cycle goes on."""
        try:
            return fn(*args)
        except Exception as exc:
            self._failed(f"mavlink_{name}_failed", exc)
            return None

    def _failed(self, key: str, exc: Exception, **fields: Any) -> None:
        self.counters["internal_errors"] += 1
        self._note_error(exc)
        self.log.limited(key, key, level="error", error=repr(exc), **fields)

    def receive_batch(self) -> bool:
        """Handle what came, within one cycle's bound; True when nothing is left to read."""
        messages = 0
        end_ns = time.monotonic_ns() + int(MAX_INPUT_S_PER_CYCLE * NS_PER_S)  # host time: the interpreter's share
        for _ in range(MAX_DATAGRAMS_PER_CYCLE):
            if messages >= MAX_MESSAGES_PER_CYCLE or time.monotonic_ns() >= end_ns:
                return False
            got = self._receive_one()
            if got is None:
                return True
            messages += got
        return False

    def _receive_one(self) -> int | None:
        """Read one datagram (or one read of a stream) and handle its messages: how many, or None when nothing came."""
        try:
            got = self.link.receive()
        except OSError as exc:  # a broken link: counted, never fatal
            self.counters["receive_errors"] += 1
            self._note_error(exc)
            self.log.limited("mavlink_receive_failed", "mavlink_receive_failed", error=str(exc))
            time.sleep(_RECEIVE_RETRY_S)
            return None
        if got is None:
            return None
        data, self.backend.sender = got
        self.counters["datagrams" if self.link.datagrams else "reads"] += 1
        try:
            if self.link.datagrams:
                msgs, leftover, cut = self.mav.parse_datagram(data, MAX_MESSAGES_PER_DATAGRAM)
                if cut:
                    self.counters["datagram_cut"] += 1
                elif leftover:
                    self.counters["truncated_datagram"] += 1
            else:
                msgs = self.mav.parse_stream(data)
        except Exception as exc:  # pymavlink's parser must never stop the endpoint either
            self._failed("mavlink_parse_failed", exc)
            return 0
        for msg in msgs:
            try:
                self._handle(msg)
            except Exception as exc:  # a bug or an odd message must never stop the endpoint
                self._failed(f"mavlink_handler_failed:{msg.get_type()}", exc, message=msg.get_type())
        self.counters["messages"] += len(msgs)
        self.backend.sender = None
        return len(msgs)

    def _handle(self, msg: shim.Message) -> None:
        if isinstance(msg, mavlink2.MAVLink_bad_data):
            self.backend.refused("bad_signature" if "signature" in shim.bad_data_reason(msg) else "bad_data")
            return
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.backend.refused("unknown_message")
            return
        sender = self.backend.sender
        if sender is not None and (msg.get_signed() or not self.mcfg.signing_required):
            self.link.heard(sender)  # a valid message: its sender is a peer (bounded, expires when silent)
        handler = self._handlers.get(type(msg))
        if handler is None:
            return
        if self.mcfg.signing_required and not msg.get_signed():  # pymavlink drops them already; defence in depth
            self.backend.refused("rejected_unsigned", message=msg.get_type())
            return
        handler(msg)

    # ------------------------------------------------------------------ views
    def peers(self) -> list[Address]:
        """Where the periodic output goes now (configured peers, then the live ones)."""
        return self.link.targets() if isinstance(self.link, UdpLink) else []

    def snapshot_counters(self) -> dict[str, int]:
        out = dict(self.counters)
        out.update(self.link.counters)
        if isinstance(self.link, UdpLink):
            out["peers"] = len(self.link.peers)
        out.update(self.signing.counters())
        return out
