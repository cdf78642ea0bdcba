"""Localizer throughput and latency on one core: ours ("mifly", numpy estimator), ours compiled ("mifly-numba")
and the paper's baseline side by side.

Frames come from the project simulator (demo conditions: η ≈ 20 dB per chirp and RX at 2 m, clutter, leakage,
harmonics, cross-pol, free-running radars). Measures

* batch: ``Localizer.run`` over a whole flight → fixes per second;
* one fix at a time: ``Localizer.fix`` per pair → fixes per second and latency percentiles;

and prints the accuracy of the same fixes for context, and where the compiled batch spends its time (one more
``run`` with the estimator kernel and the batch path's other parts timed inside: µs per pair). BLAS threads are pinned to one (set before numpy loads).
"mifly" is ours with ``kernels="numpy"`` (the reference implementation), "mifly-numba" the same estimator
compiled (``kernels="numba"``, :mod:`mifly.core.dsp.numba_kernels`; compiled or loaded from numba's cache by
``Localizer.warm_up`` before timing); without numba its row is the numpy path again and its status line says so.

    .venv/bin/python benchmarks/bench_localizer.py [--seconds 6] [--seed 3] [--repeats 3] [--single-repeats 5]
        [--clock cpu|wall]

The one-at-a-time loop runs ``--single-repeats`` times over the same pairs. Its percentiles are those of the first
run (what one flight sees, interruptions by the rest of the machine included) and, per pair, of the fastest of
the runs: the cost of the work itself, without the shared machine's sporadic interruptions, which on a busy
2-core machine add ~0.5–1.5 ms to a few fixes of every run and so set the single-run p99.
"""
from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from mifly.core.dsp import kernels  # noqa: E402
from mifly.core.localizer import Localizer, LocalizerConfig, PoseFix  # noqa: E402
from mifly.sim import Scenario, simulate_flight, trajectory_3d  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="simulated flight duration")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3, help="batch runs per method (the fastest counts)")
    ap.add_argument("--single-repeats", type=int, default=5,
                    help="one-at-a-time runs over the pairs (first run and per-pair fastest are reported)")
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu", help="process CPU time or wall-clock time")
    args = ap.parse_args()

    sc = Scenario(seed=args.seed)
    flight = simulate_flight(sc, trajectory_3d(seed=args.seed, duration_s=args.seconds))
    fh, fv = flight.frames["H"], flight.frames["V"]
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    f_mod = {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}
    print(f"flight: {args.seconds:g} s, {len(fh)} H + {len(fv)} V frames, "
          f"{fh[0].num_chirps} chirps x {fh[0].num_samples} samples x 2 RX; BLAS threads "
          f"{os.environ['OPENBLAS_NUM_THREADS']}")

    # pairs for the one-at-a-time loop: the same pairing run() does
    tv = np.array([f.timestamp_s for f in fv])
    pairs = [(h, fv[int(np.argmin(np.abs(tv - h.timestamp_s)))]) for h in fh]

    kinds = {"mifly": ("mifly", "numpy"), "mifly-numba": ("mifly", "numba"), "baseline": ("baseline", "auto")}
    locs = {m: Localizer(cfgs, f_mod, sc.true_calibration, LocalizerConfig(method=meth, iq_sign=sc.iq_sign,
                                                                           kernels=kern))
            for m, (meth, kern) in kinds.items()}
    print(f"mifly-numba: {locs['mifly-numba'].kernels_status}; warm-up {locs['mifly-numba'].warm_up():.2f} s")
    for loc in locs.values():
        loc.run(fh[:8], fv[:8], flight.imu)  # warm-up (imports, caches)

    # The machine may be shared: the methods are measured interleaved (batch runs alternate, repeats keep the
    # fastest; one-at-a-time fixes alternate pair by pair), so a load change hits both alike and the ratios hold.
    # Times are this process's CPU time (``--clock cpu``, the default: what one core spends, unaffected by waiting
    # for a core on a loaded machine) or wall-clock time (``--clock wall``).
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    batch = {m: [] for m in locs}
    outs = {}
    # ours' batch also without the heap headroom (dsp.heap_headroom made a no-op), interleaved with the rest
    no_headroom = []
    mallopt = kernels._glibc_mallopt()
    for _ in range(args.repeats):
        for m, loc in locs.items():
            t0 = clock()
            outs[m] = loc.run(fh, fv, flight.imu)
            batch[m].append(clock() - t0)
        if mallopt:
            kernels._heap["mallopt"] = False
            try:
                t0 = clock()
                locs["mifly"].run(fh, fv, flight.imu)
                no_headroom.append(clock() - t0)
            finally:
                kernels._heap["mallopt"] = mallopt
    # where the compiled batch spends its time: one more batch run with the kernel's entry point and the batch
    # path's other parts timed (each inside the next: the estimator kernel within sideband_pair, that within
    # observe_batch)
    kernel_share, parts = None, {}
    if locs["mifly-numba"].kernels == "numba":
        from mifly.core.dsp import numba_kernels
        from mifly.core.observations import FrameObserver
        from mifly.core.pair_fix import PairFixer

        timed_parts = {"kernel": (numba_kernels, "_frames"), "prepare": (numba_kernels, "prepare_frames"),
                       "sideband_pair": (numba_kernels, "sideband_pair"),
                       "records": (FrameObserver, "_ours_records"), "observe": (FrameObserver, "observe_batch"),
                       "fix_pairs": (PairFixer, "fix_pairs")}
        spent = {k: 0.0 for k in timed_parts}
        saved = {k: getattr(o, a) for k, (o, a) in timed_parts.items()}

        def timing(key, fn):
            def timed(*a, **kw):
                t = clock()
                try:
                    return fn(*a, **kw)
                finally:
                    spent[key] += clock() - t
            return timed

        for k, (o, a) in timed_parts.items():
            setattr(o, a, timing(k, saved[k]))
        try:
            t0 = clock()
            locs["mifly-numba"].run(fh, fv, flight.imu)
            total = clock() - t0
        finally:
            for k, (o, a) in timed_parts.items():
                setattr(o, a, saved[k])
        kernel_share = spent["kernel"] / total
        n_pairs = len(fh)
        parts = {"estimator kernel": spent["kernel"],
                 "sideband_pair's wrapper": spent["sideband_pair"] - spent["kernel"],
                 "codes to cube (prepare_frames)": spent["prepare"],
                 "observation records (numbers, checks)": spent["records"],
                 "the rest of observe_batch": spent["observe"] - spent["sideband_pair"] - spent["prepare"]
                 - spent["records"],
                 "pose fixes (fix_pairs)": spent["fix_pairs"],
                 "run's checks, pairing, the rest": total - spent["observe"] - spent["fix_pairs"]}
        parts = {k: 1e6 * v / n_pairs for k, v in parts.items()}
    runs = max(1, args.single_repeats)
    lat = {m: np.zeros((runs, len(pairs))) for m in locs}
    for k in range(runs):
        for i, (h, v) in enumerate(pairs):
            for m, loc in locs.items():
                t1 = clock()
                loc.fix(h, v, flight.imu)
                lat[m][k, i] = clock() - t1
    rows = {}
    for m in locs:
        out, la, best = outs[m], lat[m][0], lat[m].min(axis=0)
        fixes = [o for o in out if isinstance(o, PoseFix)]
        truth, _ = flight.truth_at(np.array([o.t_s for o in fixes]))
        err = np.linalg.norm(np.array([o.position_m for o in fixes]) - truth, axis=1)
        rows[m] = dict(batch_fps=len(out) / min(batch[m]), single_fps=len(la) / la.sum(),
                       p50=np.percentile(la, 50) * 1e3, p90=np.percentile(la, 90) * 1e3,
                       p99=np.percentile(la, 99) * 1e3, b50=np.percentile(best, 50) * 1e3,
                       b99=np.percentile(best, 99) * 1e3, rate=len(fixes) / len(out),
                       med=np.median(err) * 100, e90=np.percentile(err, 90) * 100)

    print(f"{'method':11s} {'batch fix/s':>11s} {'single fix/s':>12s} {'p50 ms':>7s} {'p90 ms':>7s} {'p99 ms':>7s}"
          f" {'fix rate':>8s} {'median cm':>9s} {'p90 cm':>7s}")
    for m, r in rows.items():
        print(f"{m:11s} {r['batch_fps']:11.0f} {r['single_fps']:12.0f} {r['p50']:7.2f} {r['p90']:7.2f} {r['p99']:7.2f}"
              f" {r['rate']:8.2f} {r['med']:9.2f} {r['e90']:7.2f}")
    a, b = rows["mifly"], rows["baseline"]
    print(f"ours / baseline in this run: batch cost x{b['batch_fps'] / a['batch_fps']:.1f} "
          f"(throughput x{a['batch_fps'] / b['batch_fps']:.3f}), one-at-a-time latency p50 x{a['p50'] / b['p50']:.1f}, "
          f"p99 x{a['p99'] / b['p99']:.1f}; median error x{a['med'] / b['med']:.2f}")
    n = rows["mifly-numba"]
    print(f"ours compiled (mifly-numba) / baseline in this run: batch cost x{b['batch_fps'] / n['batch_fps']:.1f}, "
          f"one-at-a-time latency p50 x{n['p50'] / b['p50']:.1f}, p99 x{n['p99'] / b['p99']:.1f}; against ours on "
          f"numpy: batch x{n['batch_fps'] / a['batch_fps']:.2f} the throughput, p50 x{a['p50'] / n['p50']:.2f} and "
          f"p99 x{a['p99'] / n['p99']:.2f} quicker")
    print(f"mifly-numba against the goal (one at a time p99 <= 1.5 ms, batch >= 5000 pairs/s): p99 {n['p99']:.2f} ms "
          f"(fastest of {runs}: {n['b99']:.2f} ms), batch {n['batch_fps']:.0f} pairs/s")
    if kernel_share is not None:
        print(f"mifly-numba batch: the compiled estimator kernel (every frame's fits, spectra and scan) takes "
              f"{100 * kernel_share:.0f} % of the batch time (one more run, timed inside); with nothing else to do "
              f"the batch would reach {n['batch_fps'] / kernel_share:.0f} pairs/s")
        print("mifly-numba batch, per pair (that run): " + ", ".join(f"{k} {v:.0f} us" for k, v in parts.items()))
    if no_headroom:
        print(f"ours' batch without the heap headroom (glibc's default top pad): {len(outs['mifly']) / min(no_headroom):.0f} "
              f"fixes/s, x{min(no_headroom) / min(batch['mifly']):.2f} the time with it")
    if runs > 1:
        print(f"one at a time, each pair's fastest of {runs} runs: ours p50 / p99 {a['b50']:.2f} / {a['b99']:.2f} ms, "
              f"baseline {b['b50']:.2f} / {b['b99']:.2f} ms (x{a['b50'] / b['b50']:.1f}, x{a['b99'] / b['b99']:.1f}); "
              f"ours compiled {n['b50']:.2f} / {n['b99']:.2f} ms (x{n['b50'] / b['b50']:.1f}, x{n['b99'] / b['b99']:.1f})")
    print(f"times: {args.clock} clock; load average during the run: {os.getloadavg()[0]:.1f} "
          f"(on {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
