"""CPU cost of the live loop's small per-pair and per-message steps, one at a time (µs per call, best of
``--repeats`` runs of ``--calls`` calls each; process CPU time, BLAS on one thread):

* ``odometry_message`` — one ODOMETRY with position, attitude, covariance and velocity (the fast path the live loop
  takes) beside the general path on the same inputs (``odometry_message_general``, the code before the fast path);
* ``velocity_update`` — :class:`mifly.field.velocity.VelocityTrack` adding a fix and fitting its window;
* ``attitude_message`` — one ATTITUDE_QUATERNION into R_df^a, its roll/pitch/yaw and its body rates (the scalar
  path the pipeline takes) beside the batch functions on one sample (``attitude_message_batch``);
* ``attitude_add_window`` — one sample into :class:`mifly.field.attitude.AttitudeHistory` (200 Hz, 2 s held)
  and the window for a fix instant bracketed by it;
* ``attitude_add_propagated`` — the same with the fix instant past the newest sample (propagated);
* ``imu_log_trusted`` / ``imu_log_checked`` — the window's ImuLog (20 samples) without / with ``__post_init__``'s
  checks (the window checks only the attitudes' finiteness, ``imu_log_trusted`` includes that);
* ``status_percentiles`` — the live status's p50 and p99 of every timed stage and of the latency (the last 200
  values each, :func:`mifly.field.records.percentiles_ms_fast`) beside ``status_percentiles_numpy`` (two
  ``np.percentile`` calls each, as the status was built before);
* ``attitude_floats`` — the fix's three attitudes on Python floats (the interval search on the list) beside
  ``attitude_floats_numpy_search`` (the numpy search it replaced, the same slerp);
* ``blas_heap_contexts`` — ``dsp.single_thread_blas()`` and ``dsp.heap_headroom()`` entered and left (once per
  fix) beside ``blas_heap_contexts_generator`` (the ``contextlib`` generators they were, same bodies).

    .venv/bin/python benchmarks/bench_live_parts.py [--calls 3000] [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402


def _cost_us(fn, calls: int, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, time.process_time() - t0)
    return round(best / calls * 1e6, 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from mifly.core.frames import euler_to_matrix, matrix_to_euler
    from mifly.field.attitude import AttitudeHistory, attitude_sample
    from mifly.field.mavlink.fc_frames import (attitude_from_fc, attitude_from_fc_one, body_frd_to_body,
                                               body_frd_to_body_one)
    from mifly.field.mavlink.odometry import odometry_message
    from mifly.field.velocity import VelocityConfig, VelocityTrack

    R = euler_to_matrix(0.1, 0.05, 0.3)
    p, v = np.array([0.3, -2.0, 0.4]), np.array([0.1, 0.2, 0.0])
    C = np.diag([1e-4, 2e-4, 3e-4])
    C[0, 1] = C[1, 0] = 1e-5
    Cv = np.eye(3) * 1e-3
    q = np.array([0.9, 0.1, 0.2, 0.3])
    q /= np.linalg.norm(q)
    w = (0.1, -0.2, 0.3)
    track = VelocityTrack(VelocityConfig(window_s=0.2, accel_m_s2=1.0))
    t = [0.0]

    def velocity():
        t[0] += 0.025
        track.update(t[0], p + t[0] * v, C)

    hist = AttitudeHistory(max_gap_s=0.25, history_s=0.15, horizon_s=0.15)
    k = [0]
    for _ in range(400):
        hist.add(k[0] * 0.005, np.array([0.01, 0.02, 0.3]), k[0], np.array([0.1, 0.0, 0.2]))
        k[0] += 1

    def add_window(ahead_s):
        def fn():
            hist.add(k[0] * 0.005, np.array([0.01, 0.02, 0.3]), k[0], np.array([0.1, 0.0, 0.2]))
            hist.window(k[0] * 0.005 + ahead_s)
            k[0] += 1
        return fn

    import mifly.field.mavlink.odometry as odometry

    def odometry_general():
        fast = odometry._odometry_fast
        odometry._odometry_fast = lambda *a, **k: None
        try:
            return _cost_us(lambda: odometry_message(123456, p, R, C, velocity_m_s=v, velocity_cov_m2_s2=Cv,
                                                     reset_counter=1), args.calls, args.repeats)
        finally:
            odometry._odometry_fast = fast

    import contextlib

    from mifly.core import dsp
    from mifly.core.attitude_motion import _slerp_floats, attitude_floats
    from mifly.core.dsp import kernels
    from mifly.core.imu import ImuLog

    ti = np.arange(20) * 0.01
    rpyi = np.column_stack([0.01 * np.sin(ti), 0.02 * np.cos(ti), 0.3 + 0.1 * ti])
    imu = ImuLog(ti, rpyi)
    tq = [0.0915, 0.0815, 0.1015]

    def imu_trusted():
        rpy = rpyi.copy()
        return ImuLog._trusted(ti.copy(), rpy) if np.isfinite(rpy).all() else None

    def floats_numpy_search():
        t_ = np.array(tq, dtype=float)
        return _slerp_floats(imu, t_, np.clip(np.searchsorted(ti, t_, side="right") - 1, 0, ti.shape[0] - 2))

    @contextlib.contextmanager
    def blas_generator():  # single_thread_blas as it was (a generator)
        saved = []
        for get, put in kernels._openblas_thread_controls(False):
            n_ = get()
            if n_ > 1:
                put(1)
                saved.append((put, n_))
        try:
            yield
        finally:
            for put, n_ in saved:
                put(n_)

    @contextlib.contextmanager
    def heap_generator(pad_bytes=kernels.HEAP_HEADROOM_BYTES):  # heap_headroom as it was
        fn = kernels._glibc_mallopt()
        with kernels._heap_lock:
            if fn and kernels._heap["depth"] == 0:
                fn(kernels._M_TOP_PAD, int(pad_bytes))
            kernels._heap["depth"] += 1
        try:
            yield
        finally:
            with kernels._heap_lock:
                kernels._heap["depth"] -= 1
                if fn and kernels._heap["depth"] == 0:
                    fn(kernels._M_TOP_PAD, kernels._GLIBC_TOP_PAD_DEFAULT)

    def contexts():
        with dsp.single_thread_blas(), dsp.heap_headroom():
            pass

    from mifly.field.records import percentile_ms, percentiles_ms_fast
    from mifly.field.run_summary import STAGES

    rng = np.random.default_rng(3)
    recent = {k: list(rng.exponential(0.001, 200)) for k in ("latency",) + tuple(STAGES)}

    def status_percentiles_numpy():  # the live status's p50/p99 of each stage and the latency, as it was
        return {k: (percentile_ms(v, 50), percentile_ms(v, 99)) for k, v in recent.items()}

    def status_percentiles():
        return {k: percentiles_ms_fast(v) for k, v in recent.items()}

    def contexts_generator():
        with blas_generator(), heap_generator():
            pass

    out = {
        "odometry_message_general": odometry_general(),
        "odometry_message": _cost_us(lambda: odometry_message(123456, p, R, C, velocity_m_s=v, velocity_cov_m2_s2=Cv,
                                                              reset_counter=1), args.calls, args.repeats),
        "velocity_update": _cost_us(velocity, args.calls, args.repeats),
        "attitude_message": _cost_us(lambda: (attitude_sample(attitude_from_fc_one(q, 30.0)),
                                              body_frd_to_body_one(w)), args.calls, args.repeats),
        "attitude_message_batch": _cost_us(lambda: (matrix_to_euler(attitude_from_fc(q, 30.0)),
                                                    body_frd_to_body(np.array(w))), args.calls, args.repeats),
        "attitude_add_window": _cost_us(add_window(-0.012), args.calls, args.repeats),
        "attitude_add_propagated": _cost_us(add_window(0.004), args.calls, args.repeats),
        "imu_log_checked": _cost_us(lambda: ImuLog(ti.copy(), rpyi.copy()), args.calls, args.repeats),
        "imu_log_trusted": _cost_us(imu_trusted, args.calls, args.repeats),
        "attitude_floats_numpy_search": _cost_us(floats_numpy_search, args.calls, args.repeats),
        "attitude_floats": _cost_us(lambda: attitude_floats(imu, tq), args.calls, args.repeats),
        "blas_heap_contexts_generator": _cost_us(contexts_generator, args.calls, args.repeats),
        "blas_heap_contexts": _cost_us(contexts, args.calls, args.repeats),
        "status_percentiles_numpy": _cost_us(status_percentiles_numpy, args.calls // 10 or 1, args.repeats),
        "status_percentiles": _cost_us(status_percentiles, args.calls // 10 or 1, args.repeats),
        "unit": "µs per call (CPU time, best of the repeats)",
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
