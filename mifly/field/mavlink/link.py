"""The companion computer's MAVLink 2 link to a flight controller (device shell around the pure modules).

:class:`FlightControllerLink` opens any pymavlink connection string, announces itself as an onboard companion
component, waits for the flight controller's heartbeat, asks it for ATTITUDE_QUATERNION (and HIGHRES_IMU when
offered) with MAV_CMD_SET_MESSAGE_INTERVAL, keeps its clock mapped to the host's (TIMESYNC), buffers the attitude,
and sends ODOMETRY / VISION_POSITION_ESTIMATE. A receive thread does all reading; sends come from the caller's
thread. Every message in either direction goes to the ``on_message`` hook (raw bytes, host time, decoded fields)
for the flight recording. Bytes that do not parse are counted, never raised.

The pipeline asks :meth:`FlightControllerLink.attitude_at` for ``R_df^a`` at a host instant: it returns the
attitude or ``None`` with the reason (``"link lost"``, ``"no time sync"``, ``"not yet"``, ``"gap"``, ``"too old"``).

TIMESYNC both ways: the link asks the FC (to map the FC's clock), and it answers the FC's own requests with its
estimate of the FC's clock. A flight controller that maps companion timestamps itself (PX4's ``sync_stamp``)
then finds an offset of ≈ 0, and the ``time_usec`` we send — the fix instant on the FC clock — reaches its
estimator unchanged; before our mapping exists we do not answer, and send no pose.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from mifly.field.mavlink.attitude_buffer import GAP, NOT_YET, TOO_OLD, AttitudeBuffer
from mifly.field.mavlink.fc_frames import attitude_from_fc
from mifly.field.mavlink.odometry import COMPANION_COMPONENT_ID, mavlink2, odometry_message, \
    vision_position_estimate_message
from mifly.field.mavlink.receiving import handle_each
from mifly.core.timesync import NotSynced, TimeSync
from mifly.core.validate import check_range
from mifly.field.worker import Worker

__all__ = ["FlightControllerLink", "LinkState", "AttitudeResult", "SendResult", "MavlinkEvent", "LinkError",
           "LINK_LOST", "NO_TIME_SYNC", "NOT_YET", "GAP", "TOO_OLD", "open_connection"]

LINK_LOST = "link lost"
NO_TIME_SYNC = "no time sync"

_MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_MSG_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU


class LinkError(RuntimeError):
    """The connection could not be opened (one line, for the CLI)."""


@dataclass(frozen=True)
class MavlinkEvent:
    """One message through the link. ``direction`` "rx" or "tx"; ``data`` its raw bytes; ``t_host_s`` arrival
    (rx) or write (tx) time on the host clock; ``msg_type`` e.g. "ODOMETRY" ("BAD_DATA" for unparsable bytes);
    ``fields`` pymavlink's decoded dict; ``src`` ``(system, component)`` of its sender."""

    direction: str
    data: bytes
    t_host_s: float
    msg_type: str
    fields: dict
    src: tuple


@dataclass(frozen=True)
class LinkState:
    """``up`` with the flight controller; ``reason`` why not (or "ok"); ``fc`` its ``(system, component)`` or
    None; ``autopilot`` MAV_AUTOPILOT of its heartbeat; ``since_s`` host time of the last change."""

    up: bool
    reason: str
    fc: tuple | None
    autopilot: int | None
    since_s: float


@dataclass(frozen=True, eq=False)
class AttitudeResult:
    """``R_df_a`` (3, 3) body → anchor at host time ``t_host_s`` (``t_fc_s`` on the FC clock), or None and
    ``reason``."""

    R_df_a: np.ndarray | None
    reason: str | None
    t_host_s: float
    t_fc_s: float = math.nan

    @property
    def ok(self) -> bool:
        return self.R_df_a is not None


