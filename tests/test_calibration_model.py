"""The calibration record: defaults, validation naming the parameter, and a lossless dict (YAML) round trip."""
import numpy as np
import pytest
import yaml

from calibration import Calibration, RadarCalibration
from mifly.core.frames import DEFAULT_MOUNTING, rot_x


def test_identity_is_the_nominal_mounting_and_no_offsets():
    cal = Calibration.identity()
    assert cal.imu_time_offset_s == 0.0
    for name, (R, arm) in DEFAULT_MOUNTING.items():
        rc = cal.radars[name]
        assert rc.rx_phase_offset_rad == 0.0 and rc.range_bias_m == 0.0
        assert np.allclose(rc.R_body_from_radar, R) and np.allclose(rc.lever_arm_m, arm)


def test_yaml_round_trip_is_exact():
    cal = Calibration(radars={"H": RadarCalibration(0.12, 0.173, rot_x(0.01), [0.02, 0.0, -0.01]),
                              "V": RadarCalibration.nominal("V")}, imu_time_offset_s=-0.0123)
    back = Calibration.from_dict(yaml.safe_load(yaml.safe_dump(cal.to_dict())))
    assert back.imu_time_offset_s == cal.imu_time_offset_s
    for name in ("H", "V"):
        a, b = cal.radars[name], back.radars[name]
        assert a.rx_phase_offset_rad == b.rx_phase_offset_rad and a.range_bias_m == b.range_bias_m
        assert np.array_equal(a.R_body_from_radar, b.R_body_from_radar)
        assert np.array_equal(a.lever_arm_m, b.lever_arm_m)


@pytest.mark.parametrize("kwargs, name", [
    ({"rx_phase_offset_rad": 4.0}, "rx_phase_offset_rad"),
    ({"range_bias_m": float("nan")}, "range_bias_m"),
    ({"R_body_from_radar": np.diag([1.0, 1.0, -1.0])}, "R_body_from_radar"),
    ({"R_body_from_radar": np.eye(2)}, "R_body_from_radar"),
    ({"lever_arm_m": [0.0, float("inf"), 0.0]}, "lever_arm_m"),
])
def test_bad_values_name_the_parameter(kwargs, name):
    with pytest.raises(ValueError, match=name):
        RadarCalibration(**kwargs)


def test_missing_radar_and_bad_offset_are_refused():
    with pytest.raises(ValueError, match="radars"):
        Calibration(radars={"H": RadarCalibration()})
    with pytest.raises(ValueError, match="imu_time_offset_s"):
        Calibration(imu_time_offset_s=float("nan"))
    with pytest.raises(ValueError, match="radar must be one of"):
        RadarCalibration.nominal("X")
