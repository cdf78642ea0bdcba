"""The live loop's cheaper per-pair work gives the same answers as the straightforward code it replaced: the
attitude history's array buffer against a plain list model, the ODOMETRY frame mapping against the matrix product
(byte for byte), the velocity fit against its formula, and the pipeline's warm-up through a simulated pair."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.core.fix import NoFix
from mifly.core.frames import euler_to_matrix
from mifly.field.attitude import AttitudeHistory, AttitudeWindow
from mifly.field.mavlink.fc_frames import (FRD_FROM_RFU, _frd, fc_attitude_from_anchor, pose_covariance_21,
                                           quat_local_frd_from_body_frd, quality_from_covariance)
from mifly.field.mavlink.odometry import odometry_message
from mifly.field.velocity import fit_velocity


# ---------------------------------------------------------------- attitude history


def _naive_window(samples, t_query, history_s, future_s, max_gap_s):
    """The bracketing gap-free run of ``samples`` [(t, rpy, seq)] around ``t_query`` (no propagation): the
    reference the buffer must reproduce."""
    t = np.array([s[0] for s in samples])
    j = int(np.searchsorted(t, t_query, side="left"))
    if j >= t.size or (j == 0 and t[0] > t_query):
        return None
    lo = j - 1 if t[j] > t_query else j
    if t[j] - t[lo] > max_gap_s:
        return None
    start, end = lo, j
    while start > 0 and t[start] > t_query - history_s and t[start] - t[start - 1] <= max_gap_s:
        start -= 1
    while end + 1 < t.size and t[end] < t_query + future_s and t[end + 1] - t[end] <= max_gap_s:
        end += 1
    if end == start:
        if end + 1 < t.size and t[end + 1] - t[end] <= max_gap_s:
            end += 1
        elif start > 0 and t[start] - t[start - 1] <= max_gap_s:
            start -= 1
        else:
            return None
    return t[start:end + 1], np.array([s[1] for s in samples[start:end + 1]]), samples[start][2], samples[end][2]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.001, 0.06), min_size=3, max_size=700), st.floats(0.0, 1.0), st.floats(0.3, 3.0))
def test_history_windows_match_the_plain_model(steps, where, keep_s):
    """Any sample spacing (gaps included), any number of samples (the buffer grows and moves), any keep_s: every
    window is the plain model's over the samples still kept."""
    h = AttitudeHistory(keep_s=keep_s, max_gap_s=0.05, history_s=0.15)
    t = np.cumsum(steps)
    kept = []
    for i, ti in enumerate(t):
        rpy = np.array([0.01 * i, -0.02 * i, 0.3 + 1e-3 * i])
        assert h.add(ti, rpy, i, None)
        kept.append((float(ti), rpy, i))
        kept = [s for s in kept if s[0] >= ti - keep_s]
    assert len(h) == len(kept) and h.latest_s == kept[-1][0]
    tq = kept[0][0] + where * (kept[-1][0] - kept[0][0])
    got = h.window(tq)
    ref = _naive_window(kept, tq, 0.15, 0.15, 0.05)
    if ref is None:
        assert isinstance(got, NoFix)
    else:
        assert isinstance(got, AttitudeWindow)
        np.testing.assert_array_equal(got.imu.t_s, ref[0])
        np.testing.assert_array_equal(got.imu.rpy_rad, ref[1])
        assert (got.first, got.last) == (ref[2], ref[3])


def test_history_refuses_old_samples_and_clears():
    h = AttitudeHistory()
    assert h.add(1.0, [0, 0, 0], 0) and not h.add(1.0, [0, 0, 0], 1) and not h.add(math.nan, [0, 0, 0], 2)
    assert h.refused == 2 and len(h) == 1
    h.clear()
    assert len(h) == 0 and h.latest_s is None
    assert "no attitude" in h.window(1.0).reason


def test_history_propagates_with_the_newest_rate_only():
    """The rate that came with the newest sample propagates it; a newest sample without one gives the NoFix."""
    h = AttitudeHistory(horizon_s=0.1, max_gap_s=0.05)
    for i in range(10):
        h.add(0.01 * i, [0.0, 0.0, 0.0], i, [0.0, 0.0, 1.0])
    w = h.window(0.12)
    assert isinstance(w, AttitudeWindow) and w.propagated_s == pytest.approx(0.03)
    assert w.imu.rpy_rad[-1, 2] == pytest.approx(1.0 * (0.12 + h.margin_s - 0.09), rel=1e-9)
    h.add(0.10, [0.0, 0.0, 0.0], 10, None)
    assert "no body rate" in h.window(0.12).reason


