"""Physics-faithful simulator of two Position2Go radars, a square-wave-switched backscatter anchor and an IMU.

What it models and every parameter: hw_docs/simulator.md. Conventions: hw_docs/frames.md.
"""
from mifly.sim.anchor import AnchorModulation, fourier_coefficients, modulation_waveform
from mifly.sim.demo import demo_scenarios
from mifly.sim.flight import Flight, frame_start_times_s, simulate_flight
from mifly.sim.imu import simulate_imu
from mifly.sim.scenario import DEFAULT_CLUTTER, ClutterReflector, ImuModel, Scenario, realistic_calibration
from mifly.sim.synth import FrameSynthesizer, Scatterer, adc_quantize, fmcw_if, sample_times_s, synthesize_if
from mifly.sim.trajectory import (FLIGHT_LIMITS, Trajectory, flight_envelope, trajectory_1d, trajectory_2d,
                                  trajectory_3d, trajectory_linear, trajectory_static)

__all__ = [
    "AnchorModulation", "Scenario", "Trajectory", "trajectory_1d", "trajectory_2d", "trajectory_3d",
    "trajectory_static", "trajectory_linear", "simulate_flight", "Flight", "FrameSynthesizer", "demo_scenarios",
    "ImuModel", "ClutterReflector", "DEFAULT_CLUTTER", "realistic_calibration", "synthesize_if", "Scatterer",
    "fmcw_if", "adc_quantize", "sample_times_s", "simulate_imu", "frame_start_times_s", "flight_envelope",
    "FLIGHT_LIMITS", "fourier_coefficients", "modulation_waveform",
]
