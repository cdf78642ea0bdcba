"""Find connected Position2Go boards and recover a stuck one.

The board is a USB CDC-ACM virtual COM port (VID 0x058B Infineon, PID 0x0058; hw_docs/position2go.md §1).
Serial ports come from pyserial's port listing; pyusb adds what a
serial port cannot tell (USB descriptors) and can issue a USB port reset. pyusb needs libusb and, on Linux, read/write
access to the USB device node (hw_docs/udev/90-position2go.rules); without either, listing still works and each board
carries a note saying why its USB details are missing.

Every device dependency is injected (``comports``, ``usb_find``) so the logic runs without hardware.
"""
from __future__ import annotations

import errno
import re
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Iterable, Sequence

import serial.tools.list_ports

#: Infineon's USB vendor id and the Position2Go product id (udev rule of the vendor's host tools).
POSITION2GO_VID = 0x058B
POSITION2GO_PID = 0x0058

UDEV_HINT = "install hw_docs/udev/90-position2go.rules (see hw_docs/radar-setup.md) and re-plug the board"
LIBUSB_HINT = "install libusb-1.0 (Debian/Ubuntu: apt install libusb-1.0-0)"


class DiscoveryError(RuntimeError):
    """No board / several boards where one was needed / USB access impossible. The message says what to do."""


@dataclass(frozen=True)
class UsbDetails:
    """USB descriptor facts pyusb could read for one board."""

    bus: int | None
    address: int | None
    port_numbers: tuple[int, ...] | None
    usb_version: str | None  # bcdUSB, e.g. "2.0"
    device_version: str | None  # bcdDevice, e.g. "1.0"
    manufacturer: str | None
    product: str | None
    serial_number: str | None
    speed: str | None


