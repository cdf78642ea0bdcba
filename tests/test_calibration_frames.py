"""Flight-controller attitude (FRD → NED) ↔ ours (right-forward-up → ENU → anchor frame through the heading)."""
import math

import numpy as np
from hypothesis import given, settings, strategies as st

from calibration.data import anchor_from_enu, body_enu_to_frd_ned, frd_ned_to_body_enu
from mifly.core.frames import euler_to_matrix, quat_to_matrix

angles = st.floats(-math.pi, math.pi, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(r=angles, p=st.floats(-1.5, 1.5), y=angles)
def test_round_trip(r, p, y):
    R = euler_to_matrix(r, p, y)
    assert np.allclose(frd_ned_to_body_enu(body_enu_to_frd_ned(R)), R, atol=1e-12)
    F = body_enu_to_frd_ned(R)
    assert np.allclose(F @ F.T, np.eye(3), atol=1e-12) and np.linalg.det(F) > 0


def test_worked_examples():
    # Level drone, nose north: FRD→NED is the identity; ours: forward (y) = north (ENU y), right (x) = east.
    assert np.allclose(frd_ned_to_body_enu(np.eye(3)), np.eye(3))
    # Nose east (FC yaw +90°, clockwise from north): body forward points east = ENU x.
    q = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # +90° about NED down
    R = frd_ned_to_body_enu(quat_to_matrix(q))
    assert np.allclose(R @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    # Nose up 10° (FC pitch +10°): forward gains +up in ENU.
    q = np.array([math.cos(math.radians(5)), 0.0, math.sin(math.radians(5)), 0.0])  # +10° about FRD right (y)
    R = frd_ned_to_body_enu(quat_to_matrix(q))
    assert R[2, 1] > 0.17
    # An anchor whose +y faces compass heading 70°: a drone facing into the anchor (nose at 70°) is R_df^a = I.
    ψ = 70.0
    q = np.array([math.cos(math.radians(ψ / 2)), 0.0, 0.0, math.sin(math.radians(ψ / 2))])
    R_a = anchor_from_enu(ψ) @ frd_ned_to_body_enu(quat_to_matrix(q))
    assert np.allclose(R_a, np.eye(3), atol=1e-12)


def test_sample_offset_is_the_simulated_samples_centroid():
    """ChirpConfig.sampling_centroid_offset_s against the simulator's own sample instants (frames.md §8 t_c)."""
    from mifly.sim.synth import sample_times_s
    from radar_hal.config import ChirpConfig

    for cfg in (ChirpConfig(), ChirpConfig(samples_per_chirp=128, chirps_per_frame=4),
                ChirpConfig(ramp_time_s=150e-6, samples_per_chirp=32)):
        _, t_abs = sample_times_s(cfg, 10.0)
        t_mid = 10.0 + cfg.frame_duration_s / 2
        assert abs((t_mid - float(t_abs.mean())) - cfg.sampling_centroid_offset_s) < 1e-12
    assert abs(ChirpConfig().sampling_centroid_offset_s - 0.10234e-3) < 1e-8
