"""Field checks shared by the Position2Go message codecs (``radar_base``, ``endpoint0``, ``rf_config``,
``target_detection``): a reply's message code and exact length (MalformedReply otherwise), range-checked unsigned and
signed integers for request fields (ValueError), and NUL-terminated latin-1 strings.
"""
from __future__ import annotations

import numpy as np

from ..errors import MalformedReply


def check_payload(payload: bytes, code: int, name: str, *, length: int | None = None, min_length: int | None = None):
    if not payload:
        raise MalformedReply(f"{name}: empty payload")
    if payload[0] != code:
        raise MalformedReply(f"{name}: message code 0x{payload[0]:02X}, expected 0x{code:02X}")
    if length is not None and len(payload) != length:
        raise MalformedReply(f"{name}: payload length {len(payload)}, expected {length}")
    if min_length is not None and len(payload) < min_length:
        raise MalformedReply(f"{name}: payload length {len(payload)}, expected at least {min_length}")


def check_uint(value, bits: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < (1 << bits):
        raise ValueError(f"{name} must be an integer within 0…{(1 << bits) - 1}, got {value!r}")
    return int(value)


def check_int(value, bits: int, name: str) -> int:
    lim = 1 << (bits - 1)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not -lim <= value < lim:
        raise ValueError(f"{name} must be an integer within {-lim}…{lim - 1}, got {value!r}")
    return int(value)


def cstring(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("latin-1")
