"""Packed-sample bit streams of Position2Go frame messages (vectorized; no Python loop per sample).

Each sample occupies ``bits`` bits of a continuous little-endian bit stream, first sample in the lowest bits
(position2go-protocol.md §4.1). For 12 bits every pair (s0, s1) becomes the 3 bytes of ``s0 | s1 << 12`` LE.
"""
from __future__ import annotations

import numpy as np


def packed_size(n_samples: int, bits: int = 12) -> int:
    """Bytes needed for ``n_samples`` samples of ``bits`` bits: ceil(n·bits/8)."""
    return (n_samples * bits + 7) // 8


def pack_12bit(codes) -> bytes:
    """Pack unsigned 12-bit codes (any shape, flattened in C order) into the wire bit stream.

    ValueError if a code is outside 0…4095. An odd count ends with one byte holding the last code's high
    nibble in its low half (the high half is 0).
    """
    c = np.asarray(codes)
    if c.size and not np.issubdtype(c.dtype, np.integer):
        raise ValueError(f"codes must be integers, got dtype {c.dtype}")
    flat = c.reshape(-1)
    n = flat.size
    if n and (int(flat.min()) < 0 or int(flat.max()) > 0xFFF):
        raise ValueError("codes must be within 0…4095")
    c = flat.astype(np.uint32)
    if n % 2:
        c = np.concatenate([c, np.zeros(1, np.uint32)])
    pairs = c.reshape(-1, 2)
    word = pairs[:, 0] | (pairs[:, 1] << 12)
    out = np.empty((pairs.shape[0], 3), np.uint8)
    out[:, 0] = word & 0xFF
    out[:, 1] = (word >> 8) & 0xFF
    out[:, 2] = (word >> 16) & 0xFF
    return out.tobytes()[:packed_size(n)]


def unpack_12bit(data, n: int) -> np.ndarray:
    """Unpack ``n`` 12-bit codes from ``data`` (bytes-like, at least ceil(1.5·n) bytes) → uint16 ``(n,)``."""
    need = packed_size(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    raw = np.frombuffer(data, np.uint8)
    if raw.size < need:
        raise ValueError(f"data holds {raw.size} bytes, {need} needed for {n} 12-bit samples")
    pairs = (n + 1) // 2
    if 3 * pairs > raw.size:
        raw = np.concatenate([raw[:need], np.zeros(3 * pairs - need, np.uint8)])
    b = raw[:3 * pairs].reshape(pairs, 3).astype(np.uint16)
    out = np.empty((pairs, 2), np.uint16)
    np.bitwise_or(b[:, 0], (b[:, 1] & 0x0F) << 8, out=out[:, 0])
    np.bitwise_or(b[:, 1] >> 4, b[:, 2] << 4, out=out[:, 1])
    return out.reshape(-1)[:n]


def pack_bits(codes, bits: int) -> bytes:
    """Pack unsigned codes of any width 1…16 bits into the little-endian bit stream (generic, slower path)."""
    if not 1 <= bits <= 16:
        raise ValueError(f"bits must be within 1…16, got {bits}")
    if bits == 12:
        return pack_12bit(codes)
    c = np.asarray(codes).reshape(-1).astype(np.int64)
    if c.size and (c.min() < 0 or c.max() >= 1 << bits):
        raise ValueError(f"codes must be within 0…{(1 << bits) - 1}")
    bitarr = ((c[:, None] >> np.arange(bits)) & 1).astype(np.uint8).reshape(-1)
    return np.packbits(bitarr, bitorder="little").tobytes()


def unpack_bits(data, n: int, bits: int) -> np.ndarray:
    """Unpack ``n`` codes of ``bits`` bits (1…16) from the little-endian bit stream → uint16 ``(n,)``."""
    if not 1 <= bits <= 16:
        raise ValueError(f"bits must be within 1…16, got {bits}")
    if bits == 12:
        return unpack_12bit(data, n)
    need = packed_size(n, bits)
    raw = np.frombuffer(data, np.uint8)
    if raw.size < need:
        raise ValueError(f"data holds {raw.size} bytes, {need} needed for {n} {bits}-bit samples")
    bitarr = np.unpackbits(raw[:need], bitorder="little")[:n * bits].reshape(n, bits).astype(np.uint16)
    return (bitarr << np.arange(bits, dtype=np.uint16)).sum(axis=1, dtype=np.uint16)
