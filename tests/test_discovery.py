"""Board discovery with injected serial/USB listings (no hardware, no libusb needed)."""
from __future__ import annotations

import errno
import re
from types import SimpleNamespace

import pytest
from hypothesis import given, strategies as st

from radar_hal import discovery as d


def port(device, *, vid=0x058B, pid=0x0058, serial="SN1", location="1-1.2:1.0"):
    return SimpleNamespace(device=device, vid=vid, pid=pid, serial_number=serial, location=location,
                           description="IFX CDC", manufacturer="Infineon", product="IFX CDC")


class FakeUsbError(Exception):
    def __init__(self, errno_):
        super().__init__(f"[Errno {errno_}] fake")
        self.errno = errno_


class FakeDev:
    def __init__(self, *, bus=1, ports=(1, 2), serial="SN1", strings_error=None, reset_error=None):
        self.bus, self.address, self.port_numbers = bus, 7, ports
        self.bcdUSB, self.bcdDevice, self.speed = 0x0200, 0x0100, 2
        self._serial, self._strings_error, self._reset_error = serial, strings_error, reset_error
        self.resets = 0

    def _s(self, value):
        if self._strings_error is not None:
            raise self._strings_error
        return value

    manufacturer = property(lambda self: self._s("Infineon"))
    product = property(lambda self: self._s("IFX CDC"))
    serial_number = property(lambda self: self._s(self._serial))

    def reset(self):
        if self._reset_error is not None:
            raise self._reset_error
        self.resets += 1


def scan(*devs, note=None):
    return lambda vid, pid: d.UsbScan(devices=devs, note=note)


def test_lists_only_matching_ids_sorted_with_usb_details():
    ports = [port("/dev/ttyACM1", serial="SN2", location="1-1.3:1.0"), port("/dev/ttyACM0"),
             port("/dev/ttyUSB0", vid=0x0403, pid=0x6001)]
    boards = d.list_boards(comports=lambda: ports, usb_find=scan(FakeDev(), FakeDev(ports=(1, 3), serial="SN2")))
    assert [b.port for b in boards] == ["/dev/ttyACM0", "/dev/ttyACM1"]
    b0 = boards[0]
    assert (b0.serial_number, b0.vid, b0.pid, b0.location) == ("SN1", 0x058B, 0x0058, "1-1.2:1.0")
    assert b0.usb.serial_number == "SN1" and b0.usb.usb_version == "2.0" and b0.usb.bus == 1
    assert b0.usb.speed.startswith("full") and b0.usb_note is None
    assert boards[1].usb.port_numbers == (1, 3)
    j = b0.to_json()
    assert j["vid"] == "0x058B" and j["usb"]["port_numbers"] == [1, 2]


def test_no_matching_port_does_not_probe_usb():
    def boom(vid, pid):
        raise AssertionError("usb probed")
    assert d.list_boards(comports=lambda: [port("/dev/ttyUSB0", vid=1, pid=2)], usb_find=boom) == []


def test_configurable_ids():
    boards = d.list_boards(comports=lambda: [port("/dev/x", vid=0x1234, pid=0x5678)], usb_find=scan(),
                           vid=0x1234, pid=0x5678)
    assert [b.port for b in boards] == ["/dev/x"]
    with pytest.raises(ValueError, match="vid"):
        d.list_boards(comports=lambda: [], vid=0x10000)


def test_missing_libusb_degrades_to_a_note():
    boards = d.list_boards(comports=lambda: [port("/dev/ttyACM0")], usb_find=scan(note="libusb not available: x"))
    assert boards[0].usb is None and "libusb" in boards[0].usb_note


def test_permission_denied_on_strings_gives_udev_note_and_location_match():
    dev = FakeDev(strings_error=ValueError("The device has no langid (permission issue, no string descriptors "
                                           "supported or device error)"))
    b = d.list_boards(comports=lambda: [port("/dev/ttyACM0")], usb_find=scan(dev))[0]
    assert b.usb is not None and b.usb.serial_number is None and b.usb.bus == 1
    assert "udev" in b.usb_note


def test_serial_match_when_location_is_not_linux_style():
    b = d.list_boards(comports=lambda: [port("COM5", location=None)], usb_find=scan(FakeDev(ports=(4,))))[0]
    assert b.usb is not None and b.usb.port_numbers == (4,)


def test_unmatched_usb_device_is_explained():
    b = d.list_boards(comports=lambda: [port("/dev/ttyACM0")], usb_find=scan(FakeDev(ports=(9,), serial="other")))[0]
    assert b.usb is None and "no USB device" in b.usb_note


