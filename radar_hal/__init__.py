"""Device layer for the Infineon Position2Go radar: chirp configuration, frames, protocol codec, driver, emulator.

Does not import ``mifly`` or ``calibration``. Heavier parts load on first use:
``radar_hal.driver.Position2Go`` (host driver), ``radar_hal.emulator.Position2GoEmulator`` (device logic) and
``radar_hal.pty_server.PtyServer`` (serves an emulator on a pseudo-terminal).
"""
from .config import ChirpConfig
from .errors import (BusyError, DeviceGone, DeviceStatusError, NotAPosition2Go, ProtocolError, RadarHalError,
                     ReadTimeout, VerificationError)
from .frame import RadarFrame

__all__ = ["ChirpConfig", "RadarFrame", "RadarHalError", "ProtocolError", "DeviceStatusError", "BusyError",
           "ReadTimeout", "NotAPosition2Go", "DeviceGone", "VerificationError", "Position2Go", "StreamedFrame",
           "StreamStats", "Position2GoEmulator", "PtyServer"]

_LAZY = {"Position2Go": "driver", "StreamedFrame": "streaming", "StreamStats": "streaming",
         "Position2GoEmulator": "emulator", "PtyServer": "pty_server"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'radar_hal' has no attribute {name!r}")
