"""Driver robustness without a pty: fake serial objects and a fake clock, so timeouts cost no real time.

Property: whatever bytes the device sends (random, or the emulator's replies with random corruption), the driver
raises only radar_hal errors, never hangs (the fake clock advances on every empty read), and a clean device
after corruption is served again.
"""
import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from radar_hal.config import ChirpConfig
from radar_hal.driver import Position2Go
from radar_hal.emulator import Position2GoEmulator
from radar_hal.emulator_frames import TestPattern
from radar_hal.errors import RadarHalError

FUZZ = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
POLL_S = 0.02


class FakeClock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


class RandomDevice:
    """Answers anything with a fixed stream of bytes, then silence."""

    def __init__(self, data: bytes, clock: FakeClock, chunk: int):
        self.data, self.clock, self.chunk, self.pos = data, clock, chunk, 0
        self.written = bytearray()

    @property
    def in_waiting(self):
        return min(self.chunk, len(self.data) - self.pos)

    def read(self, n):
        if self.pos >= len(self.data):
            self.clock.t += POLL_S
            return b""
        out = self.data[self.pos:self.pos + min(n, self.chunk)]
        self.pos += len(out)
        self.clock.t += 1e-4
        return out

    def write(self, b):
        self.written += b
        self.clock.t += 1e-5
        return len(b)

    def reset_input_buffer(self):
        pass

    def close(self):
        pass


class CorruptingLink(RandomDevice):
    """The emulator behind a serial port whose device→host bytes are corrupted at a given rate."""

    def __init__(self, emu: Position2GoEmulator, clock: FakeClock, rng: np.random.Generator, rate: float):
        super().__init__(b"", clock, 4096)
        self.emu, self.rng, self.rate = emu, rng, rate
        self.buf = bytearray()

    def _pump(self):
        self.emu.poll()
        out = bytearray(self.emu.read_output())
        if out and self.rate:
            hits = self.rng.random(len(out)) < self.rate
            for i in np.flatnonzero(hits):
                out[i] = int(self.rng.integers(0, 256))
        self.buf += out

    @property
    def in_waiting(self):
        self._pump()
        return len(self.buf)

    def read(self, n):
        self._pump()
        if not self.buf:
            deadline = self.emu.next_deadline()
            self.clock.t = min(deadline, self.clock.t + POLL_S) if deadline and deadline > self.clock.t \
                else self.clock.t + POLL_S
            return b""
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out

    def write(self, b):
        self.clock.t += 1e-5
        self.emu.receive(bytes(b))
        return len(b)


def driver(dev, clock):
    return Position2Go("fake", serial_factory=lambda port, **kw: dev, clock=clock, timeout_s=0.1,
                       deaf_timeout_s=0.25, reconnect=False, retries=2)


@FUZZ
@given(st.binary(max_size=600), st.integers(1, 64))
def test_random_device_bytes_raise_only_radar_hal_errors(data, chunk):
    clock = FakeClock()
    dev = RandomDevice(data, clock, chunk)
    p = driver(dev, clock)
    try:
        p.open()
        p.frame_format()
        p.get_frame(wait=True)
    except RadarHalError:
        pass
    assert clock.t - 1000.0 < 60  # bounded: every wait has a deadline


@FUZZ
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0005, 0.002, 0.01, 0.05]))
def test_corrupted_emulator_replies_raise_only_radar_hal_errors_and_recover(seed, rate):
    clock = FakeClock()
    emu = Position2GoEmulator(clock=clock, deaf_timeout_s=0.2, seed=seed % 1000)
    link = CorruptingLink(emu, clock, np.random.default_rng(seed), rate)
    p = driver(link, clock)
    for _ in range(6):
        try:
            if not p.is_open:
                p.open()
            p.configure(ChirpConfig(chirps_per_frame=1, samples_per_chirp=32))
            p.get_frame(wait=True)
        except RadarHalError:
            pass
    # a clean line afterwards: the driver gets back in sync (it may first need to wait out the deaf state)
    link.rate = 0.0
    if not p.is_open:
        p.open()
    p.configure(ChirpConfig(chirps_per_frame=1, samples_per_chirp=32))
    f = p.get_frame(wait=True)
    assert f is not None and f.frame.codes.shape == (1, 2, 2, 32)


class BabblingDevice(RandomDevice):
    """Sends an endless stream: valid payload messages that are never followed by a status, or plain noise."""

    def __init__(self, clock, unit: bytes):
        super().__init__(b"", clock, 4096)
        self.unit = unit

    @property
    def in_waiting(self):
        return len(self.unit)

    def read(self, n):
        self.clock.t += 1e-3
        return self.unit


def test_babbling_device_cannot_keep_a_request_alive():
    from radar_hal.protocol import encode_payload_message
    for unit in (encode_payload_message(1, b"\x31\x00\x10\x00\x00\x00"), b"\x00\x11\x22\x33" * 8):
        clock = FakeClock()
        p = driver(BabblingDevice(clock, unit), clock)
        try:
            p.open()
        except RadarHalError:
            pass
        assert clock.t - 1000.0 < 60


@FUZZ
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0005, 0.002, 0.01]), st.sampled_from([1, 4, None]))
@example(1149, 0.002, 1)  # a corrupted min-frame-interval reply once set a 51-minute trigger interval
@example(27848506, 0.01, 4)  # a corrupted frame-number field (4 → 128): undetectable, not a duplicate
def test_corrupted_replies_to_a_pipelined_stream_raise_only_radar_hal_errors_and_recover(seed, rate, depth):
    """Requests queued ahead while replies are corrupted: only radar_hal errors, bounded time, no authentic frame is
    delivered twice within a stream, and a clean line afterwards streams again.

    Without a CRC a corrupted frame-number field cannot be detected, so uniqueness is asserted over the frames whose
    number and samples are exactly what the board sent (the authentic ones)."""
    clock = FakeClock()
    pattern, sent = TestPattern(seed % 1000), {}

    def source(config, number, t_s):
        codes = pattern(config, number, t_s)
        sent.setdefault(number, []).append(np.array(codes, copy=True))
        return codes

    def authentic(frame):
        return any(np.array_equal(frame.codes, c) for c in sent.get(frame.frame_number, ()))

    emu = Position2GoEmulator(source, clock=clock, deaf_timeout_s=0.2, seed=seed % 1000)
    link = CorruptingLink(emu, clock, np.random.default_rng(seed), rate)
    p = Position2Go("fake", serial_factory=lambda port, **kw: link, clock=clock, timeout_s=0.1,
                    deaf_timeout_s=0.25, reconnect=False, retries=2, pipeline_depth=depth)
    for _ in range(3):
        try:
            if not p.is_open:
                p.open()
            p.configure(ChirpConfig(chirps_per_frame=1, samples_per_chirp=32))
            sent.clear()
            it = p.stream()
            try:
                frames = [next(it).frame for _ in range(15)]
                numbers = [f.frame_number for f in frames if authentic(f)]
                assert len(set(numbers)) == len(numbers)
            finally:
                it.close()
        except RadarHalError:
            pass
    assert clock.t - 1000.0 < 600
    link.rate = 0.0
    if not p.is_open:
        p.open()
    p.configure(ChirpConfig(chirps_per_frame=1, samples_per_chirp=32))
    it = p.stream()
    frames = [next(it) for _ in range(5)]
    it.close()
    numbers = [f.frame.frame_number for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == 5 and not emu.triggered
