"""Simulator throughput: ms/frame of FrameSynthesizer in the rehearsal's configuration (what each emulated board
synthesizes in real time every 11 ms), frames/s at the default chirp config (one core), and the demo's wall time.
Run: .venv/bin/python benchmarks/bench_sim.py
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

from mifly.sim import FrameSynthesizer, Scenario, demo_scenarios, simulate_flight, trajectory_3d  # noqa: E402


def frames_per_s(scenario: Scenario, n: int = 400) -> float:
    synth = FrameSynthesizer(scenario, trajectory_3d(0, duration_s=20.0), "H")
    cfg = scenario.radar
    synth(cfg, 0, 0.0)  # warm-up
    t0 = time.perf_counter()
    for k in range(n):
        synth(cfg, k, 0.02 * k)
    return n / (time.perf_counter() - t0)


def rehearsal_ms_per_frame(n: int = 300, repeats: int = 7) -> tuple[float, float]:
    """``(best, median)`` ms/frame over ``repeats`` runs of ``n`` frames: the default rehearsal flight
    (``flight_for(0, 20.0)``), radar H, the board emulator's default chirp config, a frame every 11 ms."""
    from mifly.field.rehearsal import flight_for
    from radar_hal.emulator import Position2GoEmulator

    scenario, trajectory, _ = flight_for(0, 20.0)
    synth = FrameSynthesizer(scenario, trajectory, radar="H")
    cfg = Position2GoEmulator(lambda *a: None, clock=time.monotonic).chirp_config()
    for k in range(20):  # warm-up
        synth(cfg, k, 0.011 * k)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(n):
            synth(cfg, k, 0.011 * k)
        runs.append((time.perf_counter() - t0) / n * 1e3)
    runs.sort()
    return runs[0], runs[len(runs) // 2]


def main():
    best, med = rehearsal_ms_per_frame()
    print("FrameSynthesizer, rehearsal flight (flight_for(0, 20 s), radar H, emulator chirp config), 1 thread:")
    print(f"  {best:.3f} ms/frame best of 7 x 300 frames (median {med:.3f}); {1e3 / best:.0f} frames/s; "
          f"{best / 11.0:.0%} of the 11 ms frame interval")
    full = frames_per_s(Scenario())
    ideal = frames_per_s(Scenario(noise_free=True))
    print("FrameSynthesizer, default config (16 chirps x 64 samples x 2 RX), 1 thread:")
    print(f"  full model     : {full:7.1f} frames/s  ({1e3 / full:.2f} ms/frame)")
    print(f"  noise-free path: {ideal:7.1f} frames/s  (full model costs {ideal / full:.2f}x the noise-free path)")
    real_time = 1 / 0.020 + 1 / 0.021
    print(f"  real-time factor vs two radars at 50 + 47.6 Hz: {full / real_time:.1f}x")
    t0 = time.perf_counter()
    frames = fixes = 0
    for _name, sc, tr in demo_scenarios(0):
        fl = simulate_flight(sc, tr)
        frames += sum(fl.num_frames.values())
        fixes += min(fl.num_frames.values())
    dt = time.perf_counter() - t0
    print(f"demo_scenarios(0): {frames} frames, ~{fixes} fixes, simulated in {dt:.2f} s ({frames / dt:.0f} frames/s)")


if __name__ == "__main__":
    main()
