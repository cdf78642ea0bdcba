"""Reconnecting a ``Position2Go`` after an unplug/replug: reopen the port by the same name until the board answers
the handshake again (for up to ``reconnect_timeout_s``), count the frames the outage cost as dropped, start a new
session (frame numbers restart: the board powered up again) and restore the configuration, duty cycle and trigger
that were applied. ``Reconnection`` is a base of ``radar_hal.driver.Position2Go``. hw_docs/position2go.md §2.
"""
from __future__ import annotations

import time

from .errors import DeviceGone, NotAPosition2Go, ProtocolError, ReadTimeout
from .protocol import Rind


class Reconnection:
    """The reconnect part of ``Position2Go`` (state set by its ``__init__``; port and handshake from
    ``radar_hal.driver_session``)."""

    @property
    def lost_for_s(self) -> float | None:
        """Seconds since the board was lost (its port failed) while the driver reconnects; None when it is not."""
        since = self._lost_since
        return None if since is None else max(0.0, self._clock() - since)

    def _outage_frames(self, now: float) -> int:
        since = self._lost_since
        if since is None or not self._streaming or not self._trigger_us:
            return 0
        return int((now - since) / (self._trigger_us * 1e-6))

    def _reconnect(self, reason: BaseException) -> None:
        self._stats["reconnects"] += 1
        self.log.warning("%s: device gone (%s): board lost; reconnecting for up to %g s", self.port, reason,
                         self.reconnect_timeout_s, extra={"notice": True})
        self._close_port()
        self._lost_since = self._clock()
        deadline = self._lost_since + self.reconnect_timeout_s
        while True:
            try:
                self._open_port()
                self._handshake()
                break
            except (DeviceGone, NotAPosition2Go, ReadTimeout, ProtocolError) as exc:
                self._close_port()
                if self._clock() > deadline:
                    self._stats["dropped"] += self._outage_frames(self._clock())
                    self._lost_since = None
                    raise DeviceGone(f"{self.port} did not come back within {self.reconnect_timeout_s} s: {exc}")
                time.sleep(min(0.05, self.reconnect_timeout_s))
        # frames the board would have delivered during the outage are lost (its counter restarts with the trigger)
        self._stats["dropped"] += self._outage_frames(self._clock())
        self._lost_since = None
        self._session += 1
        self.log.warning("%s: reconnected (session %d); restoring configuration", self.port, self._session)
        self._restore_session()

    def _restore_session(self) -> None:
        self._set_trigger_us(0)
        if self._duty_cycle is not None:
            self._exchange("RIND", Rind.set_duty_cycle(self._duty_cycle), what="set duty cycle")
        if self._applied is not None:
            self._configure_locked(*self._applied)
        if self._streaming:
            self._start_trigger_locked(self._trigger_request_s)
