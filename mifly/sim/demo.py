"""The demo's flights, modelled on the paper's evaluation (§Performance Results): 1D, 2D and 3D, LOS and NLOS."""
from __future__ import annotations

from mifly.sim.anchor import AnchorModulation
from mifly.sim.scenario import Scenario, realistic_calibration
from mifly.sim.trajectory import trajectory_1d, trajectory_2d, trajectory_3d

__all__ = ["demo_scenarios", "DEMO_FLIGHT_S"]

#: Length of each demo flight, s (six flights → about 2000 fixes at the slower radar's ~48 Hz).
DEMO_FLIGHT_S = 7.0

#: Post-FFT SNR of the co-pol sideband at 1 m (hw_docs/simulator.md §3): η ≈ 23 dB at 2 m, ≈ 18 dB at 2.7 m,
#: chosen so that the paper's plain method (the baseline) lands near the paper's 7 cm / 14.5 cm.
DEMO_SNR_DB_AT_1M = 35.0

#: One-way occlusion of the NLOS flights: cardboard / fabric in front of the anchor; the echo loses twice this
#: (2–4 dB two-way).
_NLOS_ONE_WAY_DB = {"1d": 1.0, "2d": 1.5, "3d": 2.0}


def demo_scenarios(seed: int = 0) -> list:
    """``[(name, Scenario, Trajectory), …]``: six flights sharing one drone/anchor (one realistic calibration, an
    anchor with a +20 ppm clock), each with its own noise seed and trajectory."""
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    calibration = realistic_calibration(seed)
    anchor = AnchorModulation(clock_error_ppm=20.0)
    out = []
    gens = {"1d": trajectory_1d, "2d": trajectory_2d, "3d": trajectory_3d}
    i = 0
    for dim, gen in gens.items():
        for los in (True, False):
            name = f"{dim}-{'los' if los else 'nlos'}"
            scenario = Scenario(anchor=anchor, true_calibration=calibration, snr_db_at_1m=DEMO_SNR_DB_AT_1M,
                                occlusion_db=0.0 if los else _NLOS_ONE_WAY_DB[dim], seed=seed * 100 + i)
            out.append((name, scenario, gen(seed * 100 + i, duration_s=DEMO_FLIGHT_S)))
            i += 1
    return out
