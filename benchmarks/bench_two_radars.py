"""Two emulated Position2Go radars streaming at their minimum frame interval into one recording: frames, drops, rates.

Goal: 60 s at the minimum frame interval loses 0 frames.

    .venv/bin/python benchmarks/bench_two_radars.py [--seconds 60] [--frames sim|noise] [--pipeline-depth N]
                                                    [--keep FILE]

The boards are served by ``mifly radar emulate --count 2`` (one process per board, as real boards are separate
devices); this process runs the two drivers and the recording writer exactly as ``mifly radar capture`` does
(``radar_hal.recording.record``). Drops are counted twice: by the drivers (frame-number gaps) and independently
from the frame numbers in the recording read back; the read-back also checks the payloads decode.

The board (and the emulator) keeps only its newest frame, so a host that does not ask in time loses frames; the
emulator credits its own lateness to the host, so what it overwrites a real board would have overwritten too.
One probe process per CPU records the machine's own scheduling stalls (sleep 1 ms, report wake-ups later than the
frame interval); a probe thread in this process records the stalls the drivers' threads see; every drop is
attributed to a machine stall if one overlaps its window (from the arrival of the frame whose receipt let the late
request be written to the arrival after the gap). ``dropped_unexplained`` is what the pipeline itself would have
to answer for. ``overwrites`` is the emulators' own account of every overwrite (when the late request came, how
long after the frame before it was sent and arrived, which machine stalls lie in between); ``host_gc_pauses``
times this process's garbage collections.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

from radar_hal.driver import Position2Go
from radar_hal.recording import RecordingReader, RecordingWriter, record


PREFIX = []


def start_emulators(count: int, frames: str, seed: int) -> tuple[subprocess.Popen, list[str]]:
    # -v: the emulators log every frame overwrite on stderr (read after they stop)
    cmd = PREFIX + [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar", "-v", "emulate",
                    "--count", str(count), "--seed", str(seed), "--frames", frames]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    paths: list[str] = []
    got_all = threading.Event()

    def read_paths():
        for line in proc.stdout:
            paths.append(line.strip())
            if len(paths) == count:
                got_all.set()
                return
        got_all.set()

    threading.Thread(target=read_paths, daemon=True).start()
    if not got_all.wait(timeout=60) or len(paths) != count:
        proc.kill()
        err = proc.stderr.read() if proc.poll() is not None else "no device paths within 60 s"
        raise SystemExit(f"emulator did not start: {err.strip() or f'exit code {proc.returncode}'}")
    return proc, paths


def gaps_in(frame_numbers: list[int]) -> int:
    return sum(((b - a - 1) & 0xFFFF) for a, b in zip(frame_numbers, frame_numbers[1:]))


PROBE = r"""
import os, sys, time
if len(sys.argv) > 3:
    os.sched_setaffinity(0, {int(sys.argv[3])})
limit, end = float(sys.argv[1]), time.monotonic() + float(sys.argv[2])
last = time.monotonic()
while last < end:
    time.sleep(0.001)
    now = time.monotonic()
    if now - last > limit:
        print(f"{last!r} {now!r}", flush=True)
    last = now
"""


def start_stall_probes(limit_s: float, seconds: float) -> list[subprocess.Popen]:
    """One process per CPU that only sleeps 1 ms at a time and reports every wake-up later than ``limit_s``:
    the machine's own scheduling stalls (CPU steal, other load), which no host design can ride through when the
    board keeps only its newest frame."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    return [subprocess.Popen([sys.executable, "-c", PROBE, str(limit_s), str(seconds)]
                             + ([] if cpu is None else [str(cpu)]), stdout=subprocess.PIPE, text=True)
            for cpu in cpus]


def collect_stalls(probes: list[subprocess.Popen]) -> list[tuple[float, float]]:
    stalls = []
    for probe in probes:
        probe.terminate()
        stalls += [tuple(map(float, line.split())) for line in probe.communicate(timeout=10)[0].splitlines()]
    return sorted(stalls)


def gap_windows(frames, pipeline_depth: int = 0) -> list[tuple[float, float, int]]:
    """(window start, arrival after, frames lost) for every frame-number gap. The window starts when the request
    that came too late could first be written: at the arrival of the frame before the gap, or with
    ``pipeline_depth`` requests queued ahead, that many frames earlier."""
    out = []
    for i, (a, b) in enumerate(zip(frames, frames[1:])):
        lost = (b[0] - a[0] - 1) & 0xFFFF
        if lost:
            out.append((frames[max(0, i - pipeline_depth)][1], b[1], lost))
    return out


OVERWRITE_RE = re.compile(r"(\w+): frames (\d+)…(\d+) overwritten unfetched; the host's request came at ([0-9.]+) s"
                          r" \(monotonic\), (?:([0-9.]+) ms after the frame before was sent|before any frame was "
                          r"sent) \(emulator lag credited ([0-9.]+) ms\)")


