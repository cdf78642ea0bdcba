"""Frame data message (RBAS code 0x00): 18-byte header plus packed samples ↔ header and code cube.

Layout (position2go-protocol.md §4.1): u8 0x00, u32 frame_number, u32 num_chirps, u8 num_rx_antennas,
u32 num_samples_per_chirp, u8 rx_mask, u8 data_format, u8 adc_resolution, u8 interleaved_rx, samples.
Sample order for ``data_format`` 1 (P2G), ``interleaved_rx`` 0: per chirp, per contained antenna, N I codes
then N Q codes — exactly a C-ordered ``(chirps, rx, 2, samples)`` array.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ..errors import MalformedReply, UnsupportedFrameLayout
from .packing import pack_bits, packed_size, unpack_bits

FRAME_CODE = 0x00
FRAME_HEADER_LEN = 18
_HDR = struct.Struct("<BIIBIBBBB")

DATA_FORMAT_REAL, DATA_FORMAT_IQ_BLOCKS, DATA_FORMAT_IQ_INTERLEAVED = 0, 1, 2


@dataclass(frozen=True)
class FrameHeader:
    frame_number: int
    num_chirps: int
    num_rx: int
    num_samples: int
    rx_mask: int
    data_format: int = DATA_FORMAT_IQ_BLOCKS
    adc_resolution: int = 12
    interleaved_rx: int = 0

    @property
    def signal_parts(self) -> int:
        """1 for real data, 2 for complex (I and Q)."""
        return 1 if self.data_format == DATA_FORMAT_REAL else 2

    @property
    def total_samples(self) -> int:
        return self.num_chirps * self.num_samples * self.num_rx * self.signal_parts

    @property
    def payload_length(self) -> int:
        """The exact payload length L this header implies."""
        return FRAME_HEADER_LEN + packed_size(self.total_samples, self.adc_resolution)

    def encode(self) -> bytes:
        return _HDR.pack(FRAME_CODE, self.frame_number, self.num_chirps, self.num_rx, self.num_samples,
                         self.rx_mask, self.data_format, self.adc_resolution, self.interleaved_rx)


def decode_frame_header(payload: bytes) -> FrameHeader:
    """Header of a frame message; MalformedReply if the code, header fields or exact length do not match."""
    if len(payload) < FRAME_HEADER_LEN or payload[0] != FRAME_CODE:
        raise MalformedReply(f"frame message: needs code 0x00 and ≥ {FRAME_HEADER_LEN} bytes, got"
                             f" {len(payload)} byte(s) starting {bytes(payload[:1]).hex()}")
    hdr = FrameHeader(*_HDR.unpack_from(payload, 0)[1:])
    if hdr.data_format not in (0, 1, 2):
        raise MalformedReply(f"frame message: data_format {hdr.data_format} is not 0, 1 or 2")
    if not 1 <= hdr.adc_resolution <= 16:
        raise MalformedReply(f"frame message: adc_resolution {hdr.adc_resolution} is not within 1…16")
    if hdr.num_chirps == 0 or hdr.num_samples == 0 or hdr.num_rx == 0:
        raise MalformedReply(f"frame message: empty frame {hdr}")
    if len(payload) != hdr.payload_length:
        raise MalformedReply(f"frame message: payload length {len(payload)}, header implies {hdr.payload_length}")
    return hdr


def decode_frame_message(payload: bytes) -> tuple[FrameHeader, np.ndarray]:
    """Decode a frame payload → (header, codes uint16 ``(chirps, rx, parts, samples)``), parts = 2 for I/Q.

    Vectorized: one numpy pass over the bit stream. MalformedReply for a bad header or a length that does not
    match the header exactly (the Infineon host library silently drops such frames; we report them);
    UnsupportedFrameLayout for ``interleaved_rx`` ≠ 0.
    """
    hdr = decode_frame_header(payload)
    if hdr.interleaved_rx:
        raise UnsupportedFrameLayout("frame message: interleaved_rx ≠ 0 is not documented for Position2Go")
    flat = unpack_bits(memoryview(payload)[FRAME_HEADER_LEN:], hdr.total_samples, hdr.adc_resolution)
    parts = hdr.signal_parts
    if hdr.data_format == DATA_FORMAT_IQ_INTERLEAVED:
        codes = flat.reshape(hdr.num_chirps, hdr.num_rx, hdr.num_samples, 2).transpose(0, 1, 3, 2)
        codes = np.ascontiguousarray(codes)
    else:
        codes = flat.reshape(hdr.num_chirps, hdr.num_rx, parts, hdr.num_samples)
    return hdr, codes


def decode_frame_iq(payload: bytes) -> tuple[FrameHeader, np.ndarray]:
    """Decode a complex-data frame payload → (header, complex128 cube ``(rx, chirps, samples)`` = I + jQ in ADC
    codes, DC not removed). MalformedReply for real-only data (data_format 0)."""
    hdr, codes = decode_frame_message(payload)
    if hdr.signal_parts != 2:
        raise MalformedReply("frame message: real-only data has no I/Q cube")
    c = codes.astype(np.float64)
    return hdr, np.ascontiguousarray((c[:, :, 0, :] + 1j * c[:, :, 1, :]).transpose(1, 0, 2))


def encode_frame_message(frame_number: int, codes, *, rx_mask: int = 3, adc_resolution: int = 12,
                         data_format: int = DATA_FORMAT_IQ_BLOCKS) -> bytes:
    """Frame payload for ``codes`` uint ``(chirps, rx, parts, samples)`` (parts 2, or 1 for real data)."""
    c = np.asarray(codes)
    if c.ndim != 4 or c.shape[2] not in (1, 2):
        raise ValueError(f"codes must have shape (chirps, rx, 1|2, samples), got {c.shape}")
    if (c.shape[2] == 1) != (data_format == DATA_FORMAT_REAL):
        raise ValueError(f"data_format {data_format} does not match codes with {c.shape[2]} part(s)")
    hdr = FrameHeader(frame_number & 0xFFFFFFFF, c.shape[0], c.shape[1], c.shape[3], rx_mask, data_format,
                      adc_resolution, 0)
    body = c.transpose(0, 1, 3, 2) if data_format == DATA_FORMAT_IQ_INTERLEAVED else c
    return hdr.encode() + pack_bits(body, adc_resolution)
