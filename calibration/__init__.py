"""Bench and flight calibration of the MiFly radars, anchor and IMU (the record lives in calibration.model)."""
from calibration.model import Calibration, RadarCalibration

__all__ = ["Calibration", "RadarCalibration"]
