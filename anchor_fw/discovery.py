"""Find anchors among the host's serial ports by USB VID/PID (and serial number); never guess between several.

An anchor is a Raspberry Pi Pico running MicroPython, which enumerates as USB CDC with VID 0x2E8A (Raspberry Pi) and
PID 0x0005 (MicroPython's default). Every Pico running stock MicroPython has that pair, so several boards on one
host are told apart by their USB serial number (the flash unique id, the ``uid`` of ``ID``). Both ids are
configurable for boards flashed with a custom USB descriptor. The port listing is injected (``comports_fn``) so this
runs without hardware.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import serial.tools.list_ports

ANCHOR_VID = 0x2E8A
ANCHOR_PID = 0x0005


class DiscoveryError(RuntimeError):
    """No anchor, or several where one was needed. The message says what to pass instead."""


@dataclass(frozen=True)
class AnchorPort:
    """A serial port that looks like an anchor."""

    device: str
    serial_number: str | None
    vid: int | None
    pid: int | None
    description: str | None
    location: str | None

    def to_dict(self) -> dict:
        return {"device": self.device, "serial_number": self.serial_number,
                "vid": None if self.vid is None else f"0x{self.vid:04x}",
                "pid": None if self.pid is None else f"0x{self.pid:04x}",
                "description": self.description, "location": self.location}


def list_anchors(*, vid: int = ANCHOR_VID, pid: int = ANCHOR_PID, serial_number: str | None = None,
                 comports_fn: Callable[[], Iterable] = serial.tools.list_ports.comports) -> list[AnchorPort]:
    """Ports whose USB VID/PID match (and serial number, case-insensitively, when given), sorted by device."""
    for name, value in (("vid", vid), ("pid", pid)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 0xFFFF:
            raise ValueError(f"{name} must be a 16-bit USB id, got {value!r}")
    found = []
    for p in comports_fn():
        if getattr(p, "vid", None) != vid or getattr(p, "pid", None) != pid:
            continue
        sn = getattr(p, "serial_number", None)
        if serial_number is not None and (sn or "").lower() != serial_number.lower():
            continue
        found.append(AnchorPort(device=p.device, serial_number=sn, vid=p.vid, pid=p.pid,
                                description=getattr(p, "description", None), location=getattr(p, "location", None)))
    return sorted(found, key=lambda a: a.device)


def select_anchor(*, vid: int = ANCHOR_VID, pid: int = ANCHOR_PID, serial_number: str | None = None,
                  comports_fn: Callable[[], Iterable] = serial.tools.list_ports.comports) -> AnchorPort:
    """The one matching anchor; DiscoveryError when none or several match (refuses to guess)."""
    found = list_anchors(vid=vid, pid=pid, serial_number=serial_number, comports_fn=comports_fn)
    ids = f"VID:PID {vid:04x}:{pid:04x}" + (f" and serial number {serial_number}" if serial_number else "")
    if not found:
        raise DiscoveryError(f"no anchor with {ids} found; plug it in, check `mifly anchor list`, "
                             f"or pass the port explicitly")
    if len(found) > 1:
        listing = ", ".join(f"{a.device} (serial {a.serial_number or '?'})" for a in found)
        raise DiscoveryError(f"{len(found)} anchors with {ids} found: {listing}; pass the port or "
                             f"sn:SERIAL to choose one")
    return found[0]


#: USB devices that are certainly not anchors, and what they are: anchor commands sent to a Position2Go radar are
#: a framing error to it, after which it ignores its host for 10 s.
NOT_ANCHORS = {(0x058B, 0x0058): "an Infineon Position2Go radar"}


def _known_other_device(port: str, comports_fn) -> str | None:
    """What ``port`` is, if its USB ids say it is a known device that is not an anchor; else None."""
    import os

    try:
        real = os.path.realpath(port)
        ports = list(comports_fn())
    except Exception:  # noqa: BLE001 — listing is best effort; a URL or an odd path is simply not looked up
        return None
    for p in ports:
        device = getattr(p, "device", None)
        if device and os.path.realpath(device) == real:
            return NOT_ANCHORS.get((getattr(p, "vid", None), getattr(p, "pid", None)))
    return None


def resolve_port(port: str, *, vid: int = ANCHOR_VID, pid: int = ANCHOR_PID,
                 comports_fn: Callable[[], Iterable] = serial.tools.list_ports.comports) -> str:
    """A port string from the CLI's PORT: ``auto`` (the single anchor), ``sn:SERIAL`` (the anchor with that USB serial
    number, the same syntax as ``mifly radar``; ``serial:SERIAL`` is its older spelling), or a port as is."""
    if not isinstance(port, str) or not port.strip():
        raise ValueError("PORT must be a device path, a pyserial URL, 'auto' or 'sn:SERIAL'")
    if port == "auto":
        return select_anchor(vid=vid, pid=pid, comports_fn=comports_fn).device
    for prefix in ("sn:", "serial:"):
        if port.startswith(prefix):
            number = port[len(prefix):]
            if not number:
                raise ValueError("PORT sn:SERIAL needs the USB serial number")
            return select_anchor(vid=vid, pid=pid, serial_number=number, comports_fn=comports_fn).device
    other = _known_other_device(port, comports_fn)
    if other is not None:
        raise DiscoveryError(f"{port} is {other}, not an anchor (anchor commands would leave it ignoring input for "
                             f"10 s); the anchors are in `mifly anchor list`")
    return port
