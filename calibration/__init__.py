"""Bench and flight calibration procedures: the bench solve, the guided session, the calibration file. The record they
produce is the core's (:class:`mifly.core.calibration_record.Calibration`, re-exported here).

May import: the core, the simulator, ``mifly.flight_recording`` and ``radar_hal``; never the field shell, offline
work or the CLI (hw_docs/architecture.md).
"""
from mifly.core.calibration_record import Calibration, RadarCalibration

__all__ = ["Calibration", "RadarCalibration"]