def overwrite_events(emulator_log: str, timeline: dict, stalls: list[tuple[float, float]],
                     lead_s: dict[str, float], interval_s: dict[str, float]) -> list[dict]:
    """Each frame overwrite the emulators logged (same monotonic clock as this process): how long after the frame
    before was sent and arrived the late request came, and the machine stalls from ``lead_s[name]`` before that
    send (the queued requests ahead) to the request."""
    out = []
    for m in OVERWRITE_RE.finditer(emulator_log):
        name, first, last, t_req = m.group(1), int(m.group(2)), int(m.group(3)), float(m.group(4))
        lag_ms = float(m.group(6))
        if m.group(5):
            after_ms = float(m.group(5))
            what = f"{after_ms:.1f} ms after frame {first - 1} was sent"
        else:  # the first request after the trigger started: frame `last` + 1 was ready, so it came that late
            after_ms = (last + 2) * interval_s.get(name, 0.0) * 1e3
            what = f"≥ {after_ms:.1f} ms after the trigger started"
        arrival = dict(timeline.get(name, [])).get((first - 1) & 0xFFFF)
        start = t_req - after_ms / 1e3 - lead_s.get(name, 0.0)
        stalled = [(e - b) * 1e3 for b, e in stalls if b < t_req and e > start]
        out.append({"radar": name, "lost": last - first + 1, "stalled": bool(stalled), "text": (
            f"{name} frames {first}-{last}: request {what}, "
            f"{'-' if arrival is None else f'{(t_req - arrival) * 1e3:.1f}'} ms after it arrived (emulator lag "
            f"{lag_ms:.1f} ms); machine stalls meanwhile: {', '.join(f'{d:.0f}' for d in stalled) or 'none'} ms")})
    return out


class ThreadProbe(threading.Thread):
    """A thread of this process that sleeps 1 ms at a time and keeps its late wake-ups: the stalls the drivers'
    threads see (the process descheduled, or the interpreter lock held elsewhere), next to the machine's."""

    def __init__(self, limit_s: float):
        super().__init__(daemon=True)
        self.limit_s, self.stalls, self.stop = limit_s, [], threading.Event()

    def run(self):
        last = time.monotonic()
        while not self.stop.is_set():
            time.sleep(0.001)
            now = time.monotonic()
            if now - last > self.limit_s:
                self.stalls.append((last, now))
            last = now