@dataclass(frozen=True)
class BoardInfo:
    """One connected board as seen by the serial layer, plus USB details when available.

    Attributes:
        port: serial device path to open (e.g. ``/dev/ttyACM0``, ``COM5``).
        serial_number, vid, pid, description, location, manufacturer, product: from pyserial's listing.
        usb: descriptors read through pyusb, or ``None``.
        usb_note: why ``usb`` is ``None`` (no libusb, no permission, not matched), else ``None``.
    """

    port: str
    serial_number: str | None
    vid: int | None
    pid: int | None
    description: str | None
    location: str | None
    manufacturer: str | None = None
    product: str | None = None
    usb: UsbDetails | None = None
    usb_note: str | None = None

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (ids as ``"0x058B"`` strings, usb details as a dict or null)."""
        d = asdict(self)
        d["vid"] = None if self.vid is None else f"0x{self.vid:04X}"
        d["pid"] = None if self.pid is None else f"0x{self.pid:04X}"
        if self.usb is not None and self.usb.port_numbers is not None:
            d["usb"]["port_numbers"] = list(self.usb.port_numbers)
        return d


@dataclass(frozen=True)
class UsbScan:
    """Result of probing USB: the devices found, or a note why none could be examined."""

    devices: Sequence[Any] = field(default_factory=tuple)
    note: str | None = None


# --- pyusb access (the only code that touches libusb) --------------------------------------------------------------
def find_usb_devices(vid: int, pid: int) -> UsbScan:
    """All USB devices with this VID/PID via pyusb; never raises for a missing backend or permissions."""
    try:
        import usb.core
    except ImportError:
        return UsbScan(note="pyusb is not installed")
    try:
        return UsbScan(devices=tuple(usb.core.find(find_all=True, idVendor=vid, idProduct=pid)))
    except usb.core.NoBackendError:
        return UsbScan(note=f"libusb not available: {LIBUSB_HINT}")
    except usb.core.USBError as exc:
        return UsbScan(note=_usb_error_note(exc))


def _usb_error_note(exc: BaseException) -> str:
    if getattr(exc, "errno", None) in (errno.EACCES, errno.EPERM):
        return f"no permission to access the USB device: {UDEV_HINT}"
    return f"USB error: {exc}"


def _bcd(value) -> str | None:
    if not isinstance(value, int):
        return None
    return f"{(value >> 8) & 0xFF:x}.{(value >> 4) & 0xF:x}" + (f".{value & 0xF:x}" if value & 0xF else "")


_SPEEDS = {1: "low (1.5 Mbit/s)", 2: "full (12 Mbit/s)", 3: "high (480 Mbit/s)", 4: "super (5 Gbit/s)",
           5: "super+ (10 Gbit/s)"}


def _string(dev, attr: str) -> tuple[str | None, str | None]:
    """Read a string descriptor attribute; returns (value, note-if-failed)."""
    try:
        value = getattr(dev, attr)
    except ValueError as exc:  # pyusb raises ValueError when the langid cannot be read (permissions)
        return None, f"cannot read USB string descriptors ({exc}): {UDEV_HINT}"
    except Exception as exc:  # usb.core.USBError and friends; the board must not break listing
        return None, _usb_error_note(exc)
    return (str(value) if value is not None else None), None


def usb_details(dev) -> tuple[UsbDetails, str | None]:
    """Descriptor facts of one pyusb device; the note says which strings could not be read and why."""
    notes = []
    strings = {}
    for attr in ("manufacturer", "product", "serial_number"):
        value, note = _string(dev, attr)
        strings[attr] = value
        if note and note not in notes:
            notes.append(note)
    ports = getattr(dev, "port_numbers", None)
    details = UsbDetails(
        bus=getattr(dev, "bus", None),
        address=getattr(dev, "address", None),
        port_numbers=tuple(ports) if ports else None,
        usb_version=_bcd(getattr(dev, "bcdUSB", None)),
        device_version=_bcd(getattr(dev, "bcdDevice", None)),
        manufacturer=strings["manufacturer"],
        product=strings["product"],
        serial_number=strings["serial_number"],
        speed=_SPEEDS.get(getattr(dev, "speed", None)),
    )
    return details, ("; ".join(notes) or None)


# --- matching serial ports to USB devices ---------------------------------------------------------------------------
_LOCATION_RE = re.compile(r"^(\d+)-([\d.]+)(?::.*)?$")


def parse_usb_location(location: str | None) -> tuple[int, tuple[int, ...]] | None:
    """pyserial's Linux location ``"1-1.2:1.0"`` → ``(bus 1, port path (1, 2))``; ``None`` if not in that form."""
    if not location:
        return None
    m = _LOCATION_RE.match(location.strip())
    if not m:
        return None
    return int(m.group(1)), tuple(int(p) for p in m.group(2).split("."))


def _match_usb(port, scanned: list[tuple[UsbDetails, str | None]]) -> tuple[UsbDetails, str | None] | None:
    loc = parse_usb_location(getattr(port, "location", None))
    if loc is not None:
        for details, note in scanned:
            if (details.bus, details.port_numbers) == loc:
                return details, note
    serial_number = getattr(port, "serial_number", None)
    if serial_number:
        for details, note in scanned:
            if details.serial_number == serial_number:
                return details, note
    return None


