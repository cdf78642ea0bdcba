"""The live loop's per-pair shortcuts give what the general steps give (seeded, cheap)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core import dsp
from mifly.core.attitude_motion import _slerp_floats, attitude_floats
from mifly.core.imu import ImuLog
from mifly.field.attitude import AttitudeHistory


def test_attitude_floats_list_search_is_numpys():
    rng = np.random.default_rng(5)
    for _ in range(200):
        t = np.cumsum(rng.uniform(0.002, 0.02, int(rng.integers(2, 40))))
        rpy = rng.normal(scale=0.3, size=(t.shape[0], 3))
        imu = ImuLog(t, rpy)
        # inside, at samples, at and beyond both ends
        q = [float(rng.uniform(t[0] - 0.01, t[-1] + 0.01)), float(t[int(rng.integers(0, t.shape[0]))]),
             float(t[0]), float(t[-1])]
        tq = np.array(q)
        ref = _slerp_floats(imu, tq, np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.shape[0] - 2))
        assert attitude_floats(imu, q) == ref


def test_window_imu_log_is_the_checked_one_and_refuses_a_bad_attitude():
    h = AttitudeHistory(max_gap_s=0.05, history_s=0.05)
    for k in range(30):
        h.add(k * 0.01, [0.01 * k, -0.02, 0.3], k)
    w = h.window(0.155)
    ref = ImuLog(w.imu.t_s, w.imu.rpy_rad)
    assert w.imu.t_s.dtype == ref.t_s.dtype and np.array_equal(w.imu.t_s, ref.t_s)
    assert np.array_equal(w.imu.rpy_rad, ref.rpy_rad) and w.imu.rpy_rad.shape == ref.rpy_rad.shape
    h.add(0.30, [np.nan, 0.0, 0.0], 30)
    with pytest.raises(ValueError, match="rpy_rad"):
        h.window(0.295)


def test_blas_and_heap_contexts_nest_and_restore_on_error():
    from mifly.core.dsp import kernels

    depth = kernels._heap["depth"]
    with pytest.raises(RuntimeError):
        with dsp.single_thread_blas(), dsp.heap_headroom():
            assert kernels._heap["depth"] == depth + 1
            with dsp.heap_headroom():
                assert kernels._heap["depth"] == depth + 2
            raise RuntimeError("x")
    assert kernels._heap["depth"] == depth


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 0.1, allow_nan=False), max_size=300),
       st.sampled_from([0.0, 10.0, 50.0, 90.0, 99.0, 100.0]))
def test_the_status_percentiles_are_numpys(values, q):
    from mifly.field.records import percentile_ms, percentiles_ms_fast

    assert percentiles_ms_fast(values, (q,)) == {f"p{q:g}": percentile_ms(values, q)}


def test_emulator_cpus_split_from_the_allowed_set():
    from mifly.field.rehearsal import split_emulator_cpus

    assert split_emulator_cpus({3}) is None
    assert split_emulator_cpus({2, 0, 1}) == {"pipeline": [0], "emulators": [1, 2]}
    assert split_emulator_cpus({5, 7}) == {"pipeline": [5], "emulators": [7]}
