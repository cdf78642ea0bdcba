"""Process-level speed controls and the batched product the estimator is built on.

:func:`single_thread_blas` pins every loaded OpenBLAS to one thread, :func:`heap_headroom` keeps glibc from trimming
the heap between a batch's temporaries (both process-global while active, both no-ops where the library is absent),
and :func:`bmm` is the batched matrix product over leading axes. No signal processing here.
"""
from __future__ import annotations

import functools
import os
import sys
import threading

import numpy as np

__all__ = ["single_thread_blas", "heap_headroom", "HEAP_HEADROOM_BYTES", "bmm"]


_BLAS_THREADS = None  # [(get, set), …] of every loaded OpenBLAS (numpy's, scipy's own), [] if none found


def _openblas_thread_controls(rescan: bool = False) -> list:
    """``(get, set)`` thread-count functions of every OpenBLAS loaded in the process (Linux), found once and
    cached; ``rescan`` looks again (a library loaded since, e.g. scipy's own when scipy.linalg was imported later)."""
    global _BLAS_THREADS
    if _BLAS_THREADS is None or rescan:
        found = []
        try:
            import ctypes

            with open("/proc/self/maps") as fh:  # the BLAS libraries actually loaded
                libs = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ".so" in ln})
            for path in libs:
                lib = ctypes.CDLL(path)
                for prefix, suffix in (("scipy_openblas", "64_"), ("scipy_openblas", ""), ("openblas", "64_"),
                                       ("openblas", "")):
                    get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                    put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    if get is not None and put is not None:
                        get.restype = ctypes.c_int
                        put.argtypes = [ctypes.c_int]
                        found.append((get, put))
                        break
        except (OSError, AttributeError, ValueError):
            pass
        _BLAS_THREADS = found
    return _BLAS_THREADS


def _openblas_thread_control():
    """The first loaded OpenBLAS's ``(get, set)``, or False if none is loaded."""
    controls = _openblas_thread_controls()
    return controls[0] if controls else False


def single_thread_blas(rescan: bool = False):
    """Run the block with every loaded OpenBLAS limited to one thread (restored afterwards); a no-op without one.

    The estimator makes many small batched products, and the calibration solve small dense SVDs; a threaded BLAS on
    a busy machine makes them 10–100× slower than single-threaded (measured), which is also what "one core"
    throughput means. Process-global while active. ``rescan``: see :func:`_openblas_thread_controls`.
    (A context manager class, not a generator: it is entered once per live fix.)
    """
    return _SingleThreadBlas(rescan)


class _SingleThreadBlas:
    __slots__ = ("_rescan", "_saved")

    def __init__(self, rescan: bool):
        self._rescan = rescan
        self._saved = ()

    def __enter__(self):
        saved = []
        for get, put in _openblas_thread_controls(self._rescan):
            n = get()
            if n > 1:
                put(1)
                saved.append((put, n))
        self._saved = saved
        return None

    def __exit__(self, *exc) -> bool:
        for put, n in self._saved:
            put(n)
        return False


_M_TOP_PAD = -2  # glibc mallopt parameter
_GLIBC_TOP_PAD_DEFAULT = 128 * 1024  # glibc's documented default of M_TOP_PAD (mallopt(3))
HEAP_HEADROOM_BYTES = 16 * 1024 * 1024
_heap = {"depth": 0, "mallopt": None}
_heap_lock = threading.Lock()


def _glibc_mallopt():
    """glibc's ``mallopt`` (ctypes), or False where there is none (another C library, another OS) or the user set
    ``MALLOC_TOP_PAD_`` (then their choice stands)."""
    if _heap["mallopt"] is None:
        fn = False
        if sys.platform.startswith("linux") and "MALLOC_TOP_PAD_" not in os.environ:
            try:
                import ctypes

                libc = ctypes.CDLL(None)
                if hasattr(libc, "gnu_get_libc_version"):
                    fn = libc.mallopt
                    fn.argtypes = [ctypes.c_int, ctypes.c_int]
                    fn.restype = ctypes.c_int
            except (OSError, AttributeError):
                fn = False
        _heap["mallopt"] = fn
    return _heap["mallopt"]


def heap_headroom(pad_bytes: int = HEAP_HEADROOM_BYTES):
    """Run the block with glibc keeping ``pad_bytes`` of freed heap instead of returning it to the OS at once
    (``mallopt(M_TOP_PAD)``; restored to glibc's default when the outermost block ends); a no-op elsewhere.

    A batch of frames makes temporaries of a few MB. With glibc's default 128 KiB top pad the heap is trimmed
    after nearly every one and grown again for the next, and each regrowth page-faults the memory in afresh: about
    a quarter of ``Localizer.run``'s time on a 32-frame batch went to that (`benchmarks/bench_localizer.py` runs
    the batch with and without it). Process-global while active, like :func:`single_thread_blas`.
    (A context manager class, not a generator: it is entered once per live fix.)
    """
    return _HeapHeadroom(pad_bytes)


class _HeapHeadroom:
    __slots__ = ("_pad", "_fn")

    def __init__(self, pad_bytes: int):
        self._pad = pad_bytes
        self._fn = None

    def __enter__(self):
        fn = self._fn = _glibc_mallopt()
        with _heap_lock:
            if fn and _heap["depth"] == 0:
                fn(_M_TOP_PAD, int(self._pad))
            _heap["depth"] += 1
        return None

    def __exit__(self, *exc) -> bool:
        fn = self._fn
        with _heap_lock:
            _heap["depth"] -= 1
            if fn and _heap["depth"] == 0:
                fn(_M_TOP_PAD, _GLIBC_TOP_PAD_DEFAULT)
        return False


def bmm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched matrix product ``a @ b`` over leading axes (broadcasting).

    numpy's stacked ``matmul`` calls BLAS once per small matrix; with a *threaded* BLAS on a busy machine that is
    100× slower than the arithmetic, so the localizer runs with BLAS pinned to one thread
    (:func:`single_thread_blas`), where ``matmul`` measured 1.3–2× faster than the batched einsum this used
    before (hw_docs/localizer.md §8).
    """
    return np.matmul(a, b)


def _with_single_thread_blas(fn):
    """Decorator: ``fn`` runs inside :func:`single_thread_blas`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_thread_blas():
            return fn(*args, **kwargs)

    return wrapper
