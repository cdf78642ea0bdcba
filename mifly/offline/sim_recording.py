"""A simulated flight written as a flight recording (format version 2) that carries the IMU: the radar frames, the
flight controller's attitude (``/imu/attitude``) and its gyro/accelerometer as HIGHRES_IMU messages in
``/mavlink/rx`` — what ``mifly localize --method ekf`` reads (:mod:`mifly.offline.smoothing`). For tests and
benchmarks; no fix records (``mifly localize`` localizes every pair from the attitude samples).

Clocks: the attitude samples' ``t_s`` are the simulated IMU clock (as the benchmarks hand the attitude log to the
localizer and the filter), their ``t_fc_s`` that plus ``fc_clock_offset_s`` (the flight controller's boot clock),
and each HIGHRES_IMU's ``time_usec`` the inertial sample's IMU-clock time plus the same offset, in µs.
"""
from __future__ import annotations

import numpy as np

from mifly.core.frames import RADAR_NAMES
from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
from mifly.offline.smoothing import FRD_TO_DF
from radar_hal.protocol.frame_message import encode_frame_message

__all__ = ["write_simulated_recording"]


def write_simulated_recording(path, flight, inertial=None, *, fc_clock_offset_s: float = 1000.0) -> str:
    """Write ``flight`` (``mifly.sim.simulate_flight``) and, if given, its inertial samples
    (``mifly.sim.imu.simulate_inertial(...).samples``, IMU clock) to a flight recording at ``path``.

    The settings carry the scenario's true calibration, the anchor's frequencies and ``iq_sign``. Returns the path.
    """
    from pymavlink.dialects.v20 import common as mavlink2

    sc = flight.scenario
    radars = {n: radar_config_from_chirp(sc.config_for(n)) for n in RADAR_NAMES}
    settings = {"calibration": sc.true_calibration.to_dict(), "calibration_source": "simulator",
                "f_mod_hz": {"H": float(sc.anchor.f_h_hz), "V": float(sc.anchor.f_v_hz)}, "heading_deg": 0.0,
                "heading_source": "simulator", "command": ["simulator"], "localizer": {"iq_sign": sc.iq_sign}}
    events = []
    for n in RADAR_NAMES:
        for f in flight.frames[n]:
            events.append((float(f.timestamp_s), 0, n, f))
    for k in range(len(flight.imu.t_s)):
        events.append((float(flight.imu.t_s[k]), 1, k, None))
    if inertial is not None:
        for k in range(len(inertial)):
            events.append((float(inertial.t_s[k]), 2, k, None))
    events.sort(key=lambda e: (e[0], e[1]))
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    with FlightRecordingWriter(path, radars=radars, settings=settings, fsync_interval_s=None) as w:
        for t, kind, key, f in events:
            if kind == 0:
                w.write_frame(key, encode_frame_message(f.frame_number, f.codes, rx_mask=f.rx_mask), t,
                              f.frame_number, timestamp_s=t)
            elif kind == 1:
                w.write_attitude({"t_s": t, "t_fc_s": t + fc_clock_offset_s, "arrival_s": t,
                                  "q_frd_ned_wxyz": None, "rpy_rad": [float(v) for v in flight.imu.rpy_rad[key]],
                                  "rate_rad_s": None})
            else:
                acc = FRD_TO_DF.T @ inertial.accel_m_s2[key]
                gyr = FRD_TO_DF.T @ inertial.gyro_rad_s[key]
                t_us = int(round((t + fc_clock_offset_s) * 1e6))
                msg = mavlink2.MAVLink_highres_imu_message(t_us, *map(float, acc), *map(float, gyr), 0.0, 0.0, 0.0,
                                                           1013.0, 0.0, 0.0, 25.0, 0x003F, 0)
                raw = msg.pack(mav)
                w.write_mavlink("rx", t, raw, msg.to_dict())
    return str(path)
