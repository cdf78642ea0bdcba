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

Trust (hw_docs/flight-controller.md §8): the autopilot is the ``target`` given, or the first autopilot heartbeat
(logged). With a ``signing_key`` every message we send is signed (MAVLink 2 signing, our ``link_id``) and only
correctly signed messages are accepted (:mod:`mifly.field.mavlink.signing`). With or without a key, a second
autopilot, a changed autopilot id, attitude or clock messages from another system, and an attitude sample that jumps
beyond what the body rates allow are refused (:mod:`mifly.field.mavlink.trust`); on UDP, once the autopilot is
known, datagrams from any other source address are dropped unread and we send to the autopilot's address only.
Refused messages never reach ``on_message`` (so neither the pipeline nor the recording's MAVLink channel sees
them); they go to ``on_refused(event, cause)`` and are counted by cause (:meth:`FlightControllerLink.trust_status`).
The key is never logged, recorded, or put in a status, stats or error message.
"""
from __future__ import annotations

import copy
import logging
import math
import select
import socket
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
from mifly.field.mavlink.signing import SignatureCheck, signing_timestamp
from mifly.field.mavlink.trust import AttitudeContinuity, quat_from_euler_wxyz, refusal_text
from mifly.core.timesync import NotSynced, TimeSync
from mifly.core.validate import check_range
from mifly.field.worker import Worker

__all__ = ["FlightControllerLink", "LinkState", "AttitudeResult", "SendResult", "MavlinkEvent", "LinkError",
           "LINK_LOST", "NO_TIME_SYNC", "NOT_YET", "GAP", "TOO_OLD", "open_connection"]

log = logging.getLogger("mifly.field.mavlink.link")

#: messages whose content is fused (attitude) or moves the clock mapping: only ever from the autopilot.
_FUSED_TYPES = frozenset({"ATTITUDE_QUATERNION", "ATTITUDE", "TIMESYNC", "HIGHRES_IMU"})

LINK_LOST = "link lost"
NO_TIME_SYNC = "no time sync"

_MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_MSG_HIGHRES_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU


class LinkError(RuntimeError):
    """The connection could not be opened (one line, for the CLI)."""


#: SET_GPS_GLOBAL_ORIGIN is sent at most this many times (once a second) until the autopilot reports it back.
ORIGIN_TRIES = 10


def check_origin(origin) -> tuple:
    """``(lat°, lon°, alt m)`` checked (WGS-84 latitude and longitude in degrees, altitude above mean sea level in
    metres), or ValueError naming what is wrong."""
    try:
        lat, lon, alt = (float(v) for v in origin)
    except (TypeError, ValueError):
        raise ValueError(f"origin must be (latitude °, longitude °, altitude m), got {origin!r}") from None
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise ValueError(f"origin latitude must be within [-90, 90]°, got {lat!r}")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise ValueError(f"origin longitude must be within [-180, 180]°, got {lon!r}")
    if not (math.isfinite(alt) and -1000.0 <= alt <= 10000.0):
        raise ValueError(f"origin altitude must be within [-1000, 10000] m, got {alt!r}")
    return lat, lon, alt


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

    def recv_from(self, n: int = 4096) -> tuple[bytes, None]:
        """``(bytes, None)``: a byte stream has no source address."""
        return self.recv(n), None

    def lock_peer(self, addr) -> None:
        """A byte stream has one peer: nothing to lock."""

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


class _UdpTransport:
    """UDP, with the source address of every datagram (pymavlink's UDP class sends to every address that ever sent
    it a datagram, and reads from anyone).

    ``udpin:HOST:PORT`` binds exactly ``(HOST, PORT)`` — ``0.0.0.0`` listens on every interface, ``127.0.0.1`` on
    loopback only — without SO_REUSEADDR, so a second process cannot bind the same port beside us; it answers the
    latest sender until :meth:`lock_peer` names the autopilot's address, then that address only.
    ``udpout:HOST:PORT`` sends to ``(HOST, PORT)`` from an ephemeral port.
    """

    def __init__(self, host: str, port: int, listen: bool):
        self.listen = listen
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if listen:
                self.sock.bind((host, port))
                self.peer = None
            else:
                self.peer = (socket.gethostbyname(host), port)
            self.sock.setblocking(False)
        except OSError:
            self.sock.close()
            raise
        self.locked = None

    @property
    def local_address(self) -> tuple:
        return self.sock.getsockname()

    def select(self, timeout_s: float) -> bool:
        return bool(select.select([self.sock], [], [], timeout_s)[0])

    def recv_from(self, n: int = 65536) -> tuple[bytes, tuple | None]:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError):
            return b"", None
        except ConnectionRefusedError:  # udpout before anyone listens there (ICMP port unreachable)
            return b"", None
        if self.listen and self.locked is None:
            self.peer = addr
        return data, addr

    def recv(self, n: int = 65536) -> bytes:
        return self.recv_from(n)[0]

    def lock_peer(self, addr) -> None:
        """From now on only ``addr`` is read from (the link drops the rest) and, for ``udpin``, written to."""
        self.locked = addr
        if self.listen and addr is not None:
            self.peer = addr

    def write(self, data: bytes) -> None:
        if self.peer is not None:
            try:
                self.sock.sendto(data, self.peer)
            except ConnectionRefusedError:
                pass

    def close(self) -> None:
        self.sock.close()


def _udp_url(url: str):
    """``(host, port, listen)`` of a ``udpin:``/``udp:``/``udpout:`` URL, else None."""
    for prefix, listen in (("udpin:", True), ("udp:", True), ("udpout:", False)):
        if url.startswith(prefix):
            host, sep, port = url[len(prefix):].rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
                raise LinkError(f"cannot open MAVLink connection {url!r}: UDP addresses are {prefix}HOST:PORT")
            return host, int(port), listen
    return None


def open_connection(url: str, baud: int = 921600):
    """A transport for ``url`` (serial device or ``DEVICE,BAUD``, ``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
    ``tcp:HOST:PORT``, ``tcpin:…``). Raises LinkError with one line."""
    from pymavlink import mavutil

    if not isinstance(url, str) or not url.strip():
        raise LinkError(f"MAVLink URL must be a non-empty string, got {url!r}")
    udp = _udp_url(url.strip())
    if udp is not None:
        try:
            return _UdpTransport(*udp)
        except OSError as exc:
            raise LinkError(f"cannot open MAVLink connection {url!r}: {exc.strerror or exc}") from None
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
        connection: an already open transport (``recv_from``, ``lock_peer``, ``write``, ``select``, ``close``)
            instead of ``url``.
        signing_key: the 32-byte MAVLink 2 signing key (:func:`mifly.field.mavlink.signing.load_key`), or None:
            unsigned, as before.
        link_id: the link id in our signatures (0–255).
        fc_link_id: the link id the autopilot must sign with; None = the one its first verified message carries.
        on_refused: called with ``(MavlinkEvent, cause)`` for every message refused (receive thread; exceptions
            counted in ``hook_errors``).
        attitude_check: the :class:`~mifly.field.mavlink.trust.AttitudeContinuity` every attitude sample must pass
            (default: its defaults).
    """

    def __init__(self, url: str | None, *, heading_deg: float, baud: int = 921600, system_id: int | None = None,
                 component_id: int = COMPANION_COMPONENT_ID, target: tuple | None = None,
                 attitude_rate_hz: float = 200.0, highres_imu_rate_hz: float = 0.0,
                 heartbeat_period_s: float = 1.0, timesync_period_s: float = 0.2, link_timeout_s: float = 2.0,
                 max_attitude_gap_s: float = 0.05, attitude_history_s: float = 5.0, clock=time.monotonic,
                 on_message=None, connection=None, timesync: TimeSync | None = None, signing_key: bytes | None = None,
                 link_id: int = 0, fc_link_id: int | None = None, on_refused=None,
                 attitude_check: AttitudeContinuity | None = None, origin: tuple | None = None):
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
        if isinstance(link_id, bool) or not isinstance(link_id, int) or not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be an integer in 0..255, got {link_id!r}")
        if fc_link_id is not None and (isinstance(fc_link_id, bool) or not isinstance(fc_link_id, int)
                                       or not 0 <= fc_link_id <= 255):
            raise ValueError(f"fc_link_id must be an integer in 0..255 or None, got {fc_link_id!r}")
        if fc_link_id is not None and target is None:
            raise ValueError("fc_link_id needs target: the link id is held for the autopilot named there")
        if target is not None:
            if len(tuple(target)) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 255
                                                  for v in target):
                raise ValueError(f"target must be (system, component), each in 1..255, got {target!r}")
        self._origin = None if origin is None else check_origin(origin)
        self._origin_state = {"requested": None if self._origin is None else list(self._origin), "confirmed": False,
                              "tries": 0, "reported": None}
        self._clock = clock
        self._hook = on_message
        self._refused_hook = on_refused
        self._conn = connection if connection is not None else open_connection(url, baud)
        self._own_system = system_id
        self._tx_mav = mavlink2.MAVLink(None, srcSystem=int(system_id or 1), srcComponent=int(component_id))
        self._signature = None
        self.link_id = int(link_id)
        if signing_key is not None:
            target_ids = {tuple(target): fc_link_id} if target is not None and fc_link_id is not None else {}
            self._signature = SignatureCheck(signing_key, link_ids=target_ids)
            sig = self._tx_mav.signing
            sig.secret_key, sig.link_id, sig.sign_outgoing = bytes(signing_key), self.link_id, True
            sig.timestamp = signing_timestamp()
        self._fc_link_id = fc_link_id
        self._parsers: dict = {}
        self._target = tuple(target) if target is not None else None
        self._fc_addr = None
        self.fc_chosen_by = None
        self._attitude_check = {"ATTITUDE_QUATERNION": attitude_check or AttitudeContinuity(),
                                "ATTITUDE": AttitudeContinuity() if attitude_check is None else copy.deepcopy(attitude_check)}
        self._refusals = {c: 0 for c in ("unsigned", "bad_signature", "replayed", "other_link_id", "other_address",
                                         "second_autopilot", "autopilot_id_changed", "other_system",
                                         "attitude_jump")}
        self._last_refusal: dict | None = None
        self._other_autopilots: dict = {}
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
                        "vision_position_estimate": 0, "send_refused": 0, "link_losses": 0,
                        "other_system_messages": 0}
        self._attitude_arrivals: deque[float] = deque(maxlen=2048)
        self.highres_imu: dict | None = None
        self._next = {"heartbeat": 0.0, "timesync": 0.0, "interval": 0.0, "origin": 0.0}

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
                    "attitude_restarts": self._attitude.restarts, "attitude_newest_fc_s": self._attitude.newest_s,
                    "refused": dict(self._refusals), "signing": self._signature is not None}

    @property
    def local_address(self) -> tuple | None:
        """``(host, port)`` our UDP socket is bound to (None for serial and TCP)."""
        addr = getattr(self._conn, "local_address", None)
        return None if addr is None else tuple(addr)[:2]

    @property
    def signing(self) -> bool:
        """Whether messages are signed and only signed ones accepted."""
        return self._signature is not None

    def origin_status(self) -> dict:
        """The global origin this link sets (``--set-origin``): ``requested`` [lat°, lon°, alt m] or None,
        ``confirmed`` (the autopilot reported it back in GPS_GLOBAL_ORIGIN), ``tries`` (SET_GPS_GLOBAL_ORIGIN sent),
        ``reported`` (the origin the autopilot last reported, [lat°, lon°, alt m], or None)."""
        with self._lock:
            return {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in self._origin_state.items()}

    def trust_status(self) -> dict:
        """What the link trusts and what it refused, as plain JSON (never the key): ``signing``, ``link_id`` (ours,
        None unsigned), ``fc_link_id`` (the autopilot's, once known), ``fc`` ``[system, component]`` or None,
        ``fc_address`` (``"host:port"`` on UDP), ``fc_chosen_by`` ("target" or "first autopilot heartbeat"),
        ``refused`` ``{cause: count}``, ``refused_total``, ``refused_text`` (the status line's words),
        ``last_refused`` (cause, message type, sender, address, host time), ``other_autopilots`` (the
        ``[system, component]`` of every other system that claimed to be an autopilot), ``attitude_jumps_accepted``
        (estimator resets accepted after the settling time)."""
        with self._lock:
            fc = self._state.fc
            fc_link = None
            if self._signature is not None and fc is not None:
                fc_link = self._signature.link_id_of(fc)
            return {"signing": self._signature is not None,
                    "link_id": self.link_id if self._signature is not None else None,
                    "fc_link_id": fc_link, "fc": None if fc is None else list(fc),
                    "fc_address": None if self._fc_addr is None else f"{self._fc_addr[0]}:{self._fc_addr[1]}",
                    "fc_chosen_by": self.fc_chosen_by, "refused": dict(self._refusals),
                    "refused_total": sum(self._refusals.values()), "refused_text": refusal_text(self._refusals),
                    "last_refused": None if self._last_refusal is None else dict(self._last_refusal),
                    "other_autopilots": sorted(list(k) for k in self._other_autopilots),
                    "attitude_jumps_accepted": sum(c.jumps_accepted for c in self._attitude_check.values())}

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

    def send_setup_signing(self, key: bytes, initial_timestamp: int | None = None) -> bool:
        """Send SETUP_SIGNING (#256) with ``key`` to the autopilot (installs or changes its signing key; the
        MAVLink specification asks that this only be done over a secure link, e.g. USB). False (nothing sent) before
        an autopilot was heard. The message is never handed to ``on_message``: it holds the key."""
        from mifly.field.mavlink.signing import _check_key

        key = _check_key(key)
        fc = self.state.fc
        if fc is None:
            return False
        ts = signing_timestamp() if initial_timestamp is None else int(initial_timestamp)
        _data, _t, err = self._write(mavlink2.MAVLink_setup_signing_message(fc[0], fc[1], key, ts))
        return err is None

    # ------------------------------------------------------------------ internals
    def _write(self, msg) -> tuple[bytes, float, str | None]:
        with self._tx_lock:
            if self._signature is not None:  # never behind the clock or anything verified (MAVLink signing)
                sig = self._tx_mav.signing
                sig.timestamp = max(sig.timestamp, self._signature.local_timestamp())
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
        if self._hook is None or msg.get_type() == "SETUP_SIGNING":  # a key never reaches a hook or a recording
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
                data, addr = self._conn.recv_from(4096) if ready else (b"", None)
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
            if addr is not None and self._fc_addr is not None and addr != self._fc_addr:
                self._refuse("other_address", t, bytes(data), None, None, addr)
                continue
            handle_each(self._parser_for(addr), bytes(data), lambda msg: self._handle(msg, t, addr), self._counts)

    def _parser_for(self, addr):
        """One parser per source address: bytes of one sender never complete another's message."""
        parser = self._parsers.get(addr)
        if parser is None:
            if len(self._parsers) >= 16:
                self._parsers.pop(next(iter(self._parsers)))
            parser = self._parsers[addr] = mavlink2.MAVLink(None)
            parser.robust_parsing = True
        return parser

    def _refuse(self, cause: str, t: float, data: bytes, msg, src, addr) -> None:
        """Count a refused message (never fused, never given to ``on_message``); log the first of each cause."""
        mtype = msg.get_type() if msg is not None else "DATAGRAM"
        with self._lock:
            first = self._refusals[cause] == 0
            self._refusals[cause] += 1
            self._last_refusal = {"cause": cause, "t_host_s": t, "msg_type": mtype,
                                  "src": None if src is None else list(src),
                                  "address": None if addr is None else f"{addr[0]}:{addr[1]}"}
        if first:
            where = "" if addr is None else f" from {addr[0]}:{addr[1]}"
            who = "" if src is None else f" (system {src[0]}, component {src[1]})"
            log.warning("refused a MAVLink message: %s, %s%s%s (further ones are counted)", cause, mtype, who, where)
        if self._refused_hook is None:
            return
        try:
            fields = msg.to_dict() if msg is not None else {}
        except Exception:
            fields = {}
        try:
            self._refused_hook(MavlinkEvent("rx", bytes(data), t, mtype, fields, src), cause)
        except Exception:
            self._counts["hook_errors"] += 1

    def _latch(self, src, addr, autopilot: int, t: float) -> None:
        """Under the lock: ``src`` (heard at ``addr``) is the autopilot from now on."""
        self._autopilot = autopilot
        self._fc_addr = addr
        self._conn.lock_peer(addr)
        if self._own_system is None:
            self._tx_mav.srcSystem = src[0]
        self.fc_chosen_by = "target" if self._target is not None else "first autopilot heartbeat"
        self._state = LinkState(False, self._state.reason, src, autopilot, t)
        where = "" if addr is None else f" at {addr[0]}:{addr[1]}"
        if self._target is None:
            log.warning("flight controller: system %d component %d (MAV_AUTOPILOT %d)%s, the first autopilot "
                        "heartbeat heard; give --target-system/--target-component to name it", src[0], src[1],
                        autopilot, where)
        else:
            log.info("flight controller: system %d component %d (MAV_AUTOPILOT %d)%s, as given", src[0], src[1],
                     autopilot, where)
        self._fc_seen.set()

    def _trusted(self, msg, mtype: str, src, addr, t: float) -> str | None:
        """None if ``msg`` comes from the autopilot and may be used, else the refusal cause (or "ignore" for a
        harmless message of another system, e.g. a ground station's heartbeat)."""
        if self._signature is not None:
            cause = self._signature.check(msg.get_msgbuf())
            if cause is not None:
                return cause
        with self._lock:
            fc = self._state.fc
            claims_autopilot = mtype == "HEARTBEAT" and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
            if claims_autopilot and fc is None:
                if self._target is None or self._target == src:
                    self._latch(src, addr, int(msg.autopilot), t)
                    return None
            if claims_autopilot:
                self._other_autopilots[src] = t
                if len(self._other_autopilots) > 64:
                    self._other_autopilots.pop(next(iter(self._other_autopilots)))
            if claims_autopilot and fc is None:
                return "second_autopilot"  # not the target given
            if claims_autopilot and src != fc:
                alive = t - self._last_fc_rx_s <= self.link_timeout_s
                return "second_autopilot" if alive else "autopilot_id_changed"
            if claims_autopilot and int(msg.autopilot) != self._autopilot:
                return "autopilot_id_changed"
            if fc is None:
                return "ignore"  # nothing is trusted before the autopilot's heartbeat, nothing refused either
            if src != fc:
                return "other_system" if mtype in _FUSED_TYPES else "ignore"
        if mtype == "ATTITUDE_QUATERNION":
            q = (msg.q1, msg.q2, msg.q3, msg.q4)
        elif mtype == "ATTITUDE":
            angles = (msg.roll, msg.pitch, msg.yaw)
            q = quat_from_euler_wxyz(*angles) if all(math.isfinite(v) for v in angles) else None
        else:
            return None
        if q is None or not all(math.isfinite(v) for v in q) or abs(math.sqrt(sum(v * v for v in q)) - 1.0) >= 1e-2:
            return None  # not an attitude: ignored below, never fused downstream
        rate = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        with self._lock:
            ok = self._attitude_check[mtype].check(msg.time_boot_ms * 1e-3, t, q, rate)
        return None if ok else "attitude_jump"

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
        if self._origin is not None and not self._origin_state["confirmed"] and now >= self._next["origin"] \
                and self._origin_state["tries"] < ORIGIN_TRIES:
            # SET_GPS_GLOBAL_ORIGIN until the autopilot reports the origin back (GPS_GLOBAL_ORIGIN): verify, not hope
            self._next["origin"] = now + 1.0
            with self._lock:
                self._origin_state["tries"] += 1
            lat, lon, alt = self._origin
            self._write(mavlink2.MAVLink_set_gps_global_origin_message(
                fc[0], int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)), 0))

    def _handle(self, msg, t: float, addr=None) -> None:
        mtype = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self._counts["rx"] += 1
        if mtype == "BAD_DATA":
            self._counts["bad_data"] += 1
            self._emit("rx", msg.get_msgbuf() if hasattr(msg, "get_msgbuf") else b"", t, msg, src)
            return
        cause = self._trusted(msg, mtype, src, addr, t)
        if cause == "ignore":
            self._counts["other_system_messages"] += 1
            return
        if cause is not None:
            self._refuse(cause, t, bytes(msg.get_msgbuf()), msg, src, addr)
            return
        self._emit("rx", msg.get_msgbuf(), t, msg, src)
        with self._lock:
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
            elif mtype == "GPS_GLOBAL_ORIGIN":
                got = [msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3]
                self._origin_state["reported"] = got
                if self._origin is not None and abs(msg.latitude - round(self._origin[0] * 1e7)) <= 1 \
                        and abs(msg.longitude - round(self._origin[1] * 1e7)) <= 1 \
                        and abs(msg.altitude - round(self._origin[2] * 1e3)) <= 10:
                    self._origin_state["confirmed"] = True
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