@pytest.mark.parametrize("make_error, pattern", [
    (lambda core: core.NoBackendError("No backend available"), "libusb not available"),
    (lambda core: core.USBError("denied", errno=errno.EACCES), "permission.*udev"),
    (lambda core: core.USBError("io", errno=errno.EIO), "USB error"),
])
def test_find_usb_devices_turns_pyusb_failures_into_notes(monkeypatch, make_error, pattern):
    import usb.core

    def find(**kwargs):
        raise make_error(usb.core)
    monkeypatch.setattr(usb.core, "find", find)
    result = d.find_usb_devices(d.POSITION2GO_VID, d.POSITION2GO_PID)
    assert result.devices == () and re.search(pattern, result.note)


def test_find_usb_devices_passes_ids(monkeypatch):
    import usb.core
    seen = {}

    def find(**kwargs):
        seen.update(kwargs)
        return iter([FakeDev()])
    monkeypatch.setattr(usb.core, "find", find)
    result = d.find_usb_devices(0x058B, 0x0058)
    assert len(result.devices) == 1 and result.note is None
    assert seen == {"find_all": True, "idVendor": 0x058B, "idProduct": 0x0058}


@given(st.integers(1, 255), st.lists(st.integers(1, 15), min_size=1, max_size=6), st.integers(0, 3))
def test_parse_usb_location_roundtrip(bus, ports, iface):
    loc = f"{bus}-{'.'.join(map(str, ports))}:1.{iface}"
    assert d.parse_usb_location(loc) == (bus, tuple(ports))


@pytest.mark.parametrize("text", [None, "", "COM5", "usb-1", "1-", "abc-1.2"])
def test_parse_usb_location_rejects_other_forms(text):
    assert d.parse_usb_location(text) is None


# --- select_port ----------------------------------------------------------------------------------------------------
B1 = d.BoardInfo("/dev/ttyACM0", "SN1", 0x058B, 0x58, "IFX", "1-1:1.0")
B2 = d.BoardInfo("/dev/ttyACM1", "SN2", 0x058B, 0x58, "IFX", "1-2:1.0")


def test_select_port_explicit_single_and_by_serial():
    assert d.select_port([B1, B2], port="/dev/custom") == "/dev/custom"
    assert d.select_port([B1]) == "/dev/ttyACM0"
    assert d.select_port([B1, B2], serial_number="SN2") == "/dev/ttyACM1"


def test_select_port_refuses_to_guess():
    with pytest.raises(d.DiscoveryError, match="2 Position2Go boards.*ttyACM0.*ttyACM1"):
        d.select_port([B1, B2])
    with pytest.raises(d.DiscoveryError, match="no Position2Go board found"):
        d.select_port([])
    with pytest.raises(d.DiscoveryError, match="serial number 'SN9'.*SN1"):
        d.select_port([B1, B2], serial_number="SN9")


def test_select_port_lists_when_not_given():
    assert d.select_port(comports=lambda: [port("/dev/ttyACM3")], usb_find=scan()) == "/dev/ttyACM3"


# --- usb_reset ------------------------------------------------------------------------------------------------------
def test_usb_reset_resets_the_matching_board_only():
    a, b = FakeDev(serial="SN1"), FakeDev(serial="SN2", ports=(1, 3))
    details = d.usb_reset("SN2", usb_find=scan(a, b))
    assert (a.resets, b.resets) == (0, 1) and details.serial_number == "SN2"


def test_usb_reset_enodev_after_reset_counts_as_done():
    dev = FakeDev(reset_error=FakeUsbError(errno.ENODEV))
    assert d.usb_reset("SN1", usb_find=scan(dev)).serial_number == "SN1"


@pytest.mark.parametrize("find, pattern", [
    (scan(note="libusb not available: install libusb-1.0"), "libusb"),
    (scan(), "no USB device 058b:0058"),
    (scan(FakeDev(serial="SN2")), "no Position2Go with serial number 'SN1'"),
    (scan(FakeDev(strings_error=ValueError("no langid"))), "udev"),
    (scan(FakeDev(), FakeDev()), "2 USB devices"),
    (scan(FakeDev(reset_error=FakeUsbError(errno.EACCES))), "permission.*udev"),
    (scan(FakeDev(reset_error=FakeUsbError(errno.EIO))), "reset of 'SN1' failed"),
])
def test_usb_reset_errors_are_actionable(find, pattern):
    with pytest.raises(d.DiscoveryError, match=pattern):
        d.usb_reset("SN1", usb_find=find)


def test_usb_reset_validates_serial():
    with pytest.raises(ValueError, match="serial_number"):
        d.usb_reset("", usb_find=scan())
