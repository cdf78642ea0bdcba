"""The simulated vehicle's true state, as PX4's SIH publishes it, in the anchor frame. Pure.

PX4's SIH simulator publishes its ground truth over MAVLink as HIL_STATE_QUATERNION (#115) on its "SIH display"
link: the attitude quaternion (body FRD → NED), the body rates (FRD, rad/s), the position as latitude/longitude
(degE7) and altitude (mm), the NED velocity (cm/s). What that stream does and does not carry (hw_docs/sitl.md §3):

* ``time_usec`` is left at 0 by PX4's stream, so a sample is stamped with its arrival on the host clock minus a
  stated ``latency_s`` (SIH steps at 250 Hz and the stream copies the newest step, so the true lag is 0–4 ms);
* latitude in degE7 is 1.11 cm per count, longitude about 0.75 cm at SIH's default home (47.4° N), altitude 1 mm:
  :class:`TruthSmoother` blends the quantized position with the integrated velocity (a complementary filter that
  lags nothing at constant velocity) so a frame is not synthesized at a position that jumps a centimetre;
* the local position is PX4's own azimuthal-equidistant projection about SIH's home (params SIH_LOC_LAT0 /
  SIH_LOC_LON0 / SIH_LOC_H0), :func:`local_ned_from_geodetic`.

:class:`AnchorPlacement` puts the anchor in that true NED frame: its phase centre's position and the true compass
heading of its ``+y`` axis (hw_docs/frames.md §10); :func:`truth_in_anchor_frame` turns one sample into the
simulator's pose ``(p^a, R_df^a, v^a, ω^df)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mifly.core.validate import as_finite_array, check_range
from mifly.field.mavlink.fc_frames import attitude_from_fc, body_frd_to_body, ned_from_anchor

__all__ = ["EARTH_RADIUS_M", "local_ned_from_geodetic", "geodetic_from_local_ned", "TruthSample", "truth_from_hil",
           "AnchorPlacement", "truth_in_anchor_frame", "TruthSmoother"]

#: The sphere radius of PX4's map projection (its CONSTANTS_RADIUS_OF_EARTH), m.
EARTH_RADIUS_M = 6371000.0


def local_ned_from_geodetic(lat_deg, lon_deg, alt_m, ref_lat_deg: float, ref_lon_deg: float,
                            ref_alt_m: float) -> np.ndarray:
    """Azimuthal equidistant projection about ``(ref_lat, ref_lon)`` on a sphere of ``EARTH_RADIUS_M`` (the
    projection PX4 uses for its local frame), down = ``ref_alt − alt``. Any shape in, ``shape + (3,)`` NED, m."""
    lat = np.radians(as_finite_array(lat_deg, "lat_deg"))
    lon = np.radians(as_finite_array(lon_deg, "lon_deg"))
    alt = as_finite_array(alt_m, "alt_m")
    check_range(ref_lat_deg, "ref_lat_deg", -90.0, 90.0)
    check_range(ref_lon_deg, "ref_lon_deg", -180.0, 180.0)
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    s0, c0 = math.sin(lat0), math.cos(lat0)
    s, c = np.sin(lat), np.cos(lat)
    dlon = lon - lon0
    cos_c = np.clip(s0 * s + c0 * c * np.cos(dlon), -1.0, 1.0)
    arc = np.arccos(cos_c)
    k = np.where(arc > 1e-12, arc / np.sin(np.where(arc > 1e-12, arc, 1.0)), 1.0)
    north = k * (c0 * s - s0 * c * np.cos(dlon)) * EARTH_RADIUS_M
    east = k * c * np.sin(dlon) * EARTH_RADIUS_M
    return np.stack(np.broadcast_arrays(north, east, float(ref_alt_m) - alt), axis=-1)


def geodetic_from_local_ned(ned_m, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float) -> np.ndarray:
    """Inverse of :func:`local_ned_from_geodetic`: ``(..., 3)`` NED → ``(..., 3)`` ``(lat_deg, lon_deg, alt_m)``."""
    p = as_finite_array(ned_m, "ned_m", shape=(..., 3))
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    x, y = p[..., 0] / EARTH_RADIUS_M, p[..., 1] / EARTH_RADIUS_M
    arc = np.hypot(x, y)
    safe = np.where(arc > 1e-12, arc, 1.0)
    sc, cc = np.sin(arc), np.cos(arc)
    lat = np.where(arc > 1e-12, np.arcsin(np.clip(cc * math.sin(lat0) + x * sc * math.cos(lat0) / safe, -1, 1)), lat0)
    lon = np.where(arc > 1e-12, lon0 + np.arctan2(y * sc, safe * math.cos(lat0) * cc - x * math.sin(lat0) * sc), lon0)
    return np.stack([np.degrees(lat), np.degrees(lon), float(ref_alt_m) - p[..., 2]], axis=-1)


@dataclass(frozen=True)
class TruthSample:
    """One true state in SIH's local NED frame (host clock).

    Attributes:
        t_s: host time the state describes (arrival − latency), s.
        position_ned_m: (3,) NED position about SIH's home, m (quantized as sent: see the module docstring).
        velocity_ned_m_s: (3,) NED velocity, m/s (1 cm/s steps).
        q_ned_frd: (4,) attitude, body FRD → NED, Hamilton (w, x, y, z).
        rates_frd_rad_s: (3,) body rates (roll, pitch, yaw rate about FRD axes), rad/s.
    """

    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    q_ned_frd: np.ndarray
    rates_frd_rad_s: np.ndarray


def truth_from_hil(msg, t_arrival_s: float, *, home: tuple, latency_s: float = 0.002) -> TruthSample:
    """A :class:`TruthSample` from a HIL_STATE_QUATERNION message (pymavlink object or anything with its fields).

    Args:
        msg: the message (``attitude_quaternion``, ``rollspeed``, ``pitchspeed``, ``yawspeed``, ``lat``, ``lon``,
            ``alt``, ``vx``, ``vy``, ``vz`` in MAVLink's units).
        t_arrival_s: host monotonic time it arrived, s.
        home: ``(lat_deg, lon_deg, alt_m)`` of the projection's reference (SIH_LOC_LAT0, _LON0, _H0).
        latency_s: subtracted from the arrival to stamp the state, s (module docstring).
    Raises:
        ValueError: a non-finite or non-unit quaternion, or values out of range (naming the field).
    """
    check_range(latency_s, "latency_s", 0.0, 1.0)
    q = as_finite_array(list(msg.attitude_quaternion), "attitude_quaternion", shape=(4,))
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-2:
        raise ValueError(f"attitude_quaternion must be a unit quaternion, got |q| = {n:.4f}")
    rates = as_finite_array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], "rollspeed/pitchspeed/yawspeed",
                            shape=(3,))
    lat, lon = int(msg.lat) * 1e-7, int(msg.lon) * 1e-7
    check_range(lat, "lat", -90.0, 90.0)
    check_range(lon, "lon", -180.0, 180.0)
    pos = local_ned_from_geodetic(lat, lon, int(msg.alt) * 1e-3, *home)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float) * 1e-2
    return TruthSample(float(t_arrival_s) - latency_s, pos, vel, q / n, rates)


@dataclass(frozen=True)
class AnchorPlacement:
    """Where the anchor is in SIH's true NED frame.

    Attributes:
        position_ned_m: (3,) the anchor's phase centre, m.
        heading_true_deg: true compass heading of the anchor's ``+y`` axis (the direction a drone facing it looks).
    """

    position_ned_m: np.ndarray
    heading_true_deg: float

    def __post_init__(self):
        object.__setattr__(self, "position_ned_m", as_finite_array(self.position_ned_m, "position_ned_m", shape=(3,)))
        check_range(self.heading_true_deg, "heading_true_deg", -360.0, 360.0)

    def ned_from_anchor(self) -> np.ndarray:
        """(3, 3) anchor-frame axes → true NED."""
        return ned_from_anchor(self.heading_true_deg)

    def to_anchor(self, position_ned_m) -> np.ndarray:
        """True NED ``(..., 3)`` → anchor frame ``(..., 3)``."""
        p = as_finite_array(position_ned_m, "position_ned_m", shape=(..., 3))
        return (p - self.position_ned_m) @ self.ned_from_anchor()

    def to_ned(self, position_a_m) -> np.ndarray:
        """Anchor frame ``(..., 3)`` → true NED ``(..., 3)``."""
        p = as_finite_array(position_a_m, "position_a_m", shape=(..., 3))
        return p @ self.ned_from_anchor().T + self.position_ned_m


def truth_in_anchor_frame(sample: TruthSample, placement: AnchorPlacement, position_ned_m=None):
    """``(p^a (3,), R_df^a (3, 3), v^a (3,), ω^df (3,))`` of one sample (``position_ned_m`` replaces the sample's
    quantized position, e.g. :class:`TruthSmoother`'s)."""
    p = sample.position_ned_m if position_ned_m is None else position_ned_m
    p_a = placement.to_anchor(p)
    R = attitude_from_fc(sample.q_ned_frd, placement.heading_true_deg)
    v_a = sample.velocity_ned_m_s @ placement.ned_from_anchor()
    w = body_frd_to_body(sample.rates_frd_rad_s)
    return p_a, R, v_a, w


class TruthSmoother:
    """Complementary filter on the quantized truth position: predict with the mean of the two velocities, correct
    a fraction ``gain`` of the difference to the measurement. At constant velocity it lags nothing; the
    quantization's steps are smoothed with a time constant of about ``dt / gain`` (0.2 s at 200 Hz, gain 0.025);
    a jump larger than ``reset_m`` (a reset of the simulation) is taken as is."""

    def __init__(self, gain: float = 0.025, reset_m: float = 0.1):
        check_range(gain, "gain", 0.0, 1.0, lo_open=True)
        check_range(reset_m, "reset_m", 0.0, 100.0, lo_open=True)
        self.gain = float(gain)
        self.reset_m = float(reset_m)
        self._last: TruthSample | None = None
        self._p: np.ndarray | None = None

    def update(self, sample: TruthSample) -> np.ndarray:
        """The smoothed NED position (3,) for ``sample``."""
        last, self._last = self._last, sample
        if last is None or self._p is None or not sample.t_s > last.t_s or sample.t_s - last.t_s > 0.5:
            self._p = np.array(sample.position_ned_m, dtype=float)
            return self._p.copy()
        dt = sample.t_s - last.t_s
        predicted = self._p + 0.5 * (last.velocity_ned_m_s + sample.velocity_ned_m_s) * dt
        innovation = sample.position_ned_m - predicted
        if float(np.abs(innovation).max()) > self.reset_m:
            self._p = np.array(sample.position_ned_m, dtype=float)
        else:
            self._p = predicted + self.gain * innovation
        return self._p.copy()
