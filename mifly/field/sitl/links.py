"""What the ground-station side of ``mifly sitl`` does alike with PX4 and ArduPilot: the message log the readers
fill, waiting on it, the heartbeat's armed flag, COMMAND_LONG with its COMMAND_ACK, and the one error both raise.

:class:`AutopilotLinks` is the base of :class:`mifly.field.sitl.px4.Px4Links` and
:class:`mifly.field.sitl.ardupilot.ArduPilotLinks`; each subclass reads its own links into ``log`` (message type →
``[(t_host_s, message)]``) under ``_lock``, sets ``target`` from the autopilot's heartbeat and sends through
:meth:`send`.
"""
from __future__ import annotations

import threading

__all__ = ["AutopilotError", "AutopilotLinks"]


class AutopilotError(RuntimeError):
    """The simulated autopilot could not be started, did not answer, or refused a command; the message says which
    (``mifly sitl`` exits 16 with it, after the report of what flew)."""


class AutopilotLinks:
    """The shared half of an autopilot's ground-station links (module docstring). ``Error``: what
    :meth:`wait_for` and :meth:`command` raise; ``who``: the autopilot's name in their messages."""

    Error = AutopilotError
    who = "the autopilot"
    KEEP: tuple = ()

    def __init__(self, clock):
        self.clock = clock
        self.log: dict[str, list] = {k: [] for k in self.KEEP}
        self.target = (1, 1)
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._boot_s = clock()

    # ---- the log -----------------------------------------------------------------------------------------------
    def _keep(self, kind: str, t_host_s: float, msg) -> None:
        with self._lock:
            self.log[kind].append((t_host_s, msg))

    def messages(self, kind: str) -> list:
        with self._lock:
            return list(self.log[kind])

    def last(self, kind: str):
        with self._lock:
            return self.log[kind][-1] if self.log[kind] else None

    def wait_for(self, predicate, timeout_s: float, what: str, poll_s: float = 0.05):
        """Poll ``predicate()`` until it returns something truthy; ``Error`` naming ``what`` on timeout."""
        end = self.clock() + timeout_s
        while self.clock() < end:
            v = predicate()
            if v:
                return v
            if self._stop.wait(poll_s):
                break
        raise self.Error(f"{self.who}: {what} did not happen within {timeout_s:g} s")

    def armed(self) -> bool:
        hb = self.last("HEARTBEAT")
        return bool(hb and hb[1].base_mode & 128)

    def statustexts(self) -> list[str]:
        return [m.text for _, m in self.messages("STATUSTEXT")]

    # ---- commands --------------------------------------------------------------------------------------------
    def send(self, fn_name: str, *args, link=None) -> None:
        """``(link or gcs).mav.<fn_name>(*args)`` under the send lock (pymavlink's sender is not thread-safe)."""
        with self._send_lock:
            getattr((link or self.gcs).mav, fn_name)(*args)

    def wait_heartbeat(self, timeout_s: float) -> None:
        """Wait for the autopilot's heartbeat on the ground-station link; it names the ``target``."""
        self.wait_for(lambda: self.last("HEARTBEAT") is not None, timeout_s, "a heartbeat on the ground-station link")
        hb = self.last("HEARTBEAT")[1]
        self.target = (hb.get_srcSystem(), hb.get_srcComponent())

    def command_long(self, command: int, *params, link=None) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send("command_long_send", self.target[0], self.target[1], command, 0, *p, link=link)

    def command(self, command: int, *params, timeout_s: float = 3.0, what: str = "") -> int:
        """Send COMMAND_LONG (up to three times) and wait for its COMMAND_ACK; returns the MAV_RESULT (0 =
        accepted)."""
        n0 = len(self.messages("COMMAND_ACK"))
        for _attempt in range(3):
            self.command_long(command, *params)
            try:
                _, ack = self.wait_for(lambda: next((a for a in self.messages("COMMAND_ACK")[n0:]
                                                     if a[1].command == command), None), timeout_s / 3, what)
                return int(ack.result)
            except self.Error:
                continue
        raise self.Error(f"{self.who} did not acknowledge {what or command}")

    def arm(self, arm: bool = True) -> int:
        return self.command(400, 1.0 if arm else 0.0, what="arming" if arm else "disarming")