class GcPauses:
    """Times this process's garbage collections (they stop every thread: drivers and writer alike)."""

    def __init__(self):
        self.pauses: list[tuple[int, float]] = []
        self._t0 = 0.0

    def __call__(self, phase, info):
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.pauses.append((info["generation"], time.perf_counter() - self._t0))

    def summary(self) -> dict:
        out = {}
        for gen in (0, 1, 2):
            d = [p for g, p in self.pauses if g == gen]
            out[f"gen{gen}"] = {"count": len(d), "max_ms": round(max(d, default=0.0) * 1e3, 2),
                                "total_ms": round(sum(d) * 1e3, 1)}
        return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--frames", choices=["sim", "noise"], default="sim", help="emulated frame content")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fsync-interval-s", type=float, default=1.0, help="recording fsync period (<0: never)")
    ap.add_argument("--pipeline-depth", type=int, default=None,
                    help="get-frame requests the drivers keep queued ahead (default: the driver's default)")
    ap.add_argument("--keep", help="keep the recording at this path (default: a temporary file, deleted)")
    args = ap.parse_args(argv)

    proc, paths = start_emulators(2, args.frames, args.seed)
    tmpdir = tempfile.mkdtemp(prefix="bench-two-radars-")
    out = args.keep or os.path.join(tmpdir, "two.mcap")
    drivers = {}
    try:
        for name, path in zip("HV", paths):
            drivers[name] = Position2Go(path, **({} if args.pipeline_depth is None else
                                                 {"pipeline_depth": args.pipeline_depth})).open()
        configs = {}
        for name, p in drivers.items():
            p.stop_trigger()
            configs[name] = {"port": paths["HV".index(name)], "min_frame_interval_s": p.min_frame_interval_s(),
                             "chirp_config": {"chirps": p.chirp_config().chirps_per_frame,
                                              "samples": p.chirp_config().samples_per_chirp}}
        interval = {n: c["min_frame_interval_s"] for n, c in configs.items()}
        print(f"boards: {paths}; min frame interval: " + ", ".join(f"{n} {v * 1e3:.3f} ms" for n, v in interval.items()))
        print(f"streaming both at the minimum interval for {args.seconds:g} s into {out} ...", flush=True)
        probes = start_stall_probes(min(interval.values()), args.seconds + 5)
        load_before = os.getloadavg()
        writer = RecordingWriter(out, radars=configs,
                                 fsync_interval_s=None if args.fsync_interval_s < 0 else args.fsync_interval_s)
        t_cpu = time.process_time()
        depth = {}
        gc_pauses = GcPauses()
        gc.callbacks.append(gc_pauses)
        thread_probe = ThreadProbe(min(interval.values()))
        thread_probe.start()
        try:
            result = record(writer, drivers, seconds=args.seconds, frame_interval_s=interval,
                            on_progress=lambda fr, st: depth.update((n, d.effective_pipeline_depth())
                                                                    for n, d in drivers.items()))
        finally:
            gc.callbacks.remove(gc_pauses)
            thread_probe.stop.set()
        cpu_s = time.process_time() - t_cpu
        writer.close(stats={n: s.__dict__ for n, s in result.stats.items()})
        load_after = os.getloadavg()
        stalls = collect_stalls(probes)
    finally:
        for p in drivers.values():
            p.close()
        proc.send_signal(signal.SIGTERM)
        try:
            emulator_log = proc.communicate(timeout=10)[1]
        except subprocess.TimeoutExpired:
            proc.kill()
            emulator_log = proc.communicate()[1]

    t_read = time.perf_counter()
    reader = RecordingReader(out)
    numbers = {n: [] for n in drivers}
    timeline = {n: [] for n in drivers}
    decoded = 0
    for f in reader.frames():
        numbers[f.radar].append(f.frame_number)
        timeline[f.radar].append((f.frame_number, f.arrival_s))
        f.frame  # noqa: B018 - decodes the payload
        decoded += 1
    read_s = time.perf_counter() - t_read
    size = os.path.getsize(out)

    report = {"seconds": round(result.seconds, 3), "cpu_s_host": round(cpu_s, 3),
              "pipeline_depth": depth, "host_gc_pauses": gc_pauses.summary(),
              "load_avg_1min_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
              "machine_stalls_over_interval": len(stalls),
              "longest_machine_stall_ms": round(max((e - b for b, e in stalls), default=0.0) * 1e3, 1),
              "host_thread_stalls_over_interval": len(thread_probe.stalls),
              "longest_host_thread_stall_ms": round(max((e - b for b, e in thread_probe.stalls), default=0.0) * 1e3,
                                                    1),
              "host_thread_stalls_outside_machine_stalls": sum(
                  1 for b, e in thread_probe.stalls if not any(sb < e and se > b for sb, se in stalls)),
              "file_bytes": size,
              "write_MB_per_s": round(size / result.seconds / 1e6, 3), "readback_s": round(read_s, 3),
              "decoded": decoded, "radars": {}}
    events = overwrite_events(emulator_log, timeline, stalls,
                              {n: depth.get(n, 0) * interval[n] for n in drivers}, interval)
    ok = True
    for n in drivers:
        expected = result.seconds / interval[n]
        s = result.stats[n]
        # the trigger starts at frame 0, so a first frame k means k frames lost before it
        own_gaps = gaps_in(numbers[n]) + (numbers[n][0] if numbers[n] else 0)
        windows = gap_windows(timeline[n], depth.get(n, 0))
        by_arrival = sum(lost for a, b, lost in windows if any(sb < b and se > a for sb, se in stalls))
        mine = [e for e in events if e["radar"] == n]
        # the emulator's timeline is the precise one when it accounts for every lost frame
        by_emulator = sum(e["lost"] for e in mine if e["stalled"])
        explained = by_emulator if sum(e["lost"] for e in mine) == own_gaps else by_arrival
        report["radars"][n] = {"frames": result.frames[n], "expected_frames": round(expected, 1),
                               "rate_hz": round(result.frames[n] / result.seconds, 2),
                               "nominal_rate_hz": round(1 / interval[n], 2), "dropped_driver": s.dropped,
                               "dropped_readback": own_gaps,
                               "dropped_during_machine_stalls": explained,
                               "dropped_during_machine_stalls_by_arrival_windows": by_arrival,
                               "dropped_unexplained": own_gaps - explained,
                               "resyncs": s.resyncs, "bad_messages": s.bad_messages}
        ok &= s.dropped == 0 and own_gaps == 0 and len(numbers[n]) == result.frames[n]
    # the emulators' own account: frames overwritten because a get-frame request came too late for them
    report["emulators"] = [line.replace("emulated Position2Go ", "") for line in emulator_log.splitlines()
                           if "frames sent" in line]
    report["overwrites"] = [e["text"] for e in events]
    print(json.dumps(report, indent=2))
    if ok:
        print("PASS: 0 frames lost")
    else:
        unexplained = sum(r["dropped_unexplained"] for r in report["radars"].values())
        print(f"FAIL: frames lost ({unexplained} not during a machine stall longer than the frame interval)")
    if not args.keep:
        os.remove(out)
        os.rmdir(tmpdir)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