# ---------------------------------------------------------------- ODOMETRY mapping


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.just(0.0), st.floats(-1e3, 1e3)), min_size=9, max_size=9))
def test_frd_mapping_is_the_matrix_product_bit_for_bit(vals):
    """Signed zeros included (an exact 0 covariance entry must not be sent as −0.0)."""
    c = np.array(vals).reshape(3, 3)
    assert _frd(c).tobytes() == (FRD_FROM_RFU @ c @ FRD_FROM_RFU.T).tobytes()


def test_pose_covariance_fast_case_matches_the_general_one():
    rng = np.random.default_rng(4)
    a = rng.standard_normal((3, 3))
    c = a @ a.T * 1e-4
    c[0, 2] = c[2, 0] = 0.0
    full = np.full((6, 6), np.nan)
    full[:3, :3] = FRD_FROM_RFU @ c @ FRD_FROM_RFU.T
    assert pose_covariance_21(c).tobytes() == full[np.triu_indices(6)].tobytes()
    with pytest.raises(ValueError, match="symmetric"):
        pose_covariance_21(c + np.triu(np.ones((3, 3)), 1) * 1e-3)
    with pytest.raises(ValueError, match="non-negative diagonal"):
        pose_covariance_21(np.diag([1e-4, -1e-4, 1e-4]))


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_rotation_check_accepts_rotations_and_refuses_reflections(r, p, y):
    R = euler_to_matrix(r, p, y)
    q = quat_local_frd_from_body_frd(R)
    assert abs(float(q @ q) - 1.0) < 1e-12 and fc_attitude_from_anchor(R, 30.0).shape == (4,)
    with pytest.raises(ValueError, match="rotation matrix"):
        quat_local_frd_from_body_frd(R @ np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="rotation matrix"):
        quat_local_frd_from_body_frd(R * 1.01)


def test_quality_bounds_unchanged():
    assert quality_from_covariance(np.eye(3) * 1e-6) == 100
    assert quality_from_covariance(np.eye(3) * 1e-2) == 50
    assert quality_from_covariance(np.eye(3) * 100.0) == 1
    assert quality_from_covariance(None) == 0 and quality_from_covariance(np.full((3, 3), np.nan)) == 0


def test_odometry_message_fields_from_the_frame_definitions():
    """The message against the frames' definitions computed with plain matrix products."""
    R = euler_to_matrix(0.1, -0.05, 0.4)
    p = np.array([0.3, -2.0, 0.4])
    c = np.diag([1e-4, 2e-4, 3e-4])
    v, cv = np.array([0.1, 0.2, -0.05]), np.eye(3) * 1e-3
    m = odometry_message(123, p, R, c, velocity_m_s=v, velocity_cov_m2_s2=cv, reset_counter=258)
    np.testing.assert_array_equal([m.x, m.y, m.z], FRD_FROM_RFU @ p)
    F_body = FRD_FROM_RFU @ R.T
    np.testing.assert_allclose([m.vx, m.vy, m.vz], F_body @ v, rtol=1e-6)
    full = np.full((6, 6), np.nan)
    full[:3, :3] = FRD_FROM_RFU @ c @ FRD_FROM_RFU.T
    np.testing.assert_array_equal(np.array(m.pose_covariance), full[np.triu_indices(6)])
    assert m.reset_counter == 2 and m.quality == quality_from_covariance(c)


# ---------------------------------------------------------------- velocity fit


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 30), st.floats(0.0, 3.0), st.integers(0, 2 ** 31))
def test_velocity_fit_is_its_formula(n, accel, seed):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 0.2, n)) + np.arange(n) * 1e-6
    p = rng.standard_normal((n, 3))
    a = rng.standard_normal((n, 3, 3))
    c = a @ np.swapaxes(a, 1, 2)
    v, cov = fit_velocity(t, p, c, accel)
    tc = t - t.mean()
    w = tc / (tc @ tc)
    ref = sum(wi * wi * ci for wi, ci in zip(w, c)) + np.eye(3) * (accel * (t.max() - t.mean())) ** 2
    np.testing.assert_allclose(v, w @ p, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, 0.5 * (ref + ref.T), rtol=1e-10, atol=1e-14)


# ---------------------------------------------------------------- warm-up