# --- public API -----------------------------------------------------------------------------------------------------
def list_boards(*, comports: Callable[[], Iterable[Any]] = serial.tools.list_ports.comports,
                usb_find: Callable[[int, int], UsbScan] = find_usb_devices,
                vid: int = POSITION2GO_VID, pid: int = POSITION2GO_PID) -> list[BoardInfo]:
    """Connected boards with this VID/PID, sorted by port.

    Args:
        comports: pyserial-style port listing; each item has ``device, vid, pid, serial_number, description,
            location, manufacturer, product`` (missing attributes read as ``None``).
        usb_find: ``(vid, pid) -> UsbScan`` probing USB (default: pyusb); only called when a board was found.
        vid, pid: USB ids to match (ints 0…0xFFFF).
    """
    for name, value in (("vid", vid), ("pid", pid)):
        if not isinstance(value, int) or not 0 <= value <= 0xFFFF:
            raise ValueError(f"{name} must be a USB id 0…0xFFFF, got {value!r}")
    ports = [p for p in comports() if getattr(p, "vid", None) == vid and getattr(p, "pid", None) == pid]
    if not ports:
        return []
    scan = usb_find(vid, pid)
    scanned = [usb_details(dev) for dev in scan.devices]
    boards = []
    for p in ports:
        match = _match_usb(p, scanned)
        if match is not None:
            usb, note = match
        else:
            usb, note = None, scan.note or "no USB device with this port's bus location or serial number"
        boards.append(BoardInfo(
            port=str(p.device),
            serial_number=getattr(p, "serial_number", None),
            vid=p.vid, pid=p.pid,
            description=getattr(p, "description", None),
            location=getattr(p, "location", None),
            manufacturer=getattr(p, "manufacturer", None),
            product=getattr(p, "product", None),
            usb=usb, usb_note=note,
        ))
    return sorted(boards, key=lambda b: b.port)


def select_port(boards: Sequence[BoardInfo] | None = None, *, port: str | None = None,
                serial_number: str | None = None, **list_kwargs) -> str:
    """The one port to open: ``port`` if given, else the board with ``serial_number``, else the only board.

    Refuses to guess: raises :class:`DiscoveryError` when no board matches or several do. ``boards`` defaults to
    ``list_boards(**list_kwargs)``.
    """
    if port:
        return port
    if boards is None:
        boards = list_boards(**list_kwargs)
    candidates = [b for b in boards if serial_number is None or b.serial_number == serial_number]
    if len(candidates) == 1:
        return candidates[0].port
    if not candidates:
        if serial_number is not None:
            known = ", ".join(f"{b.serial_number} ({b.port})" for b in boards) or "none connected"
            raise DiscoveryError(f"no Position2Go with serial number {serial_number!r} (boards: {known})")
        raise DiscoveryError("no Position2Go board found: plug one in, check `mifly radar list`, "
                             "or pass the port explicitly")
    listed = ", ".join(f"{b.port} (serial {b.serial_number})" for b in candidates)
    raise DiscoveryError(f"{len(candidates)} Position2Go boards connected ({listed}): "
                         "choose one by port or serial number")


def usb_reset(serial_number: str, *, usb_find: Callable[[int, int], UsbScan] = find_usb_devices,
              vid: int = POSITION2GO_VID, pid: int = POSITION2GO_PID) -> UsbDetails:
    """USB-reset the board with this serial number (re-enumerates it; its port may get a new name).

    Raises :class:`DiscoveryError` naming the fix when libusb or permissions are missing, when no board or several
    boards match, or when the reset itself fails. Returns the board's USB details.
    """
    if not isinstance(serial_number, str) or not serial_number:
        raise ValueError(f"serial_number must be a non-empty string, got {serial_number!r}")
    scan = usb_find(vid, pid)
    if not scan.devices:
        raise DiscoveryError(f"cannot reset: {scan.note}" if scan.note
                             else f"cannot reset: no USB device {vid:04x}:{pid:04x} connected")
    found = []
    notes = []
    for dev in scan.devices:
        details, note = usb_details(dev)
        if details.serial_number == serial_number:
            found.append((dev, details))
        elif details.serial_number is None and note:
            notes.append(note)
    if not found:
        why = f"; {notes[0]}" if notes else ""
        raise DiscoveryError(f"cannot reset: no Position2Go with serial number {serial_number!r}{why}")
    if len(found) > 1:
        raise DiscoveryError(f"cannot reset: {len(found)} USB devices report serial number {serial_number!r}")
    dev, details = found[0]
    try:
        dev.reset()
    except Exception as exc:  # usb.core.USBError; a device layer reports, it does not crash
        if getattr(exc, "errno", None) == errno.ENODEV:
            return details  # the reset succeeded and the board re-enumerated before libusb returned
        raise DiscoveryError(f"USB reset of {serial_number!r} failed: {_usb_error_note(exc)}") from None
    return details