@dataclass(frozen=True)
class SendResult:
    """``sent``: the bytes ``data`` were written at host time ``t_write_s`` (``time_usec`` the FC-clock stamp in
    them); else ``reason`` ("link lost", "no time sync", "write failed: …")."""

    sent: bool
    data: bytes = b""
    t_write_s: float = math.nan
    time_usec: int | None = None
    reason: str | None = None
    fields: dict = field(default_factory=dict)


class _Transport:
    """Reads and writes bytes through a pymavlink connection object without its console prints.

    pymavlink's serial and TCP classes print to stdout on a dead port or a closed socket; stdout belongs to the
    CLI's machine-readable output, so those two are driven through their underlying port here and errors raise.
    """

    def __init__(self, conn):
        self.conn = conn
        name = type(conn).__name__
        self._kind = "serial" if name == "mavserial" else "tcp" if name in ("mavtcp", "mavuds") else "other"

    def select(self, timeout_s: float) -> bool:
        return bool(self.conn.select(timeout_s))

    def recv(self, n: int = 4096) -> bytes:
        if self._kind == "serial":
            return bytes(self.conn.port.read(n))
        if self._kind == "tcp":
            if self.conn.port is None:
                raise ConnectionError("TCP connection closed")
            try:
                data = self.conn.port.recv(n)
            except BlockingIOError:
                return b""
            if not data:
                raise ConnectionError("TCP connection closed by the flight controller")
            return data
        return bytes(self.conn.recv(n) or b"")

    def write(self, data: bytes) -> None:
        if self._kind == "serial":
            self.conn.port.write(data)
        elif self._kind == "tcp":
            self.conn.port.sendall(data)
        else:
            self.conn.write(data)

    def close(self) -> None:
        self.conn.close()


def open_connection(url: str, baud: int = 921600):
    """A pymavlink transport for ``url`` (serial device or ``DEVICE,BAUD``, ``udpin:HOST:PORT``,
    ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:…``). Raises LinkError with one line."""
    from pymavlink import mavutil

    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"MAVLink URL must be a non-empty string, got {url!r}")
    try:
        conn = mavutil.mavlink_connection(url, baud=int(baud), source_system=255, source_component=0,
                                          autoreconnect=False, retries=0)
    except Exception as exc:  # serial.SerialException, OSError, ValueError from pymavlink
        raise LinkError(f"cannot open MAVLink connection {url!r}: {exc}") from None
    return _Transport(conn)


