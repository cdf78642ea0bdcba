"""Host side of the anchor's line protocol (hw_docs/anchor.md §Protocol): one client class over any pyserial port.

The serial port, the clock and sleeping are injected (``serial_factory``, ``monotonic_fn``, ``sleep_fn``) so tests
run against a fake serial object or the emulator's pty with no patching. Every read has a deadline; a timeout error
carries the partial line that did arrive. An open port is claimed for this program (``radar_hal.port_claim``: an
exclusive lock, and no other process holding the device), as the radar driver claims its own. Replies are matched
to requests by their ``req=`` id, so stale lines, boot banners (``READY``/``WARN``) and anything that is not an
``OK``/``ERR`` reply are skipped.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import serial

from anchor_fw.firmware import config_store as _limits
from anchor_fw.firmware.pwm_plan import choose_sysclk_mhz, hz_to_mhz, plan_mhz
from radar_hal.port_claim import claim

PROTO_VERSION = 1
CHANNELS = ("H", "V")


class AnchorError(RuntimeError):
    """Any failure talking to an anchor."""


class AnchorTimeout(AnchorError):
    """No (complete) reply before the deadline; ``partial`` holds what did arrive."""

    def __init__(self, message: str, partial: str = ""):
        super().__init__(message + (f" (partial reply: {partial!r})" if partial else ""))
        self.partial = partial


class AnchorReplyError(AnchorError):
    """The anchor answered ERR: ``code``, ``field`` (the request field at fault or None) and ``msg``."""

    def __init__(self, code: str, field: str | None, msg: str, line: str = ""):
        where = f" field={field}" if field else ""
        super().__init__(f"anchor refused: code={code}{where}: {msg}")
        self.code, self.field, self.msg, self.line = code, field, msg, line


class AnchorProtocolError(AnchorError):
    """A reply that does not follow the protocol (or a protocol version this tool does not speak)."""


@dataclass(frozen=True)
class Reply:
    """One parsed reply line. ``fields`` maps key → value text (for ERR: code, field, msg)."""

    ok: bool
    req: str | None
    fields: dict[str, str]
    line: str


def parse_reply(line: str) -> Reply | None:
    """Parse ``OK ...``/``ERR ...`` (possibly after a prompt prefix); None for any other line.

    A bare ``OK``/``ERR`` without fields is not a reply of this protocol (MicroPython's raw REPL prints a bare OK).
    """
    tokens = line.strip().split(" ")
    for i, tok in enumerate(tokens):
        if tok in ("OK", "ERR"):
            rest = tokens[i + 1:]
            break
    else:
        return None
    ok = tok == "OK"
    fields: dict[str, str] = {}
    req = None
    for j, item in enumerate(rest):
        if not item:
            continue
        key, sep, value = item.partition("=")
        if not sep:
            return None
        if key == "msg":
            fields["msg"] = " ".join([value] + rest[j + 1:])
            break
        if key == "req":
            req = value
        else:
            fields[key] = value
    if not fields:
        return None
    if not ok and "code" not in fields:
        return None
    return Reply(ok=ok, req=req, fields=fields, line=line.strip())


@dataclass(frozen=True)
class ChannelSettings:
    """One polarization channel: square-wave frequency [Hz], duty (fraction high), enabled."""

    f_hz: float
    duty: float = 0.5
    enabled: bool = True


@dataclass(frozen=True)
class AnchorSettings:
    """What is set on an anchor (and saved in its flash). ``sysclk_hz`` 0 means chosen by the firmware."""

    anchor_id: int = 0
    sysclk_hz: int = 0
    channels: dict[str, ChannelSettings] = field(default_factory=dict)

    def validate(self) -> None:
        """Raise ValueError naming the field if the anchor would refuse these settings."""
        if isinstance(self.anchor_id, bool) or not isinstance(self.anchor_id, int) \
                or not 0 <= self.anchor_id <= _limits.ANCHOR_ID_MAX:
            raise ValueError(f"anchor_id must be an integer 0..{_limits.ANCHOR_ID_MAX}, got {self.anchor_id!r}")
        if isinstance(self.sysclk_hz, bool) or not isinstance(self.sysclk_hz, int) or self.sysclk_hz < 0:
            raise ValueError(f"sysclk_hz must be 0 (auto) or a clock in Hz, got {self.sysclk_hz!r}")
        if set(self.channels) - set(CHANNELS):
            raise ValueError(f"channels must be among {CHANNELS}, got {sorted(self.channels)}")
        for ch, c in self.channels.items():
            validate_channel(ch, c.f_hz, c.duty)
            if not isinstance(c.enabled, bool):
                raise ValueError(f"{ch.lower()}_enabled must be true or false, got {c.enabled!r}")

    def to_fields(self) -> dict[str, str]:
        """Request fields of ``SET`` for these settings."""
        self.validate()
        out = {"anchor_id": str(self.anchor_id), "sysclk_hz": "auto" if self.sysclk_hz == 0 else str(self.sysclk_hz)}
        for ch, c in self.channels.items():
            out.update(channel_fields(ch, f_hz=c.f_hz, duty=c.duty, enabled=c.enabled))
        return out

    @classmethod
    def from_fields(cls, fields: dict[str, str]) -> "AnchorSettings":
        """Settings from the fields of a ``GET`` reply."""
        try:
            channels = {ch: ChannelSettings(f_hz=float(fields[f"{ch.lower()}_f_hz"]),
                                            duty=float(fields[f"{ch.lower()}_duty"]),
                                            enabled=fields[f"{ch.lower()}_enabled"] == "1") for ch in CHANNELS}
            sysclk = fields["sysclk_hz"]
            return cls(anchor_id=int(fields["anchor_id"]), sysclk_hz=0 if sysclk == "auto" else int(sysclk),
                       channels=channels)
        except (KeyError, ValueError) as exc:
            raise AnchorProtocolError(f"GET reply lacks or garbles a settings field ({exc})") from None


def validate_channel(ch: str, f_hz, duty) -> None:
    """Raise ValueError naming ``<ch>_f_hz``/``<ch>_duty`` when outside what the firmware accepts."""
    name = ch.lower()
    lo, hi = _limits.F_MIN_MHZ / 1000, _limits.F_MAX_MHZ / 1000
    if f_hz is not None:
        if isinstance(f_hz, bool) or not isinstance(f_hz, (int, float)) or not lo <= f_hz <= hi:
            raise ValueError(f"{name}_f_hz must be {lo:g}..{hi:g} Hz, got {f_hz!r}")
    if duty is not None:
        dlo, dhi = _limits.DUTY_MIN_PPM / 1e6, _limits.DUTY_MAX_PPM / 1e6
        if isinstance(duty, bool) or not isinstance(duty, (int, float)) or not dlo <= duty <= dhi:
            raise ValueError(f"{name}_duty must be {dlo:g}..{dhi:g}, got {duty!r}")


def _fmt_fixed(value: float, decimals: int) -> str:
    text = f"{value:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def channel_fields(ch: str, *, f_hz=None, duty=None, enabled=None) -> dict[str, str]:
    """``SET`` fields for one channel (only the given ones), validated locally first."""
    validate_channel(ch, f_hz, duty)
    name = ch.lower()
    out = {}
    if f_hz is not None:
        out[f"{name}_f_hz"] = _fmt_fixed(float(f_hz), 3)
    if duty is not None:
        out[f"{name}_duty"] = _fmt_fixed(float(duty), 6)
    if enabled is not None:
        out[f"{name}_enabled"] = "1" if enabled else "0"
    return out


def stored_f_hz(f_hz: float) -> float:
    """The frequency an anchor stores for a request of f_hz: the protocol carries it to 1 mHz."""
    return float(_fmt_fixed(float(f_hz), 3))


def stored_duty(duty: float) -> float:
    """The duty an anchor stores for a request of duty: the protocol carries it to 1 ppm."""
    return float(_fmt_fixed(float(duty), 6))


def firmware_plan(settings: "AnchorSettings") -> dict:
    """What the firmware will program for ``settings`` (both channels present): {"sysclk_hz", "H": plan, "V": plan}.

    The same integer arithmetic as the firmware (``pwm_plan``): frequencies to 1 mHz, duty to 1 ppm, an ``auto``
    clock chosen from both channels. Each plan has ``achieved_hz``, ``achieved_duty``, ``exact`` (the firmware's own
    verdict). Raises ValueError when the firmware would refuse.
    """
    f_mhz = {ch: hz_to_mhz(stored_f_hz(settings.channels[ch].f_hz)) for ch in CHANNELS}
    sysclk = settings.sysclk_hz or choose_sysclk_mhz([f_mhz[ch] for ch in CHANNELS])
    out: dict = {"sysclk_hz": int(sysclk)}
    for ch in CHANNELS:
        ppm = int(round(stored_duty(settings.channels[ch].duty) * 1e6))
        out[ch] = plan_mhz(f_mhz[ch], ppm, int(sysclk))
    return out


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :meth:`AnchorClient.verify`: confirmed, the mismatches of the last attempt, attempts made."""

    confirmed: bool
    mismatches: list[str]
    attempts: int
    status: dict[str, str]


def expected_achieved_hz(f_hz: float, duty: float, sysclk_hz: int) -> float:
    """The frequency an anchor running at sysclk_hz must report for a request of f_hz (the firmware's own plan)."""
    return plan_mhz(hz_to_mhz(f_hz), int(round(duty * 1e6)), int(sysclk_hz))["achieved_mhz"] / 1000.0


def settings_mismatches(want: AnchorSettings, got_fields: dict[str, str], status: dict[str, str], *,
                        require_saved: bool = True) -> list[str]:
    """What differs between the wanted settings and an anchor's GET + STATUS replies (empty: confirmed)."""
    problems = []
    got = AnchorSettings.from_fields(got_fields)
    if got.anchor_id != want.anchor_id:
        problems.append(f"anchor_id is {got.anchor_id}, want {want.anchor_id}")
    if want.sysclk_hz and got.sysclk_hz != want.sysclk_hz:
        problems.append(f"sysclk_hz is {got.sysclk_hz}, want {want.sysclk_hz}")
    for ch, w in want.channels.items():
        g = got.channels[ch]
        name = ch.lower()
        if hz_to_mhz(g.f_hz) != hz_to_mhz(w.f_hz):
            problems.append(f"{name}_f_hz is {g.f_hz:g}, want {w.f_hz:g}")
        if round(g.duty * 1e6) != round(w.duty * 1e6):
            problems.append(f"{name}_duty is {g.duty:g}, want {w.duty:g}")
        if g.enabled != w.enabled:
            problems.append(f"{name}_enabled is {int(g.enabled)}, want {int(w.enabled)}")
    if got_fields.get("active") != "1":
        problems.append("the settings are not active (APPLY or reboot pending)")
    if require_saved and got_fields.get("saved") != "1":
        problems.append("the settings are not saved in flash")
    if problems:
        return problems
    outputs_on = status.get("outputs") == "on"
    try:
        sysclk = int(status["sysclk_hz"])
    except (KeyError, ValueError):
        return ["STATUS lacks sysclk_hz"]
    for ch, w in want.channels.items():
        name = ch.lower()
        running = status.get(f"{name}_running") == "1"
        if w.enabled and outputs_on:
            if not running:
                problems.append(f"{name} is not modulating")
                continue
            want_hz = expected_achieved_hz(w.f_hz, w.duty, sysclk)
            try:
                got_hz = float(status[f"{name}_achieved_hz"])
            except (KeyError, ValueError):
                problems.append(f"STATUS lacks {name}_achieved_hz")
                continue
            if abs(got_hz - want_hz) > 0.0015:
                problems.append(f"{name} outputs {got_hz:.3f} Hz, want {want_hz:.3f} Hz")
        elif running:
            problems.append(f"{name} is modulating but should be off")
    return problems


class AnchorClient:
    """Protocol client for one anchor.

    Args:
        port: any pyserial port string (``/dev/ttyACM0``, ``/dev/pts/5``, ``socket://…``).
        baudrate: ignored by USB CDC; kept for UART bridges.
        timeout_s: deadline for each reply.
        retries: extra attempts after a timeout (idempotent commands only; REBOOT is never resent).
        serial_factory: ``(port, baudrate=, timeout=) -> serial-like`` (read, write, in_waiting, close,
            reset_input_buffer); default :func:`serial.serial_for_url`.
        sleep_fn, monotonic_fn: the clock (injectable for tests).
    """

    POLL_S = 0.01
    #: minimum deadline of SET/APPLY/SAVE: the board may recompute its clock plan and write flash (≈ 1 s worst case)
    SLOW_TIMEOUT_S = 5.0

    def __init__(self, port: str, *, baudrate: int = 115200, timeout_s: float = 1.0, retries: int = 2,
                 serial_factory: Callable | None = None, sleep_fn: Callable[[float], None] = time.sleep,
                 monotonic_fn: Callable[[], float] = time.monotonic):
        if not isinstance(port, str) or not port:
            raise ValueError("port must be a non-empty port string")
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.retries = retries
        self._factory = serial_factory or (lambda p, **kw: serial.serial_for_url(p, **kw))
        self._sleep = sleep_fn
        self._now = monotonic_fn
        self._ser = None
        self._buf = bytearray()
        self._req = 0
        self.events: list[str] = []   # unsolicited lines seen (READY, WARN, ...)

    # --- connection ----------------------------------------------------------------------------------------
    def open(self) -> "AnchorClient":
        if self._ser is None:
            try:
                ser = self._factory(self.port, baudrate=self.baudrate, timeout=0.05)
            except (serial.SerialException, OSError) as exc:
                raise AnchorError(f"cannot open {self.port}: {exc}") from None
            try:
                claim(ser, self.port)  # the same claim as the radar driver's (hw_docs/anchor.md)
            except (serial.SerialException, OSError) as exc:
                try:
                    ser.close()
                except (serial.SerialException, OSError):
                    pass
                raise AnchorError(f"cannot open {self.port}: {exc}") from None
            self._ser = ser
            self._buf.clear()
            try:
                self._ser.reset_input_buffer()
            except (serial.SerialException, OSError, AttributeError):
                pass
        return self

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    def __enter__(self) -> "AnchorClient":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # --- lines ---------------------------------------------------------------------------------------------
    def _write_line(self, text: str) -> None:
        try:
            self._ser.write(text.encode("ascii") + b"\n")
            flush = getattr(self._ser, "flush", None)
            if flush is not None:
                flush()
        except (serial.SerialException, OSError) as exc:
            raise AnchorError(f"write to {self.port} failed: {exc}") from None

    def _read_line(self, deadline: float, wait_s: float) -> str:
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                raw = bytes(self._buf[:nl])
                del self._buf[: nl + 1]
                return raw.decode("ascii", "replace").strip("\r")
            if self._now() >= deadline:
                raise AnchorTimeout(f"no reply from {self.port} within {wait_s:g} s",
                                    bytes(self._buf).decode("ascii", "replace"))
            try:
                waiting = getattr(self._ser, "in_waiting", 0) or 1
                chunk = self._ser.read(waiting)
            except (serial.SerialException, OSError) as exc:
                raise AnchorError(f"read from {self.port} failed: {exc}") from None
            if chunk:
                self._buf.extend(chunk)
            else:
                self._sleep(self.POLL_S)

    def request(self, verb: str, fields: dict[str, str] | None = None, *, timeout_s: float | None = None,
                retry: bool = True) -> dict[str, str]:
        """Send ``VERB key=value ...`` and return the OK reply's fields; AnchorReplyError on ERR."""
        if self._ser is None:
            self.open()
        for key, value in (fields or {}).items():
            if not key or any(c.isspace() for c in key + str(value)) or "=" in key:
                raise ValueError(f"field {key!r}={value!r} cannot be sent (no spaces or '=' in keys)")
        attempts = 1 + (self.retries if retry else 0)
        last: AnchorTimeout | None = None
        for _ in range(attempts):
            self._req += 1
            req = f"h{self._req}"
            line = " ".join([f"req={req}", verb] + [f"{k}={v}" for k, v in (fields or {}).items()])
            self._write_line(line)
            wait_s = timeout_s or self.timeout_s
            deadline = self._now() + wait_s
            try:
                while True:
                    text = self._read_line(deadline, wait_s)
                    reply = parse_reply(text)
                    if reply is None:
                        if text:
                            self.events.append(text)
                        continue
                    if reply.req != req:
                        continue
                    if not reply.ok:
                        raise AnchorReplyError(reply.fields.get("code", "?"), reply.fields.get("field"),
                                               reply.fields.get("msg", ""), reply.line)
                    return reply.fields
            except AnchorTimeout as exc:
                last = exc
        raise last

    # --- commands ------------------------------------------------------------------------------------------
    def identify(self) -> dict[str, str]:
        fields = self.request("ID")
        if fields.get("proto") != str(PROTO_VERSION):
            raise AnchorProtocolError(f"anchor speaks protocol {fields.get('proto')!r}; this tool speaks "
                                      f"{PROTO_VERSION} (update the firmware or the tool)")
        return fields

    def get(self) -> dict[str, str]:
        return self.request("GET")

    def get_settings(self) -> AnchorSettings:
        return AnchorSettings.from_fields(self.get())

    def status(self) -> dict[str, str]:
        return self.request("STATUS")

    def set(self, fields: dict[str, str], *, apply: bool = True) -> dict[str, str]:
        if not fields:
            raise ValueError("set needs at least one field")
        return self.request("SET", {**fields, "apply": "1" if apply else "0"}, timeout_s=self._slow_timeout())

    def apply(self) -> dict[str, str]:
        return self.request("APPLY", timeout_s=self._slow_timeout())

    def save(self) -> dict[str, str]:
        return self.request("SAVE", timeout_s=self._slow_timeout())

    def _slow_timeout(self) -> float:
        return max(self.timeout_s, self.SLOW_TIMEOUT_S)

    def enable_outputs(self) -> dict[str, str]:
        return self.request("ENABLE")

    def disable_outputs(self) -> dict[str, str]:
        return self.request("DISABLE")

    def reboot(self, *, wait: bool = True, reconnect_timeout_s: float = 10.0) -> dict[str, str]:
        """Reboot the anchor; with ``wait``, reconnect (USB re-enumerates) and return its ID reply."""
        reply = self.request("REBOOT", retry=False)
        if not wait:
            return reply
        self.close()
        deadline = self._now() + reconnect_timeout_s
        last: Exception | None = None
        while self._now() < deadline:
            self._sleep(0.2)
            try:
                self.open()
                return self.identify()
            except AnchorReplyError:
                raise
            except AnchorError as exc:
                last = exc
                self.close()
        raise AnchorTimeout(f"anchor on {self.port} did not come back within {reconnect_timeout_s:g} s after "
                            f"reboot ({last})")

    def verify(self, want: AnchorSettings, *, timeout_s: float = 10.0, interval_s: float = 0.5,
               require_saved: bool = True) -> VerifyResult:
        """Read back until the anchor confirms ``want`` (settings, active, saved, PWM output) or timeout."""
        deadline = self._now() + timeout_s
        attempts = 0
        mismatches: list[str] = []
        status: dict[str, str] = {}
        while True:
            attempts += 1
            try:
                got = self.get()
                status = self.status()
                mismatches = settings_mismatches(want, got, status, require_saved=require_saved)
            except AnchorTimeout as exc:
                mismatches = [str(exc)]
            if not mismatches:
                return VerifyResult(True, [], attempts, status)
            if self._now() + interval_s > deadline:
                return VerifyResult(False, mismatches, attempts, status)
            self._sleep(interval_s)


def settings_with(base: AnchorSettings, *, anchor_id: int | None = None, sysclk_hz: int | None = None,
                  channels: dict[str, dict] | None = None) -> AnchorSettings:
    """A copy of ``base`` with the given fields replaced (channel dicts may hold f_hz, duty, enabled)."""
    chans = dict(base.channels)
    for ch, changes in (channels or {}).items():
        old = chans.get(ch, ChannelSettings(f_hz=changes.get("f_hz", 0.0)))
        chans[ch] = ChannelSettings(f_hz=changes.get("f_hz", old.f_hz), duty=changes.get("duty", old.duty),
                                    enabled=changes.get("enabled", old.enabled))
    return AnchorSettings(anchor_id=base.anchor_id if anchor_id is None else anchor_id,
                          sysclk_hz=base.sysclk_hz if sysclk_hz is None else sysclk_hz, channels=chans)

