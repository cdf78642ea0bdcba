"""AttitudeBuffer: interpolation between FC attitude samples, and the reasons it gives none."""
import math

import numpy as np
import pytest

from mifly.field.mavlink.attitude_buffer import GAP, NOT_YET, TOO_OLD, AttitudeBuffer, slerp_wxyz


def yaw_q(deg):
    h = math.radians(deg) / 2
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def test_interpolates_between_samples():
    b = AttitudeBuffer(max_gap_s=0.05)
    b.add(10.000, yaw_q(0.0))
    b.add(10.010, yaw_q(20.0))
    q, reason = b.lookup(10.0025)
    assert reason is None
    np.testing.assert_allclose(q, yaw_q(5.0), atol=1e-12)
    np.testing.assert_allclose(b.lookup(10.010)[0], yaw_q(20.0))


def test_reasons():
    b = AttitudeBuffer(capacity_s=1.0, max_gap_s=0.05)
    assert b.lookup(1.0) == (None, NOT_YET)
    for k in range(300):
        b.add(10.0 + 0.005 * k, yaw_q(k * 0.1))
    b.add(12.0, yaw_q(0.0))                      # 0.505 s after the previous sample
    assert b.lookup(12.001) == (None, NOT_YET)   # never extrapolates
    assert b.lookup(11.8) == (None, GAP)
    assert b.lookup(10.9) == (None, TOO_OLD)     # more than capacity_s behind the newest
    assert b.lookup(11.2)[1] is None


def test_out_of_order_and_reboot():
    b = AttitudeBuffer()
    assert b.add(5.0, yaw_q(0))
    assert not b.add(5.0, yaw_q(1))
    assert not b.add(4.9, yaw_q(1))
    assert b.dropped_out_of_order == 2
    assert b.add(0.1, yaw_q(2))                  # FC clock restarted
    assert b.restarts == 1 and len(b) == 1


def test_slerp_takes_the_short_way_and_stays_unit():
    q = slerp_wxyz(yaw_q(170.0), -yaw_q(-170.0), 0.5)   # −q is the same rotation
    assert np.linalg.norm(q) == pytest.approx(1.0)
    assert abs(abs(q[0]) - math.cos(math.radians(180.0) / 2)) < 1e-9


def test_rejects_non_unit_quaternions():
    with pytest.raises(ValueError, match="q_wxyz"):
        AttitudeBuffer().add(0.0, [2.0, 0, 0, 0])