class FlightControllerLink:
    """MAVLink 2 link to one flight controller.

    Args:
        url: pymavlink connection string (see :func:`open_connection`).
        heading_deg: compass heading of the anchor frame's ``+y`` axis (hw_docs/frames.md §10).
        baud: serial baud rate (ignored for network URLs).
        system_id: our MAVLink system id; None = the flight controller's once heard (1 until then).
        component_id: our component id (MAV_COMP_ID_ONBOARD_COMPUTER).
        target: ``(system, component)`` of the flight controller; None = the first autopilot heard.
        attitude_rate_hz: requested ATTITUDE_QUATERNION rate (≥ 100 recommended).
        highres_imu_rate_hz: requested HIGHRES_IMU rate (0 = do not ask).
        heartbeat_period_s, timesync_period_s: our heartbeat and TIMESYNC request periods.
        link_timeout_s: the link is lost after this long without a message from the flight controller.
        max_attitude_gap_s: attitude samples further apart are a gap.
        attitude_history_s: attitude kept, s.
        clock: host monotonic clock (s), injectable for tests.
        on_message: called with a :class:`MavlinkEvent` for every message received (receive thread) and sent
            (the sender's thread). Exceptions from it are counted (``stats()["hook_errors"]``), not raised.
        connection: an already open pymavlink transport (``recv``, ``write``, ``select``, ``close``) instead of
            ``url``.
    """

    def __init__(self, url: str | None, *, heading_deg: float, baud: int = 921600, system_id: int | None = None,
                 component_id: int = COMPANION_COMPONENT_ID, target: tuple | None = None,
                 attitude_rate_hz: float = 200.0, highres_imu_rate_hz: float = 0.0,
                 heartbeat_period_s: float = 1.0, timesync_period_s: float = 0.2, link_timeout_s: float = 2.0,
                 max_attitude_gap_s: float = 0.05, attitude_history_s: float = 5.0, clock=time.monotonic,
                 on_message=None, connection=None, timesync: TimeSync | None = None):
        self.heading_deg = float(check_range(heading_deg, "heading_deg", -360.0, 360.0))
        self.url = url
        check_range(attitude_rate_hz, "attitude_rate_hz", 0.0, 1000.0, lo_open=True)
        check_range(highres_imu_rate_hz, "highres_imu_rate_hz", 0.0, 1000.0)
        self.heartbeat_period_s = float(check_range(heartbeat_period_s, "heartbeat_period_s", 0.0, 10.0, lo_open=True))
        self.timesync_period_s = float(check_range(timesync_period_s, "timesync_period_s", 0.0, 60.0, lo_open=True))
        self.link_timeout_s = float(check_range(link_timeout_s, "link_timeout_s", 0.0, 60.0, lo_open=True))
        if system_id is not None and not 1 <= int(system_id) <= 255:
            raise ValueError(f"system_id must be in 1..255, got {system_id!r}")
        if not 1 <= int(component_id) <= 255:
            raise ValueError(f"component_id must be in 1..255, got {component_id!r}")
        self._clock = clock
        self._hook = on_message
        self._conn = connection if connection is not None else open_connection(url, baud)
        self._own_system = system_id
        self._tx_mav = mavlink2.MAVLink(None, srcSystem=int(system_id or 1), srcComponent=int(component_id))
        self._rx_mav = mavlink2.MAVLink(None)
        self._rx_mav.robust_parsing = True
        self._target = tuple(target) if target is not None else None
        self._intervals = {_MSG_ATTITUDE_QUATERNION: int(round(1e6 / attitude_rate_hz))}
        if highres_imu_rate_hz > 0:
            self._intervals[_MSG_HIGHRES_IMU] = int(round(1e6 / highres_imu_rate_hz))
        self._interval_result: dict[int, int | None] = {k: None for k in self._intervals}
        self._interval_tries: dict[int, int] = {k: 0 for k in self._intervals}
        self.timesync = timesync or TimeSync()
        self._attitude = AttitudeBuffer(capacity_s=attitude_history_s, max_gap_s=max_attitude_gap_s)
        self._lock = threading.RLock()
        self._tx_lock = threading.Lock()
        self._attitude_cv = threading.Condition(self._lock)
        self._fc_seen = threading.Event()
        self._worker = Worker(self._run, "mifly-mavlink-rx")
        self._pending_sync: dict[int, float] = {}
        self._last_fc_rx_s = math.nan
        self._autopilot = None
        self._state = LinkState(False, "no heartbeat from a flight controller yet", None, None, self._clock())
        self._conn_error: str | None = None
        self._counts = {"rx": 0, "tx": 0, "bad_data": 0, "attitude": 0, "highres_imu": 0, "timesync_answers": 0,
                        "timesync_requests_answered": 0, "hook_errors": 0, "odometry": 0,
                        "vision_position_estimate": 0, "send_refused": 0, "link_losses": 0}
        self._attitude_arrivals: deque[float] = deque(maxlen=2048)
        self.highres_imu: dict | None = None
        self._next = {"heartbeat": 0.0, "timesync": 0.0, "interval": 0.0}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "FlightControllerLink":
        self._worker.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._worker.stop(timeout_s)
        try:
            self._conn.close()
        except Exception:
            pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def wait_heartbeat(self, timeout_s: float) -> bool:
        """Wait until a flight controller's heartbeat has been received (True) or ``timeout_s`` passed."""
        return self._fc_seen.wait(float(timeout_s))

    def wait_synced(self, timeout_s: float) -> bool:
        """Wait (on received TIMESYNC answers) until the clock mapping exists."""
        deadline = time.monotonic() + float(timeout_s)
        with self._lock:
            while not self.timesync.synced:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._attitude_cv.wait(min(left, 0.05))
        return True

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Wait until ``predicate(self.stats())`` holds (re-checked at every message received, and at least
        every 50 ms so that a timeout-driven change such as a lost link is seen). False after ``timeout_s``."""
        deadline = time.monotonic() + float(timeout_s)
        with self._lock:
            while not predicate(self.stats()):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._attitude_cv.wait(min(left, 0.05))
        return True

    # ------------------------------------------------------------------ queries
    @property
    def state(self) -> LinkState:
        with self._lock:
            self._update_state(self._clock())
            return self._state

    @property
    def fc_clock_synced(self) -> bool:
        with self._lock:
            return self.timesync.synced

    def fc_time_usec(self, t_host_s: float) -> int:
        """Host instant → FC clock, µs (raises :class:`~mifly.core.timesync.NotSynced`)."""
        with self._lock:
            return self.timesync.host_to_fc_usec(t_host_s)

    def attitude_at(self, t_host_s: float, wait_s: float = 0.0) -> AttitudeResult:
        """``R_df^a`` at host time ``t_host_s``; if it is "not yet" (no sample after that instant), wait up to
        ``wait_s`` for one (woken by each attitude message)."""
        t = float(t_host_s)
        deadline = time.monotonic() + max(float(wait_s), 0.0)
        with self._lock:
            while True:
                self._update_state(self._clock())
                if not self._state.up:
                    return AttitudeResult(None, LINK_LOST, t)
                if not self.timesync.synced:
                    return AttitudeResult(None, NO_TIME_SYNC, t)
                t_fc = self.timesync.host_to_fc_s(t)
                q, reason = self._attitude.lookup(t_fc)
                if q is not None:
                    return AttitudeResult(attitude_from_fc(q, self.heading_deg), None, t, t_fc)
                left = deadline - time.monotonic()
                if reason != NOT_YET or left <= 0:
                    return AttitudeResult(None, reason, t, t_fc)
                self._attitude_cv.wait(left)

    def stats(self) -> dict:
        """Counters, the measured attitude rate (last second), link state, clock mapping, interval answers."""
        with self._lock:
            now = self._clock()
            self._update_state(now)
            recent = [t for t in self._attitude_arrivals if t >= now - 1.0]
            rate = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] \
                else 0.0
            return {**self._counts, "attitude_rate_hz": rate, "link_up": self._state.up,
                    "link_reason": self._state.reason, "fc": self._state.fc, "autopilot": self._autopilot,
                    "timesync": self.timesync.summary(),
                    "message_interval_result": {int(k): v for k, v in self._interval_result.items()},
                    "attitude_restarts": self._attitude.restarts, "attitude_newest_fc_s": self._attitude.newest_s}

    # ------------------------------------------------------------------ sending poses
    def send_odometry(self, t_host_s: float, position_m, R_df_a, position_cov_m2=None, *, reset_counter: int,
                      **kwargs) -> SendResult:
        """ODOMETRY for a fix made at host instant ``t_host_s`` (anchor-frame inputs; keyword arguments as
        :func:`mifly.field.mavlink.odometry.odometry_message`). Not sent while the link is lost or unsynced."""
        return self._send_pose("odometry", t_host_s, position_m, R_df_a, position_cov_m2, reset_counter, kwargs)

    def send_vision_position_estimate(self, t_host_s: float, position_m, R_df_a, position_cov_m2=None, *,
                                      reset_counter: int, **kwargs) -> SendResult:
        """VISION_POSITION_ESTIMATE instead of ODOMETRY (older stacks), in the anchor-centred NED frame (the
        link's heading); as :meth:`send_odometry`."""
        return self._send_pose("vision_position_estimate", t_host_s, position_m, R_df_a, position_cov_m2,
                               reset_counter, kwargs)

    def _send_pose(self, kind, t_host_s, position_m, R_df_a, position_cov_m2, reset_counter, kwargs) -> SendResult:
        with self._lock:
            self._update_state(self._clock())
            up = self._state.up
            try:
                time_usec = self.timesync.host_to_fc_usec(t_host_s) if up else None
            except NotSynced:
                time_usec = None
        if not up:
            self._counts["send_refused"] += 1
            return SendResult(False, reason=LINK_LOST)
        if time_usec is None:
            self._counts["send_refused"] += 1
            return SendResult(False, reason=NO_TIME_SYNC)
        if kind == "odometry":
            msg = odometry_message(time_usec, position_m, R_df_a, position_cov_m2, reset_counter=reset_counter,
                                   **kwargs)
        else:
            msg = vision_position_estimate_message(time_usec, position_m, R_df_a, position_cov_m2,
                                                   heading_deg=self.heading_deg, reset_counter=reset_counter,
                                                   **kwargs)
        data, t_write, err = self._write(msg)
        if err:
            return SendResult(False, data, t_write, time_usec, err)
        self._counts[kind] += 1
        return SendResult(True, data, t_write, time_usec, None, msg.to_dict())

    # ------------------------------------------------------------------ internals
    def _write(self, msg) -> tuple[bytes, float, str | None]:
        with self._tx_lock:
            data = bytes(msg.pack(self._tx_mav))
            try:
                self._conn.write(data)
                err = None
            except Exception as exc:
                err = f"write failed: {exc}"
            t = self._clock()
            self._counts["tx"] += 1
        if err is None:
            self._emit("tx", data, t, msg, (self._tx_mav.srcSystem, self._tx_mav.srcComponent))
        return data, t, err

    def _emit(self, direction, data, t, msg, src) -> None:
        if self._hook is None:
            return
        try:
            fields = msg.to_dict()
        except Exception:
            fields = {}
        try:
            self._hook(MavlinkEvent(direction, bytes(data), t, msg.get_type(), fields, src))
        except Exception:
            self._counts["hook_errors"] += 1

    def _update_state(self, now: float) -> None:
        """Under the lock: the link is up while the FC was heard within ``link_timeout_s``."""
        st = self._state
        if self._conn_error is not None:
            up, reason = False, self._conn_error
        elif st.fc is None:
            up, reason = False, "no heartbeat from a flight controller yet"
        elif now - self._last_fc_rx_s > self.link_timeout_s:
            up, reason = False, f"no message from the flight controller for more than {self.link_timeout_s:g} s"
        else:
            up, reason = True, "ok"
        if up != st.up:
            if st.up:
                self._counts["link_losses"] += 1
            else:
                # (back) up: ask for the streams again, the FC may have rebooted
                for k in self._interval_result:
                    self._interval_result[k] = None
                    self._interval_tries[k] = 0
            self._state = LinkState(up, reason, st.fc, self._autopilot, now)
        elif reason != st.reason:
            self._state = LinkState(up, reason, st.fc, self._autopilot, st.since_s)

    def _run(self) -> None:
        while not self._worker.stopped:
            try:
                self._periodic(self._clock())
                ready = self._conn.select(0.01)
                data = self._conn.recv(4096) if ready else b""
                if self._conn_error is not None and data:
                    with self._lock:
                        self._conn_error = None
            except Exception as exc:  # a serial port unplugged, a socket error: report, keep trying
                with self._lock:
                    self._conn_error = f"connection error: {exc}"
                self._worker.wait_stop(0.1)
                continue
            if not data:
                continue
            t = self._clock()
            handle_each(self._rx_mav, bytes(data), lambda msg: self._handle(msg, t), self._counts)

    def _periodic(self, now: float) -> None:
        if now >= self._next["heartbeat"]:
            self._next["heartbeat"] = now + self.heartbeat_period_s
            self._write(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink2.MAV_STATE_ACTIVE, 3))
        fc = self._state.fc
        if fc is None:
            return
        if now >= self._next["timesync"]:
            self._next["timesync"] = now + self.timesync_period_s
            ts1 = int(now * 1e9)
            with self._lock:
                self._pending_sync[ts1] = now
                if len(self._pending_sync) > 64:
                    for k in sorted(self._pending_sync)[:-32]:
                        del self._pending_sync[k]
            self._write(mavlink2.MAVLink_timesync_message(tc1=0, ts1=ts1))
        if now >= self._next["interval"]:
            # One request at a time, so that each COMMAND_ACK (which names the command, not the message) is
            # attributed to the right stream.
            self._next["interval"] = now + 0.5
            pending = [k for k, v in self._interval_result.items() if v is None and self._interval_tries[k] < 10]
            if pending:
                msg_id = pending[0]
                self._interval_tries[msg_id] += 1
                self._write(mavlink2.MAVLink_command_long_message(
                    fc[0], fc[1], mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, self._interval_tries[msg_id] - 1,
                    float(msg_id), float(self._intervals[msg_id]), 0, 0, 0, 0, 0))

    def _handle(self, msg, t: float) -> None:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._counts["rx"] += 1
        if mtype == "BAD_DATA":
            self._counts["bad_data"] += 1
            self._emit("rx", msg.get_msgbuf() if hasattr(msg, "get_msgbuf") else b"", t, msg, src)
            return
        self._emit("rx", msg.get_msgbuf(), t, msg, src)
        with self._lock:
            fc = self._state.fc
            if fc is None and mtype == "HEARTBEAT" and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID \
                    and (self._target is None or self._target == src):
                fc = src
                self._autopilot = int(msg.autopilot)
                if self._own_system is None:
                    self._tx_mav.srcSystem = src[0]
                self._state = LinkState(False, self._state.reason, fc, self._autopilot, t)
                self._fc_seen.set()
            if fc is None or src != fc:
                return
            self._attitude_cv.notify_all()
            self._last_fc_rx_s = t
            self._update_state(t)
            if mtype == "ATTITUDE_QUATERNION":
                q = (msg.q1, msg.q2, msg.q3, msg.q4)
                if all(math.isfinite(v) for v in q) and abs(math.sqrt(sum(v * v for v in q)) - 1.0) < 1e-2:
                    if self._attitude.add(msg.time_boot_ms * 1e-3, q):
                        self._counts["attitude"] += 1
                        self._attitude_arrivals.append(t)
                        self._attitude_cv.notify_all()
            elif mtype == "TIMESYNC":
                if msg.tc1 == 0:
                    answer = self.timesync.synced
                    tc1 = int(round(self.timesync.host_to_fc_s(t) * 1e9)) if answer else 0
                elif msg.ts1 in self._pending_sync:
                    sent = self._pending_sync.pop(msg.ts1)
                    self.timesync.add_exchange(sent, msg.tc1 * 1e-9, t)
                    self._counts["timesync_answers"] += 1
                    self._attitude_cv.notify_all()
                    answer = False
                else:
                    answer = False
            elif mtype == "HIGHRES_IMU":
                self._counts["highres_imu"] += 1
                self.highres_imu = {**msg.to_dict(), "t_host_s": t}
            elif mtype == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                pending = [k for k, v in self._interval_result.items() if v is None and self._interval_tries[k] > 0]
                if pending and msg.result != mavlink2.MAV_RESULT_IN_PROGRESS:
                    self._interval_result[pending[0]] = int(msg.result)
                    self._next["interval"] = 0.0
        if mtype == "TIMESYNC" and msg.tc1 == 0 and answer and tc1 > 0:
            self._counts["timesync_requests_answered"] += 1
            self._write(mavlink2.MAVLink_timesync_message(tc1=tc1, ts1=msg.ts1))
