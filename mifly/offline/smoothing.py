"""Method "ekf" over a flight recording (``mifly localize --method ekf [--smooth]``): the recording's gyro and
accelerometer samples, its radar observations and attitude through :class:`mifly.core.ekf.ImuRadarFilter`, optionally
the fixed-interval RTS smoother (:mod:`mifly.core.ekf.smoother`), and the poses CSV rows (hw_docs/fusion.md §8).

Inertial samples: the flight controller's HIGHRES_IMU messages in the recording's ``/mavlink/rx`` (body FRD, rad/s
and m/s² specific force, stamped ``time_usec`` on the flight controller's clock), turned into the body frame ``df``
(``x_df = y_frd``, ``y_df = x_frd``, ``z_df = −z_frd``, hw_docs/frames.md §10) and put on the attitude's clock
through the recorded attitude samples' own ``t_fc_s`` → ``t_s`` pairs (the TIMESYNC mapping the live run used).
A recording without them has no inertial data and the method cannot run (:func:`inertial_from_recording` says so).
"""
from __future__ import annotations

import numpy as np

from mifly.core.ekf import FilterTrack, ImuRadarFilter, InertialSamples
from mifly.core.ekf.smoother import smooth_track
from mifly.core.fix import RadarObservation
from mifly.core.frames import RADAR_NAMES

__all__ = ["NoInertialData", "inertial_from_recording", "inertial_from_mavlink", "ekf_tracks", "track_rows",
           "FRD_TO_DF"]

#: ``v_df = FRD_TO_DF @ v_frd`` (swap forward and right, flip down to up; a proper rotation).
FRD_TO_DF = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_IMU_FIELDS = ("time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro")


class NoInertialData(ValueError):
    """The recording holds no gyro/accelerometer samples the filter can use; the message says what is missing."""


def inertial_from_mavlink(messages, attitude_samples: list[dict]) -> InertialSamples:
    """Inertial samples (body frame ``df``, the attitude's clock) from HIGHRES_IMU messages.

    Args:
        messages: recorded MAVLink messages (``.decoded``: pymavlink ``to_dict()`` with ``mavpackettype``).
        attitude_samples: the recording's ``/imu/attitude`` samples (``t_fc_s``, ``t_s``), the clock mapping.
    Raises NoInertialData naming what is missing.
    """
    rows = []
    for m in messages:
        d = getattr(m, "decoded", None)
        if not d or d.get("mavpackettype") != "HIGHRES_IMU":
            continue
        if any(not isinstance(d.get(k), (int, float)) for k in _IMU_FIELDS):
            continue
        rows.append([float(d[k]) for k in _IMU_FIELDS])
    if len(rows) < 2:
        raise NoInertialData("no gyro/accelerometer samples (HIGHRES_IMU messages) in the recording's MAVLink "
                             f"traffic ({len(rows)} found)")
    pairs = [(float(s["t_fc_s"]), float(s["t_s"])) for s in attitude_samples
             if isinstance(s.get("t_fc_s"), (int, float)) and isinstance(s.get("t_s"), (int, float))]
    if len(pairs) < 2:
        raise NoInertialData("no attitude samples with flight-controller stamps (t_fc_s) to put the HIGHRES_IMU "
                             "samples on the recording's clock")
    a = np.array(rows)
    t_fc = a[:, 0] * 1e-6
    fc, host = np.array(pairs).T
    order = np.argsort(fc, kind="stable")
    fc, host = fc[order], host[order]
    keep = np.concatenate([[True], np.diff(fc) > 0])
    fc, host = fc[keep], host[keep]
    slope, icpt = np.polyfit(fc, host, 1) if len(fc) >= 2 else (1.0, host[0] - fc[0])
    t = np.where((t_fc >= fc[0]) & (t_fc <= fc[-1]), np.interp(t_fc, fc, host), slope * t_fc + icpt)
    order = np.argsort(t, kind="stable")
    t, a = t[order], a[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, a = t[keep], a[keep]
    if len(t) < 2:
        raise NoInertialData("fewer than 2 HIGHRES_IMU samples with distinct times")
    accel = a[:, 1:4] @ FRD_TO_DF.T
    gyro = a[:, 4:7] @ FRD_TO_DF.T
    return InertialSamples(t, gyro, accel)


def inertial_from_recording(reader) -> InertialSamples:
    """:func:`inertial_from_mavlink` over a ``FlightRecordingReader``'s received MAVLink and attitude samples."""
    return inertial_from_mavlink(reader.mavlink("rx"), reader.imu_samples())


def ekf_tracks(observations: list, inertial: InertialSamples, attitude, calibration, config, chirp_configs: dict,
               smooth: bool) -> tuple[FilterTrack, FilterTrack | None]:
    """``(filtered, smoothed or None)``: the filter over the observations (both radars, any order), the inertial
    samples and the attitude log, each observation's Doppler row at its own variance (``chirp_configs``)."""
    filt = ImuRadarFilter(calibration, config, {n: chirp_configs[n] for n in RADAR_NAMES})
    track = filt.run([o for o in observations if isinstance(o, RadarObservation)], inertial, attitude,
                     keep_smoother_data=smooth)
    return track, (smooth_track(track) if smooth else None)


def track_rows(track: FilterTrack, imu_time_offset_s: float, rate_hz: float, method: str) -> list[dict]:
    """Poses CSV rows (``mifly.offline.poses_csv``) from a track, one every ``round(imu rate / rate_hz)`` IMU
    samples: ``t_s`` on the recording's host clock (``t_imu − imu_time_offset_s``), position, quaternion, status
    (``fix``, or ``nofix:`` why the filter had no valid output), the position covariance (``cov_*_m2``), the
    velocity ``vx_m_s, vy_m_s, vz_m_s`` and its covariance ``cov_vxx_m2_s2 … cov_vzz_m2_s2`` (anchor frame), and
    ``method`` (``ekf`` or ``ekf-smoothed``)."""
    n = len(track.t_s)
    if n == 0:
        return []
    dt = float(np.median(np.diff(track.t_s))) if n > 1 else 1.0
    step = max(1, int(round(1.0 / (rate_hz * dt))))
    rows = []
    pos_keys = ("cov_xx_m2", "cov_xy_m2", "cov_xz_m2", "cov_yy_m2", "cov_yz_m2", "cov_zz_m2")
    vel_keys = ("cov_vxx_m2_s2", "cov_vxy_m2_s2", "cov_vxz_m2_s2", "cov_vyy_m2_s2", "cov_vyz_m2_s2", "cov_vzz_m2_s2")
    iu = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    for k in range(0, n, step):
        row = {"t_s": float(track.t_s[k] - imu_time_offset_s)}
        if track.valid[k]:
            row.update(zip(("x_m", "y_m", "z_m"), map(float, track.position_m[k])))
            row.update(zip(("qw", "qx", "qy", "qz"), map(float, track.quat_wxyz[k])))
            row["status"] = "fix"
            P = track.covariance[k]
            row.update({key: float(P[i, j]) for key, (i, j) in zip(pos_keys, iu)})
            row.update(zip(("vx_m_s", "vy_m_s", "vz_m_s"), map(float, track.velocity_m_s[k])))
            row.update({key: float(P[3 + i, 3 + j]) for key, (i, j) in zip(vel_keys, iu)})
        elif np.isnan(track.position_m[k, 0]):
            row["status"] = "nofix:filter not initialized (waiting for an H/V pair and the attitude)"
        else:
            row["status"] = "nofix:filter coasting beyond max_coast_s (no radar update)"
        row["method"] = method
        rows.append(row)
    return rows
