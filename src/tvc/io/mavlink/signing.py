"""MAVLink 2 signing: the key file, the policy for unsigned frames and the persisted timestamp.

The key is 32 bytes as 64 hex digits in ``mavlink.signing_key_file`` (a bad file is a ``ConfigError`` naming
the key). Everything sent is signed; with ``signing_required`` unsigned and badly signed frames are dropped by
the parser (counted), except HEARTBEAT, which an autopilot may send unsigned. The timestamp the next frame is
sent with is saved in ``state_dir/signing_timestamp`` every ``PERSIST_PERIOD_S`` and at exit, and a restart
goes on from there (or from the clock, whichever is later), so a restarted device never reuses a timestamp.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from tvc.config import MavlinkConfig
from tvc.errors import ConfigError
from tvc.io.log import EventLog
from tvc.io.mavlink import shim
from tvc.units import NS_PER_S

PERSIST_PERIOD_S = 10.0
_MAVLINK_EPOCH_S = 1420070400  # 2015-01-01: signing timestamps count 10 µs units from there


def read_key(path: str) -> bytes:
    """The 32-byte key of ``path`` (64 hex digits), or a ``ConfigError`` naming ``mavlink.signing_key_file``."""
    try:
        key = bytes.fromhex(Path(path).read_text().strip())
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError("mavlink.signing_key_file", f"cannot read {path}: {exc}") from None
    except ValueError:
        raise ConfigError("mavlink.signing_key_file", f"{path} must hold the 32-byte key as 64 hex digits") from None
    if len(key) != 32:
        raise ConfigError("mavlink.signing_key_file", f"{path}: a MAVLink signing key has 32 bytes, found {len(key)}")
    return key


class Signing:
    """Sets up signing on the protocol object (when a key is configured) and keeps its timestamp file."""

    def __init__(
        self,
        mcfg: MavlinkConfig,
        mav: shim.Protocol,
        log: EventLog,
        on_error: Callable[[BaseException], None] = lambda exc: None,
    ) -> None:
        self.mav = mav
        self.log = log
        self.on_error = on_error
        self.state_dir = Path(mcfg.state_dir)
        self.timestamp_file = self.state_dir / "signing_timestamp"
        self.enabled = bool(mcfg.signing_key_file)
        self._next_persist_ns: int | None = None
        if not self.enabled:
            return
        key = read_key(mcfg.signing_key_file)
        required = mcfg.signing_required
        now_ts = int((time.time() - _MAVLINK_EPOCH_S) * 1e5)
        shim.setup_signing(
            mav,
            key,
            lambda msg_id: not required or msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT,  # unsigned and badly signed
            max(self._saved() + 1, now_ts),
        )

    def _saved(self) -> int:
        try:
            return int(self.timestamp_file.read_text().strip())
        except (OSError, ValueError):
            return 0

    def due(self, now_ns: int) -> bool:
        """Time to save the timestamp (every ``PERSIST_PERIOD_S``, the first period after start)."""
        if not self.enabled:
            return False
        if self._next_persist_ns is None:
            self._next_persist_ns = now_ns + int(PERSIST_PERIOD_S * NS_PER_S)
        if now_ns < self._next_persist_ns:
            return False
        self._next_persist_ns = now_ns + int(PERSIST_PERIOD_S * NS_PER_S)
        return True

    def persist(self) -> None:
        """Save the timestamp (atomically); a failure is logged, never raised."""
        on, timestamp, _, _ = shim.signing_state(self.mav)
        if not on:
            return
        try:
            self.state_dir.mkdir(parents=True, exist_ok=True)
            tmp = self.timestamp_file.with_suffix(".tmp")
            tmp.write_text(str(timestamp))
            os.replace(tmp, self.timestamp_file)
        except OSError as exc:
            self.on_error(exc)
            self.log.event("signing_timestamp_not_saved", level="warning", error=str(exc))

    def counters(self) -> dict[str, int]:
        on, _, rejected, good = shim.signing_state(self.mav)
        return {"signing_rejected": rejected, "signed_ok": good} if on else {}
