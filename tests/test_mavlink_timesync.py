"""TimeSync: offset, drift and jitter from synthetic TIMESYNC exchanges with delays, outliers and a reboot."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.core.timesync import NotSynced, TimeSync

OFFSET_S = -812.345678   # FC booted long after the host
DRIFT = 45e-6            # FC clock 45 ppm fast


def fc_clock(t_host):
    return t_host + OFFSET_S + DRIFT * (t_host - 1000.0)


def exchanges(n, period_s=0.2, seed=0, outlier_every=7):
    """(sent, t_fc, received): exponential one-way delays (mean 0.3 ms), every 7th with a 15 ms one-sided delay."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        sent = 1000.0 + k * period_s
        up = 1e-4 + rng.exponential(3e-4)
        down = 1e-4 + rng.exponential(3e-4)
        if outlier_every and k % outlier_every == 3:
            up += 0.015                       # queued on the way there only: an asymmetric outlier
        yield sent, fc_clock(sent + up), sent + up + down


def test_not_synced_until_min_samples():
    ts = TimeSync(min_samples=3)
    with pytest.raises(NotSynced):
        ts.host_to_fc_s(0.0)
    for ex in list(exchanges(2)):
        ts.add_exchange(*ex)
    assert not ts.synced
    ts.add_exchange(*next(exchanges(3, seed=1)))
    assert ts.synced


def test_offset_drift_and_jitter_from_noisy_exchanges():
    ts = TimeSync()
    for ex in exchanges(600):                 # 2 minutes at 5 Hz
        ts.add_exchange(*ex)
    t = 1000.0 + 600 * 0.2
    assert abs(ts.host_to_fc_s(t) - fc_clock(t)) < 1e-4
    assert ts.drift_ppm == pytest.approx(45.0, abs=3.0)
    assert 1e-6 < ts.jitter_s < 5e-4
    s = ts.summary()
    assert s["synced"] and s["used"] < s["samples"]   # the high-RTT half and outliers are left out


def test_without_drift_term_the_error_would_grow():
    ts = TimeSync(drift_min_span_s=1e9)        # drift never fitted
    for ex in exchanges(600):
        ts.add_exchange(*ex)
    t_future = 1000.0 + 600 * 0.2 + 30.0       # 30 s after the last exchange
    err_fixed = abs(ts.host_to_fc_s(t_future) - fc_clock(t_future))
    ts2 = TimeSync()
    for ex in exchanges(600):
        ts2.add_exchange(*ex)
    err_drift = abs(ts2.host_to_fc_s(t_future) - fc_clock(t_future))
    assert err_drift < 2e-4 < err_fixed


def test_refuses_long_round_trips():
    ts = TimeSync(max_rtt_s=0.01)
    assert not ts.add_exchange(0.0, OFFSET_S, 0.02)
    assert not ts.add_exchange(0.0, OFFSET_S, -0.001)
    assert ts.refused == 2 and ts.num_samples == 0


def test_restart_after_the_fc_clock_jumps():
    ts = TimeSync()
    for ex in exchanges(50, outlier_every=0):
        ts.add_exchange(*ex)
    before = ts.offset_s
    # FC reboots: its clock restarts near 0
    for k in range(10):
        sent = 1100.0 + 0.2 * k
        ts.add_exchange(sent, 0.5 + 0.2 * k + 2e-4, sent + 4e-4)
    assert ts.restarts == 1
    assert ts.offset_s == pytest.approx(0.5 - 1100.0, abs=1e-3)
    assert abs(before - ts.offset_s) > 100


def test_a_few_wild_samples_do_not_move_the_estimate():
    ts = TimeSync()
    for ex in exchanges(100, outlier_every=0):
        ts.add_exchange(*ex)
    t = 1020.0
    good = ts.host_to_fc_s(t)
    for k in range(3):                          # 3 < jump_count: not a reboot
        ts.add_exchange(1020.0 + k * 0.2, 5.0, 1020.0 + k * 0.2 + 1e-3)
    assert ts.host_to_fc_s(t) == pytest.approx(good, abs=1e-6)
    assert ts.restarts == 0


_ROUND_TRIP = TimeSync()
for _ex in exchanges(200, outlier_every=0):
    _ROUND_TRIP.add_exchange(*_ex)


@settings(max_examples=100)
@given(st.floats(0.0, 1e6, allow_nan=False))
def test_host_fc_round_trip(t):
    ts = _ROUND_TRIP
    assert ts.fc_to_host_s(ts.host_to_fc_s(t)) == pytest.approx(t, abs=1e-6)


def test_usec_is_an_integer_on_the_fc_clock():
    ts = TimeSync()
    for ex in exchanges(20, outlier_every=0):
        ts.add_exchange(*ex)
    us = ts.host_to_fc_usec(1003.0)
    assert isinstance(us, int)
    assert abs(us - fc_clock(1003.0) * 1e6) < 200
    with pytest.raises(ValueError):
        ts.host_to_fc_usec(0.0)                 # before the FC booted


def test_bad_arguments():
    with pytest.raises(ValueError, match="max_rtt_s"):
        TimeSync(max_rtt_s=0)
    with pytest.raises(ValueError, match="t_fc_s"):
        TimeSync().add_exchange(0.0, float("nan"), 0.001)


def _simulated_clock_exchanges(ts, t_step_s=40.0, rate_after=0.97):
    """TIMESYNC exchanges every 0.2 s with a simulated autopilot whose clock runs at host rate, then from
    ``t_step_s`` at ``rate_after`` (PX4 SITL's clock slowing with the computer's load), 1 ms round trips."""
    fc = lambda t: t if t < t_step_s else t_step_s + rate_after * (t - t_step_s)  # noqa: E731
    for k in range(int(60.0 / 0.2)):
        t = 0.2 * k
        ts.add_exchange(t, fc(t + 0.0005), t + 0.001)
    return fc


def test_a_short_window_follows_a_simulated_clock_whose_rate_changes():
    """--timesync-window-s: the 30-s default fits a crystal's steady rate; 20 s after a 3 % rate step it still puts
    the autopilot's samples about 50 ms off, where a 3-s window is within a few milliseconds."""
    from mifly.core.timesync import TimeSync
    from mifly.field.sitl.loop import SITL_TIMESYNC_WINDOW_S

    errors = {}
    for window in (30.0, SITL_TIMESYNC_WINDOW_S):
        ts = TimeSync(window_s=window)
        fc = _simulated_clock_exchanges(ts)
        t_host = 59.8  # a sample stamped by the autopilot now, mapped back to the host's clock
        errors[window] = abs(ts.fc_to_host_s(fc(t_host)) - t_host)
    assert errors[30.0] > 0.03 and errors[SITL_TIMESYNC_WINDOW_S] < 0.005, errors
