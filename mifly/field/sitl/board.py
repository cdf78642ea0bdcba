"""The two emulated Position2Go boards of a SITL flight: each synthesizes every frame for the pose the simulated
vehicle really had during that frame's chirps.

Each board runs in its own process (:func:`sitl_board_main`), as in ``mifly rehearse``; the parent writes the true
state to its stdin as it arrives from the autopilot simulator, already in the anchor frame
(:func:`truth_line`), and the board keeps it in a :class:`mifly.sim.sampled_trajectory.SampledTrajectory`. A frame
is synthesized when it is due to go out, not ahead of time: the board waits (up to ``wait_s``) until the truth
covers the end of the frame's last chirp, so every chirp sees an interpolated true pose; if the truth comes later
than that, the pose is propagated from the newest sample and the frame is counted as ``propagated``. The wait and
the synthesis delay the frame's departure by a few milliseconds (a real board sends it at once); the board reports
that delay when it closes (``stats``), and hw_docs/sitl.md §4 says what it does to the stamps.
"""
from __future__ import annotations

import json
import threading
import time

import numpy as np

from mifly.field.rehearsal import _Child

__all__ = ["truth_line", "parse_truth_line", "SitlBoardProcess", "sitl_board_main"]


def truth_line(t_s: float, position_m, R_df_a, velocity_m_s, omega_body_rad_s) -> str:
    """One ``truth`` command: host time, ``p^a`` (3), ``R_df^a`` (9, row-major), ``v^a`` (3), ``ω^df`` (3)."""
    values = [float(t_s), *np.ravel(position_m), *np.ravel(R_df_a), *np.ravel(velocity_m_s), *np.ravel(omega_body_rad_s)]
    return "truth " + " ".join(repr(float(v)) for v in values)


def parse_truth_line(line: str) -> tuple:
    """Inverse of :func:`truth_line`: ``(t_s, p (3,), R (3, 3), v (3,), ω (3,))``; ValueError for a malformed line."""
    parts = line.split()
    if len(parts) != 20 or parts[0] != "truth":
        raise ValueError(f"a truth line has 'truth' and 19 numbers, got {len(parts)} fields")
    x = np.array([float(p) for p in parts[1:]])
    if not np.all(np.isfinite(x)):
        raise ValueError("a truth line must hold finite numbers")
    return float(x[0]), x[1:4], x[4:13].reshape(3, 3), x[13:16], x[16:19]


def sitl_board_main(argv=None) -> None:
    """Child process: one emulated board on a pty. ``argv``: radar name, seed, wait_s. Prints its device path, then
    obeys ``truth …``, ``unplug``, ``replug`` and ``close`` lines on stdin; at ``close`` (or when stdin ends) prints
    one JSON line of its statistics."""
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole group: the parent ends us via stdin
    from mifly.field.rehearsal import flight_for
    from mifly.sim import FrameSynthesizer
    from mifly.sim.sampled_trajectory import SampledTrajectory
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    name, seed, wait_s = (argv or sys.argv[1:])[:3]
    seed, wait_s = int(seed), float(wait_s)
    scenario, _, _ = flight_for(seed, 1.0)
    track = SampledTrajectory(horizon_s=0.25, capacity=2000, name="px4 truth")
    arrived = threading.Condition()
    synth = FrameSynthesizer(scenario, track, radar=name)
    stats = {"frames": 0, "propagated": 0, "waited_ms": [], "synth_ms": [], "bad_lines": 0}

    def source(config, frame_number, t_ready_s):
        t_start = t_ready_s - config.frame_duration_s  # the emulator's readout is 0: ready = last chirp's end
        t_end = t_ready_s
        t_wait = time.monotonic()
        with arrived:
            arrived.wait_for(lambda: (track.newest_t_s or -1e300) >= t_end, timeout=wait_s)
        t_synth = time.monotonic()
        if (track.newest_t_s or -1e300) < t_end:
            stats["propagated"] += 1
        if track.newest_t_s is None:
            # nothing from the vehicle yet: the board still answers, with the anchor where the vehicle first was
            with arrived:
                arrived.wait_for(lambda: track.newest_t_s is not None, timeout=5.0)
        codes = synth(config, frame_number, t_start)
        stats["frames"] += 1
        stats["waited_ms"].append((t_synth - t_wait) * 1e3)
        stats["synth_ms"].append((time.monotonic() - t_synth) * 1e3)
        return codes

    class _SitlEmulator(Position2GoEmulator):
        def prepare_next_frame(self) -> bool:  # never ahead: the truth of its chirps has not happened yet
            return False

    emu = _SitlEmulator(source, clock=time.monotonic, seed=seed * 2 + ("H", "V").index(name))
    server = PtyServer(emu).start()
    try:
        sys.stdout.write(server.device_path + "\n")
        sys.stdout.flush()
        for line in sys.stdin:
            cmd = line.strip()
            if cmd.startswith("truth "):
                try:
                    sample = parse_truth_line(cmd)
                except ValueError:
                    stats["bad_lines"] += 1
                    continue
                track.append(*sample)
                with arrived:
                    arrived.notify_all()
            elif cmd == "unplug":
                server.unplug()
            elif cmd == "replug":
                server.replug()
            elif cmd == "close":
                break
    finally:
        server.close()
        w, s = np.array(stats.pop("waited_ms") or [0.0]), np.array(stats.pop("synth_ms") or [0.0])
        stats.update({"wait_ms": {"p50": round(float(np.median(w)), 3), "max": round(float(w.max()), 3)},
                      "synth_ms": {"p50": round(float(np.median(s)), 3), "max": round(float(s.max()), 3)},
                      "truth_samples": len(track), "truth_held": track.held})
        try:
            sys.stdout.write(json.dumps(stats) + "\n")
            sys.stdout.flush()
        except (OSError, ValueError):
            pass


class SitlBoardProcess(_Child):
    """Parent side of :func:`sitl_board_main`: start, feed truth, pull/plug the cable, close and read its stats."""

    def __init__(self, name: str, seed: int, *, wait_s: float = 0.05, cpus: set | None = None):
        super().__init__(f"emulated radar {name}", "from mifly.field.sitl.board import sitl_board_main; "
                                                   "sitl_board_main()",
                         [name, str(int(seed)), repr(float(wait_s))], cpus)
        self.name = name
        self.device_path: str | None = None
        self.stats: dict = {}

    def wait_ready(self, timeout_s: float) -> str:
        self.device_path = self.read_line(timeout_s, f"emulated radar {self.name} did not start")
        return self.device_path

    def close(self) -> None:
        for line in super().close("close"):  # its last line is its statistics
            if line.startswith("{"):
                try:
                    self.stats = json.loads(line)
                except ValueError:
                    pass
