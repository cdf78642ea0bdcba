"""Frame stamps against the true acquisition mid-points: a two-board capture through USB-like links of 0–5 ms.

Goal: |timestamp_s − true acquisition mid-point| median ≤ 0.3 ms and p99 ≤ 1 ms on both radars,
with transfer delays of 0–5 ms, host stalls and dropped frames; replay gives identical stamps.

    .venv/bin/python benchmarks/bench_timebase.py [--seconds 20] [--json]

Each board is a ``Position2GoEmulator`` in its own process (as real boards are separate devices) with its own
crystal error (H +30 ppm, V −45 ppm), a 0.3 ms readout and, per row, a link: a fixed latency, a throughput (the
6168-byte default frame message takes 0, 2.6 or 5 ms through it) and a uniform jitter. This process runs the two
drivers — each told the same link model — and ``radar_hal.recording.record`` exactly as ``mifly radar capture``
does; the consumer stalls the drivers' threads (100, 250 and 500 ms: the last one outlasts the pipeline and costs
frames). Afterwards the boards hand over their logs of the true acquisition instants, and each frame of the
recording is matched to its acquisition by frame number. ``naive`` is the stamp a driver without the fit would
give (arrival less the same model's offset). ``median_signed`` is the constant residual (the path from board to
stamp that no link model knows — here mostly this machine's scheduling of the emulator, the pty and the driver:
what ``RadarCalibration.latency_s`` calibrates). ``cal_*``: the error of ``timestamp_s − latency_s`` on the second
half of each capture, with ``latency_s`` = the median residual of its first half (a calibration on held-out data,
as the localizer applies it). ``p99_steady``: p99 without the first 0.5 s of the stream (its first frames come
late while the other board's driver starts, and a stamp cannot be better than its frame's own arrival until later
frames arrive). ``fit_restarts``: discontinuities the time base detected from the data (expected 0: every trigger
run is reported to it). A 1 s warm-up capture runs first and is not reported. Run it on an otherwise idle machine: the
host's scheduling is what the fit removes, but a host that is behind from a run's first frame on cannot be seen to
be behind until it catches up. ``replay_identical``: the reader's recomputed stamps equal the live ones bit for bit.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from radar_hal.driver import Position2Go  # noqa: E402
from radar_hal.recording import RecordingReader, RecordingWriter, record  # noqa: E402
from radar_hal.timebase import LinkModel  # noqa: E402

MESSAGE_BYTES = 6168
READOUT_S = 0.3e-3
DRIFT_PPM = {"H": 30.0, "V": -45.0}
INTERVAL_S = {"H": 0.011, "V": 0.0125}
STALLS_S = (0.10, 0.25, 0.50)
#: name → (latency s, throughput bytes/s or None, jitter s): transfer of the default frame 0 … 5 ms, plus jitter
LINKS = {
    "instant": (0.0, None, 0.0),
    "1ms": (1.0e-3, None, 0.5e-3),
    "2.6ms": (0.3e-3, MESSAGE_BYTES / 2.3e-3, 1.0e-3),
    "5ms": (0.5e-3, MESSAGE_BYTES / 4.5e-3, 1.5e-3),
}


def serve_board(name: str, link: tuple, conn) -> None:
    """Child process: serve one emulated board until told to stop, then send back its acquisition log."""
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    latency, rate, jitter = link
    emu = Position2GoEmulator(seed=7 if name == "H" else 8, readout_s=READOUT_S, clock_drift_ppm=DRIFT_PPM[name],
                              link_bytes_per_s=rate, link_latency_s=latency, link_jitter_s=jitter)
    with PtyServer(emu) as server:
        conn.send(server.device_path)
        conn.recv()
    conn.send([tuple(a) for a in emu.acquisitions])


class Stalling:
    """Wraps a driver so that its streaming thread stalls (the consumer is slow) after given frame counts."""

    def __init__(self, drv, stall_after: dict):
        self.drv, self.stall_after, self.count = drv, stall_after, 0
        self.live = []

    def start(self, callback, frame_interval_s=None):
        def on_frame(sf):
            self.live.append(sf)
            self.count += 1
            if self.count in self.stall_after:
                time.sleep(self.stall_after[self.count])
            callback(sf)
        self.drv.start(on_frame, frame_interval_s=frame_interval_s)

    def __getattr__(self, name):
        return getattr(self.drv, name)


def errors_against_truth(frames, acquisitions):
    by_number = {}
    for a in acquisitions:  # (run, index, frame_number, start, mid, ready, sent, arrival)
        by_number.setdefault(a[2], []).append(a)
    out = []
    for f in frames:
        acq = [a for a in by_number[f.frame_number] if a[6] <= f.arrival_s][-1]
        out.append((f.timestamp_s - acq[4], f.arrival_s - f.timing.offset_s(len(f.payload) + 6) - acq[4]))
    return np.array(out)


def run_link(label: str, link: tuple, seconds: float) -> dict:
    ctx = mp.get_context("spawn")
    boards = {}
    for name in ("H", "V"):
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=serve_board, args=(name, link, child), daemon=True)
        proc.start()
        boards[name] = (proc, parent)
    paths = {name: conn.recv() for name, (proc, conn) in boards.items()}
    latency, rate, _jitter = link
    model = LinkModel(readout_s=READOUT_S, latency_s=latency, bytes_per_s=rate)
    n = int(seconds / 0.011)
    stalls = {max(1, n * (i + 1) // (len(STALLS_S) + 1)): s for i, s in enumerate(STALLS_S)}
    drivers = {name: Stalling(Position2Go(path, link=model), stalls) for name, path in paths.items()}
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "capture.mcap")
        try:
            for d in drivers.values():
                d.drv.open()
            with RecordingWriter(path, radars={name: {} for name in drivers}) as w:
                result = record(w, drivers, seconds=seconds, frame_interval_s=INTERVAL_S)
        finally:
            for d in drivers.values():
                d.drv.close()
        acquisitions = {}
        for name, (proc, conn) in boards.items():
            conn.send("stop")
            acquisitions[name] = conn.recv()
            proc.join(10)
        row = {"link": label, "latency_ms": latency * 1e3,
               "transfer_ms": round(1e3 * (latency + (MESSAGE_BYTES / rate if rate else 0.0)), 2),
               "jitter_ms": link[2] * 1e3, "radars": {}}
        reader = RecordingReader(path)
        for name in drivers:
            replay = list(reader.frames(name))
            live = [sf.frame.timestamp_s for sf in drivers[name].live][:len(replay)]
            err = errors_against_truth(replay, acquisitions[name])
            e, naive = np.abs(err[:, 0]), np.abs(err[:, 1])
            half = len(err) // 2
            arrivals = np.array([f.arrival_s for f in replay])
            steady = e[arrivals > arrivals[0] + 0.5]
            cal = np.abs(err[half:, 0] - np.median(err[:half, 0]))
            row["radars"][name] = {
                "frames": len(replay), "dropped": result.stats[name].dropped,
                "fit_restarts": drivers[name].drv.timebase.resets,
                "median_ms": round(float(np.median(e)) * 1e3, 3), "p99_ms": round(float(np.percentile(e, 99)) * 1e3, 3),
                "max_ms": round(float(e.max()) * 1e3, 3),
                "p99_steady_ms": round(float(np.percentile(steady, 99)) * 1e3, 3),
                "median_signed_ms": round(float(np.median(err[:, 0])) * 1e3, 3),
                "naive_median_ms": round(float(np.median(naive)) * 1e3, 3),
                "naive_p99_ms": round(float(np.percentile(naive, 99)) * 1e3, 3),
                "cal_median_ms": round(float(np.median(cal)) * 1e3, 3),
                "cal_p99_ms": round(float(np.percentile(cal, 99)) * 1e3, 3),
                "replay_identical": [f.timestamp_s for f in replay] == live}
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="capture length per link")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON array")
    args = ap.parse_args()
    run_link("warm-up", LINKS["instant"], 1.0)  # first use of every code path in this process: not reported
    rows = [run_link(label, link, args.seconds) for label, link in LINKS.items()]
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{'link':8} {'transfer':>9} {'jitter':>7}  radar {'frames':>6} {'dropped':>7} {'median':>7} {'p99':>7} "
          f"{'max':>7} {'p99st':>7} {'signed':>7} {'naive50':>8} {'naive99':>8} {'cal50':>7} {'cal99':>7} restarts "
          "replay")
    for r in rows:
        for name, s in r["radars"].items():
            print(f"{r['link']:8} {r['transfer_ms']:7.2f}ms {r['jitter_ms']:5.1f}ms  {name:5} {s['frames']:6d} "
                  f"{s['dropped']:7d} {s['median_ms']:5.3f}ms {s['p99_ms']:5.3f}ms {s['max_ms']:5.2f}ms "
                  f"{s['p99_steady_ms']:5.3f}ms "
                  f"{s['median_signed_ms']:5.3f}ms {s['naive_median_ms']:6.3f}ms {s['naive_p99_ms']:6.2f}ms "
                  f"{s['cal_median_ms']:5.3f}ms {s['cal_p99_ms']:5.3f}ms {s['fit_restarts']:8d} "
                  f"{'identical' if s['replay_identical'] else 'DIFFERENT'}")
    for key, what in (("", "timestamp_s"), ("cal_", "timestamp_s - latency_s")):
        ok = all(s[key + "median_ms"] <= 0.3 and s[key + "p99_ms"] <= 1.0 and s["replay_identical"]
                 for r in rows for s in r["radars"].values())
        print(f"acceptance for {what} (median <= 0.3 ms, p99 <= 1 ms, replay identical):", "met" if ok else "NOT met")


if __name__ == "__main__":
    main()
