"""The frame time base: acquisition mid-points from arrivals, against synthetic arrival sequences with known truth."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from radar_hal.timebase import FrameTimebase, FrameTiming, LinkModel

LINK = LinkModel(readout_s=0.2e-3, latency_s=0.5e-3, bytes_per_s=1.2e6)
BYTES = 6168  # 16 chirps × 64 samples × 2 RX × I/Q, 12 bit, + 18-byte header + 6 bytes framing


def arrivals(n, *, period_s=0.011, drift_ppm=30.0, t0_s=100.0, jitter_s=0.5e-3, stalls=(), drops=(), seed=0,
             first_number=0, timing=None):
    """(frame_numbers, arrival_s, true_mid_s) of one trigger run: exponential host jitter on a 50 µs floor; each
    stall (at frame i, for s seconds) holds every frame due meanwhile until it ends; ``drops`` never arrive."""
    timing = timing or FrameTiming(epoch=0, frame_interval_s=period_s, acquisition_s=8e-3, link=LINK)
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    mid = t0_s + k * period_s * (1 + drift_ppm * 1e-6)
    arr = mid + timing.offset_s(BYTES) + 50e-6 + rng.exponential(jitter_s, n)
    for i, s in stalls:
        end = arr[i] + s
        arr[i:] = np.where(arr[i:] < end, end + 20e-6 * np.arange(n - i), arr[i:])
    arr = np.maximum.accumulate(arr)  # one reader: messages complete in order
    keep = np.setdiff1d(k, drops)
    return [(first_number + int(i)) % 65536 for i in keep], arr[keep], mid[keep]


def run(tb, numbers, arr, timing):
    return np.array([tb.stamp(fn, float(a), BYTES, timing) for fn, a in zip(numbers, arr)])


TIMING = FrameTiming(epoch=0, frame_interval_s=0.011, acquisition_s=8e-3, link=LINK)


def test_jitter_stalls_drops_wrap_and_drift_are_removed():
    stalls = [(300, 0.12), (1500, 0.3), (2200, 0.05)]
    drops = list(range(800, 830)) + [1000, 1002, 1999]
    numbers, arr, mid = arrivals(3000, stalls=stalls, drops=drops, first_number=65000, drift_ppm=-45.0)
    err = np.abs(run(FrameTimebase(), numbers, arr, TIMING) - mid)
    assert np.median(err) < 0.1e-3 and np.percentile(err, 99) < 0.5e-3, (np.median(err), np.percentile(err, 99))
    naive = np.abs(arr - TIMING.offset_s(BYTES) - mid)
    assert np.median(naive) > 3 * np.median(err)  # the fit is doing the work, not the offset alone


def test_stamp_is_never_after_the_frames_own_bound_and_period_follows_the_crystal():
    numbers, arr, mid = arrivals(2000, drift_ppm=40.0)
    tb = FrameTimebase()
    st_ = run(tb, numbers, arr, TIMING)
    assert np.all(st_ <= arr - TIMING.offset_s(BYTES))
    assert tb.period_s == pytest.approx(0.011 * (1 + 40e-6), rel=3e-6)


def test_unknown_interval_is_found_from_the_data():
    timing = FrameTiming(epoch=0, frame_interval_s=None, acquisition_s=8e-3, link=LINK)
    numbers, arr, mid = arrivals(1500, timing=timing)
    err = np.abs(run(FrameTimebase(), numbers, arr, timing) - mid)
    assert np.percentile(err[50:], 99) < 0.5e-3


def test_new_epoch_restarts_the_fit():
    n1, a1, m1 = arrivals(500, t0_s=100.0, seed=1)
    n2, a2, m2 = arrivals(500, t0_s=a1[-1] + 0.2, seed=2, first_number=0)  # counter reset by the restart
    tb = FrameTimebase()
    s1 = run(tb, n1, a1, TIMING)
    s2 = run(tb, n2, a2, FrameTiming(epoch=1, frame_interval_s=0.011, acquisition_s=8e-3, link=LINK))
    assert np.percentile(np.abs(s2[20:] - m2[20:]), 99) < 0.5e-3 and tb.resets == 0
    assert np.abs(s1 - m1).max() < 2e-3


def test_unreported_restart_is_detected_from_the_counter():
    """A replugged board restarts at frame 0 and the same epoch is reported (an old recording): detected."""
    n1, a1, _ = arrivals(700, seed=3)
    n2, a2, m2 = arrivals(300, t0_s=a1[-1] + 1.0, seed=4)
    tb = FrameTimebase()
    run(tb, n1, a1, TIMING)
    s2 = run(tb, n2, a2, TIMING)
    assert tb.resets == 1 and np.percentile(np.abs(s2[20:] - m2[20:]), 99) < 0.5e-3


def test_manual_frames_are_stamped_from_their_arrival_and_duplicates_repeat():
    manual = FrameTiming(epoch=None, acquisition_s=8e-3, link=LINK)
    tb = FrameTimebase()
    assert tb.stamp(0, 10.0, BYTES, manual) == 10.0 - manual.offset_s(BYTES)
    a = tb.stamp(7, 20.0, BYTES, TIMING)
    assert tb.stamp(7, 20.5, BYTES, TIMING) == a


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2 ** 31), first=st.integers(0, 65535), n=st.integers(2, 400),
       drift=st.floats(-80, 80))
def test_replay_of_the_same_arrivals_gives_bit_identical_stamps_within_bounds(seed, first, n, drift):
    numbers, arr, mid = arrivals(n, seed=seed, first_number=first, drift_ppm=drift)
    a = run(FrameTimebase(), numbers, arr, TIMING)
    b = run(FrameTimebase(), numbers, arr, TIMING)
    assert a.tobytes() == b.tobytes()
    assert np.all(a <= arr - TIMING.offset_s(BYTES)) and np.all(a > mid - 2e-3)


def test_timing_round_trips_and_validates():
    t = FrameTiming(epoch=3, frame_interval_s=0.02, acquisition_s=8e-3, link=LINK)
    assert FrameTiming.from_dict(t.to_dict()) == t
    assert FrameTiming.from_dict({}) == FrameTiming()
    for bad, name in [(dict(epoch=1.5), "epoch"), (dict(frame_interval_s=0.0), "frame_interval_s"),
                      (dict(acquisition_s=math.nan), "acquisition_s")]:
        with pytest.raises(ValueError, match=name):
            FrameTiming(**bad)
    with pytest.raises(ValueError, match="bytes_per_s"):
        LinkModel(bytes_per_s=0)
    with pytest.raises(ValueError, match="arrival_s"):
        FrameTimebase().stamp(0, math.inf, BYTES, t)
    with pytest.raises(ValueError, match="frame_number"):
        FrameTimebase().stamp(1.0, 1.0, BYTES, t)


def test_simulated_frames_carry_a_plausible_arrival_after_their_acquisition():
    from mifly.sim import Scenario, simulate_flight
    from mifly.sim.trajectory import trajectory_1d

    sc = Scenario(noise_free=True)
    fl = simulate_flight(sc, trajectory_1d(0, duration_s=0.5))
    for name, frames in fl.frames.items():
        end = fl.acquisition_start_s[name] + sc.config_for(name).frame_duration_s
        arrival = np.array([f.arrival_s for f in frames])
        stamp = np.array([f.timestamp_s for f in frames])
        assert np.all(arrival > end + sc.frame_latency_s) and np.all(arrival - end < 0.02)
        assert np.allclose(stamp, end - sc.config_for(name).frame_duration_s / 2 + sc.frame_latency_s, atol=1e-12)


def test_worked_timeline_of_frames_md_section_8():
    """hw_docs/frames.md §8's worked timeline, radar rows: the emulator's true instants and the stamp."""
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.protocol import FrameFormat, Rbas, StreamDecoder, encode_payload_message

    class Clock:
        t = 99.0

        def __call__(self):
            return self.t

    clock = Clock()
    rate = 6168 / 5.0e-3  # 1.2336 MB/s: 5.0 ms for the default frame message
    emu = Position2GoEmulator(clock=clock, readout_s=0.5e-3, link_latency_s=0.5e-3, link_bytes_per_s=rate)
    dec = StreamDecoder()

    def send(payload):
        emu.receive(encode_payload_message(1, payload))
        clock.t += 0.02
        dec.feed(emu.read_output())
        return dec.messages()

    send(Rbas.set_automatic_trigger(0))
    send(FrameFormat(64, 16, 3).encode())
    clock.t = 99.557
    emu.receive(encode_payload_message(1, Rbas.set_automatic_trigger(11_000)))
    for _ in range(41):  # frames 0…40, each requested as soon as the one before has arrived
        emu.receive(encode_payload_message(1, Rbas.get_frame_data(True)))
        while not any(getattr(m, "payload", b"x")[:1] == b"\x00" for m in dec.messages()):
            clock.t = emu.next_deadline()
            emu.poll()
            dec.feed(emu.read_output())
    a = emu.acquisitions[-1]
    assert a.index == 40 and a.frame_number == 40
    for got, want in ((a.start_s, 100.0), (a.mid_s, 100.004), (a.ready_s, 100.0085), (a.arrival_s, 100.014)):
        assert got == pytest.approx(want, abs=1e-9)

    link = LinkModel(readout_s=0.5e-3, latency_s=0.5e-3, bytes_per_s=rate)
    timing = FrameTiming(epoch=1, frame_interval_s=0.011, acquisition_s=16 * 500e-6, link=link)
    assert timing.offset_s(6168) == pytest.approx(0.010, abs=1e-12)
    tb = FrameTimebase()
    missed, late = 0.2e-3, 1.3e-3  # the path the model misses (latency_s); frame 40's own host delay
    for acq in emu.acquisitions:
        arrival = acq.arrival_s + missed + (late if acq.index == 40 else 0.0)
        stamp = tb.stamp(acq.frame_number, arrival, 6168, timing)
    assert arrival == pytest.approx(100.0155, abs=1e-9)
    assert arrival - timing.offset_s(6168) == pytest.approx(100.0055, abs=1e-9)
    assert stamp == pytest.approx(100.0042, abs=1e-9)
    assert stamp - missed == pytest.approx(a.mid_s, abs=1e-9)  # t_obs = timestamp_s − latency_s = t_mid


def test_a_host_running_a_constant_backlog_behind_does_not_move_the_stamps():
    """Frames 500…800 all arrive 12 ms late (two frames queued in the receive buffer): the fit stays."""
    numbers, arr, mid = arrivals(1200, seed=11)
    arr = arr.copy()
    arr[500:800] += 0.012
    tb = FrameTimebase()
    err = np.abs(run(tb, numbers, arr, TIMING) - mid)
    assert tb.resets == 0 and np.percentile(err[500:800], 99) < 0.5e-3
