"""The localizer's closed-form rotation-vector maps against scipy's (they replaced it on the per-fix path)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mifly.core.attitude_motion import _rotvec, _rotvec_matrix


@pytest.mark.parametrize("angle_rad", [0.0, 1e-9, 1e-5, 1e-3, 0.1, 1.0, 1.5, 2.5, 3.1])
def test_rotvec_maps_match_scipy(angle_rad):
    rng = np.random.default_rng(int(angle_rad * 1000))
    v = rng.normal(size=(40, 3))
    v *= angle_rad / np.linalg.norm(v, axis=1, keepdims=True)
    M = Rotation.from_rotvec(v).as_matrix()
    assert np.abs(_rotvec_matrix(v) - M).max() < 1e-14
    assert np.abs(_rotvec(M) - v).max() < 1e-12
    # batched shapes are kept
    assert _rotvec_matrix(v.reshape(20, 2, 3)).shape == (20, 2, 3, 3)
    assert _rotvec(M.reshape(20, 2, 3, 3)).shape == (20, 2, 3)
