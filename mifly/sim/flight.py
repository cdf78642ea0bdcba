"""A whole simulated flight: both radars' unsynchronized frame streams, the IMU log, and ground truth."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mifly.core.frames import RADAR_NAMES
from mifly.core.imu import ImuLog
from mifly.sim.scenario import Scenario
from mifly.sim.synth import FrameSynthesizer
from mifly.sim.trajectory import Trajectory
from mifly.sim.imu import simulate_imu
from radar_hal.frame import RadarFrame

__all__ = ["Flight", "simulate_flight", "frame_start_times_s", "SIM_LINK_BYTES_PER_S"]

#: Throughput of the simulated board → host link (about what USB full speed carries), bytes/s: only for arrival_s.
SIM_LINK_BYTES_PER_S = 1.0e6


def frame_start_times_s(scenario: Scenario, radar: str, duration_s: float) -> np.ndarray:
    """Acquisition start times (host clock) of ``radar``'s frames that fit entirely within ``[0, duration_s]``.

    Frame k starts at ``frame_phase_s + k · frame_period_s · (1 + clock_drift_ppm·1e-6)``.
    """
    cfg = scenario.config_for(radar)
    period = scenario.frame_period_s[radar] * (1.0 + scenario.clock_drift_ppm[radar] * 1e-6)
    phase = scenario.frame_phase_s[radar]
    last = duration_s - cfg.frame_duration_s
    if last < phase:
        return np.zeros(0)
    return phase + np.arange(int(np.floor((last - phase) / period)) + 1) * period


@dataclass(frozen=True, eq=False)
class Flight:
    """Output of :func:`simulate_flight`.

    Attributes:
        frames: {"H": [RadarFrame], "V": [RadarFrame]}; stamps = acquisition mid-point + frame_latency_s (host
            clock, frames.md §8: the residual the driver's time base leaves); ``arrival_s`` = acquisition end +
            frame_latency_s + the frame message through a ``SIM_LINK_BYTES_PER_S`` link; frame numbers count from
            ``first_frame_number`` and wrap at 65536.
        imu: ImuLog on the IMU clock (noisy, biased), covering every frame's attitude instant.
        scenario, trajectory: what was simulated.
        acquisition_start_s: {"H": (n,), "V": (n,)} host times the frames' first chirps started.
    """

    frames: dict
    imu: ImuLog
    scenario: Scenario
    trajectory: Trajectory
    acquisition_start_s: dict

    def truth_at(self, t_host_s) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth ``(position_m (..., 3), R_df_a (..., 3, 3))`` for host stamps ``t_host_s``.

        A frame stamped t measured the world at its acquisition mid-point ``t − frame_latency_s``; the truth is
        evaluated there, so a fix stamped with the mean of its frames' stamps is compared with the pose at the
        mean of their mid-points.
        """
        return self.trajectory.pose(np.asarray(t_host_s, dtype=float) - self.scenario.frame_latency_s)

    @property
    def num_frames(self) -> dict:
        return {k: len(v) for k, v in self.frames.items()}


def simulate_flight(scenario: Scenario, trajectory: Trajectory, *, synthesizer=None) -> Flight:
    """Simulate both radars (each with its own frame clock) and the IMU over ``[0, trajectory.duration_s]``.

    ``synthesizer(scenario, trajectory, radar)`` makes each radar's frame source (default
    :class:`~mifly.sim.synth.FrameSynthesizer`; :func:`mifly.sim.site_flight.simulate_site_flight` passes one that
    sees several anchors)."""
    if not isinstance(scenario, Scenario):
        raise ValueError("scenario must be a mifly.sim.Scenario")
    if not isinstance(trajectory, Trajectory):
        raise ValueError("trajectory must be a mifly.sim.Trajectory")
    frames = {}
    starts = {name: frame_start_times_s(scenario, name, trajectory.duration_s) for name in RADAR_NAMES}
    for name in RADAR_NAMES:
        cfg = scenario.config_for(name)
        synth = (synthesizer or FrameSynthesizer)(scenario, trajectory, name)
        synth.set_other_radar(starts[RADAR_NAMES[1 - RADAR_NAMES.index(name)]])
        t0 = starts[name]
        first = scenario.first_frame_number[name]
        stamp_offset = cfg.frame_duration_s / 2.0 + scenario.frame_latency_s
        arrival_offset = stamp_offset + cfg.frame_duration_s / 2.0 + (cfg.frame_bytes + 24) / SIM_LINK_BYTES_PER_S
        frames[name] = [RadarFrame(frame_number=(first + k) % 0x10000, timestamp_s=float(t + stamp_offset),
                                   codes=synth.codes(cfg, float(t), k), rx_mask=3 if cfg.num_rx == 2 else 1,
                                   arrival_s=float(t + arrival_offset))
                        for k, t in enumerate(t0)]
    imu = simulate_imu(scenario, trajectory, -0.05, trajectory.duration_s + 0.05)
    return Flight(frames=frames, imu=imu, scenario=scenario, trajectory=trajectory, acquisition_start_s=starts)