def test_warm_up_localizes_a_simulated_pair():
    """The pipeline's warm-up gets a pose from the simulated pair (so every step of a fix has run once before the
    first frame), for the localizer's own anchor frequencies."""
    from mifly.core.localizer import Localizer, LocalizerConfig
    from mifly.field.pipeline import LivePipeline
    from mifly.sim import Scenario

    sc = Scenario(seed=0)
    cfg = {"H": sc.radar, "V": sc.radar}
    for f_mod in ({"H": 40e3, "V": 66e3}, {"H": 52e3, "V": 31e3}):
        loc = Localizer(cfg, f_mod, None, LocalizerConfig(iq_sign=sc.iq_sign))
        assert loc.f_mod_hz == f_mod
        out = LivePipeline({"H": object(), "V": object()}, loc).warm_up(cfg)
        assert out["fix"] is True and out["seconds"] > 0


# ---------------------------------------------------------------- one attitude message


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda q: sum(v * v for v in q) > 0.1),
       st.floats(-360.0, 360.0))
def test_one_message_attitude_is_the_batch_one(q, heading):
    from mifly.core.frames import matrix_to_euler
    from mifly.field.attitude import attitude_sample
    from mifly.field.mavlink.fc_frames import attitude_from_fc, attitude_from_fc_one

    q = np.array(q) / np.linalg.norm(q)
    R1, R0 = attitude_from_fc_one(q, heading), attitude_from_fc(q, heading)
    np.testing.assert_allclose(R1, R0, rtol=0, atol=1e-14)
    r, p, y = matrix_to_euler(R0)
    np.testing.assert_allclose(attitude_sample(R1), [r, p, y], rtol=0, atol=1e-9)


def test_one_message_attitude_refuses_what_the_batch_one_refuses():
    from mifly.field.mavlink.fc_frames import attitude_from_fc_one, body_frd_to_body, body_frd_to_body_one

    for bad in ([1.0, 0.0, 0.0, math.nan], [1.0, 0.0, 0.0, math.inf], [1.1, 0.0, 0.0, 0.0], [1.0, 0.0]):
        with pytest.raises(ValueError):
            attitude_from_fc_one(bad, 0.0)
    with pytest.raises(ValueError, match="heading_deg"):
        attitude_from_fc_one([1.0, 0.0, 0.0, 0.0], math.nan)
    assert body_frd_to_body_one([0.1, math.nan, 0.0]) is None
    v = [0.1, -0.2, 0.0]
    assert body_frd_to_body_one(v).tobytes() == body_frd_to_body(np.array(v)).tobytes()


# ---------------------------------------------------------------- observing ahead


def test_fix_observed_is_fix_bit_for_bit_on_the_compiled_path():
    """A pair fixed from observations made frame by frame (as the live loop makes them, the earlier frame while
    it waits for its partner) equals the pair fixed together, bit for bit, on the compiled estimator."""
    from mifly.core.dsp import numba_kernels as nk
    from mifly.core.localizer import Localizer, LocalizerConfig, PoseFix
    from mifly.sim import Scenario, simulate_flight, trajectory_3d

    if not nk.AVAILABLE:
        pytest.skip(nk.STATUS)
    sc = Scenario(seed=5)
    flight = simulate_flight(sc, trajectory_3d(seed=5, duration_s=1.0))
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    loc = Localizer(cfgs, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, sc.true_calibration,
                    LocalizerConfig(iq_sign=sc.iq_sign, kernels="numba"))
    assert loc.observes_ahead
    fixes = 0
    for h, v in zip(flight.frames["H"], flight.frames["V"]):
        a = loc.fix(h, v, flight.imu)
        for obs_h, obs_v in ((loc.observe("H", h), None), (None, loc.observe("V", v)),
                             (loc.observe("H", h), loc.observe("V", v))):
            b = loc.fix_observed(h, v, flight.imu, obs_h, obs_v)
            assert type(a) is type(b)
            if isinstance(a, PoseFix):
                assert a.position_m.tobytes() == b.position_m.tobytes()
                assert np.asarray(a.covariance_m2).tobytes() == np.asarray(b.covariance_m2).tobytes()
                assert a.R_df_a.tobytes() == b.R_df_a.tobytes()
            else:
                assert a.reason == b.reason
        fixes += isinstance(a, PoseFix)
    assert fixes >= 0.9 * len(flight.frames["H"])
    numpy_loc = Localizer(cfgs, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, sc.true_calibration,
                          LocalizerConfig(iq_sign=sc.iq_sign, kernels="numpy"))
    assert not numpy_loc.observes_ahead  # its batched pair rounds differently: the live loop does not use it
