"""A simulated flight past a site written as a flight recording (``mifly site solve`` and ``mifly localize`` read it
as they read one made with ``mifly run --site``)."""
from __future__ import annotations

import numpy as np

from mifly.core.site import Site
from mifly.sim.flight import Flight
from mifly.sim.scenario import Scenario

__all__ = ["write_site_recording"]


def write_site_recording(path, scenario: Scenario, site: Site, flight: Flight, *, latency_s: float = 0.004) -> None:
    """A flight recording (format version 2) of a simulated flight past a site, as ``mifly run --site`` records one
    but without fixes: both radars' frames in arrival order (each ``latency_s`` after its acquisition mid-point),
    every attitude sample of ``flight.imu`` on the host clock, and the settings ``mifly localize`` and ``mifly site
    solve`` read — the scenario's true calibration, its I/Q sign and ``site`` (the site the flight is flown with: the
    survey's prior, which need not be the true one)."""
    from mifly.core.site import site_document
    from mifly.flight_recording.writer import FlightRecordingWriter, radar_config_from_chirp
    from radar_hal.protocol.frame_message import encode_frame_message

    if not isinstance(site, Site):
        raise ValueError("site must be a mifly.core.site.Site")
    if not (isinstance(latency_s, (int, float)) and 0.0 <= latency_s < 1.0):
        raise ValueError(f"latency_s must be within [0, 1) s, got {latency_s!r}")
    radars = {}
    for n in ("H", "V"):
        ts = [f.timestamp_s for f in flight.frames[n]]
        period = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.05
        radars[n] = radar_config_from_chirp(scenario.radar, frame_interval_s=period)
    settings = {"calibration": scenario.true_calibration.to_dict(), "f_mod_hz": None, "site": site_document(site),
                "localizer": {"iq_sign": scenario.iq_sign}}
    writer = FlightRecordingWriter(str(path), radars=radars, settings=settings, fsync_interval_s=None)
    try:
        offset = scenario.imu_clock_offset_s
        for t, rpy in zip(flight.imu.t_s - offset, flight.imu.rpy_rad):
            writer.write_attitude({"t_s": float(t), "t_fc_s": float(t), "arrival_s": float(t),
                                   "q_frd_ned_wxyz": [1.0, 0.0, 0.0, 0.0], "rpy_rad": [float(v) for v in rpy],
                                   "rate_rad_s": None})
        frames = sorted(((f.timestamp_s, n, f) for n in ("H", "V") for f in flight.frames[n]),
                        key=lambda x: (x[0], x[1]))
        for t, n, f in frames:
            writer.write_frame(n, encode_frame_message(f.frame_number, f.codes, rx_mask=f.rx_mask),
                               float(t) + float(latency_s), int(f.frame_number), timestamp_s=float(t))
    finally:
        writer.close()
