"""One radar frame as the Position2Go delivers it: raw 12-bit I/Q ADC codes plus header and stamp."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class RadarFrame:
    """A frame of raw ADC codes.

    Attributes:
        frame_number: the device's frame counter (uint16 on the board; wraps).
        timestamp_s: the frame's acquisition mid-point (halfway between its first chirp's start and its last
            chirp's end) on the host monotonic clock, as estimated by ``radar_hal.timebase``, s
            (hw_docs/frames.md §8).
        codes: uint16 array ``(chirps, rx, 2, samples)`` in wire order — per chirp, per contained RX antenna,
            the N I codes then the N Q codes; values 0…4095.
        rx_mask: the frame's rx_mask header byte (3 = both antennas).
        arrival_s: host monotonic time the frame message finished arriving, s (None where there was no arrival,
            e.g. a frame built by hand).
    """

    frame_number: int
    timestamp_s: float
    codes: np.ndarray
    rx_mask: int = 3
    arrival_s: float | None = None

    def __post_init__(self):
        c = np.asarray(self.codes)
        if c.ndim != 4 or c.shape[2] != 2:
            raise ValueError(f"codes must have shape (chirps, rx, 2, samples), got {c.shape}")
        if not np.issubdtype(c.dtype, np.integer):
            raise ValueError(f"codes must be integer ADC codes, got dtype {c.dtype}")

    @property
    def num_chirps(self) -> int:
        return self.codes.shape[0]

    @property
    def num_rx(self) -> int:
        return self.codes.shape[1]

    @property
    def num_samples(self) -> int:
        return self.codes.shape[3]

    def iq(self) -> np.ndarray:
        """Complex cube ``(rx, chirps, samples)`` = I + jQ in ADC codes (float64, DC not removed)."""
        c = self.codes.astype(np.float64)
        return np.transpose(c[:, :, 0, :] + 1j * c[:, :, 1, :], (1, 0, 2))
