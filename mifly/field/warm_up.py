"""Localize before streaming (:func:`warm_up`), so that the first real pair of a live run pays for no lazy import,
first call, compile or cache load.
"""
from __future__ import annotations

import time

import numpy as np

from mifly.core.fix import PoseFix
from mifly.core.frames import RADAR_NAMES
from mifly.core.imu import ImuLog

__all__ = ["warm_up"]


def warm_up(localizer, radar_configs: dict, log) -> dict:
    """Localize before streaming, so that the first real pair pays for no lazy import, first call, compile or
    cache load (seconds on a loaded machine, which would make every early pose stale): a pair the simulator
    synthesizes for these chirps with the drone 2 m in front of each anchor (it runs every step of a fix — detection, the
    fits, the geometry, the pose), then a pair of noise frames (the NoFix path). Returns ``{"seconds": s,
    "fix": bool}``: how long it took and whether the simulated pair gave a pose (logged when it did not: the
    first real pair may then still be slow)."""
    from radar_hal.frame import RadarFrame

    t0 = time.perf_counter()
    imu = ImuLog(np.array([0.0, 1.0]), np.zeros((2, 3)))
    got_fix = False
    try:
        from mifly.sim import FrameSynthesizer, Scenario
        from mifly.sim.anchor import AnchorModulation
        from mifly.sim.trajectory import trajectory_static

        singles = getattr(localizer, "localizers", None) or {"": localizer}
        for one in singles.values():
            f_mod = one.f_mod_hz
            scenario = Scenario(radar_configs={n: radar_configs[n] for n in RADAR_NAMES},
                                anchor=AnchorModulation(f_h_hz=f_mod["H"], f_v_hz=f_mod["V"]),
                                iq_sign=one.config.iq_sign, seed=0)
            flight = trajectory_static((0.0, -2.0, 0.0), duration_s=1.0)  # the anchor frame: drone at −y
            frames = [RadarFrame(frame_number=1, timestamp_s=0.5, codes=FrameSynthesizer(
                scenario, flight, radar=n)(radar_configs[n], 1, 0.5 - 0.5 * radar_configs[n].frame_duration_s))
                      for n in RADAR_NAMES]
            got_fix = isinstance(one.fix(frames[0], frames[1], imu), PoseFix) or got_fix
            if getattr(one, "observes_ahead", False):  # the live path: one frame observed ahead, then the pair
                one.fix_observed(frames[0], frames[1], imu, one.observe("H", frames[0]), None)
    except (ValueError, TypeError, AttributeError) as exc:  # a configuration the simulator does not model
        log.info("warm-up: no simulated pair for these chirps (%s); noise frames only", exc)
    rng = np.random.default_rng(0)
    frames = []
    for n in RADAR_NAMES:
        cfg = radar_configs[n]
        codes = rng.integers(2000, 2100, (cfg.chirps_per_frame, 2, 2, cfg.samples_per_chirp), dtype=np.uint16)
        frames.append(RadarFrame(frame_number=0, timestamp_s=1.0, codes=codes))
    try:
        localizer.fix(frames[0], frames[1], ImuLog(np.array([0.9, 1.1]), np.zeros((2, 3))))
    except ValueError:
        pass
    seconds = time.perf_counter() - t0
    if not got_fix:
        log.info("warm-up: the simulated pair gave no pose; the first real pair may be slow")
    return {"seconds": seconds, "fix": got_fix}
