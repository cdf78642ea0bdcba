"""Input checks shared by the core: every failure raises ValueError naming the parameter."""
from __future__ import annotations

import numpy as np


def as_finite_array(value, name: str, *, shape: tuple | None = None, dtype=float) -> np.ndarray:
    """Return ``value`` as an array, raising ValueError naming ``name`` if it is not finite or mis-shaped.

    ``shape`` may contain ``None`` for a free dimension; a leading ``...`` allows any batch dimensions.
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    if not np.isfinite(arr).all():  # (the method: np.all's dispatch costs more than the test on small arrays)
        raise ValueError(f"{name} contains NaN or infinite values")
    if shape is not None and arr.shape != shape:  # an exact match needs no pattern matching
        check_shape(arr, name, shape)
    return arr


def check_shape(arr: np.ndarray, name: str, shape: tuple) -> None:
    """Raise ValueError unless ``arr.shape`` matches ``shape`` (None = any size, leading Ellipsis = any batch)."""
    want = tuple(shape)
    got = arr.shape
    if want and want[0] is Ellipsis:
        tail = want[1:]
        ok = len(got) >= len(tail) and all(w is None or w == g for w, g in zip(tail, got[len(got) - len(tail):]))
    else:
        ok = len(got) == len(want) and all(w is None or w == g for w, g in zip(want, got))
    if not ok:
        pretty = "(" + ", ".join("..." if w is Ellipsis else ("N" if w is None else str(w)) for w in want) + ")"
        raise ValueError(f"{name} must have shape {pretty}, got {got}")


def check_range(value, name: str, lo=None, hi=None, *, lo_open: bool = False, hi_open: bool = False):
    """Raise ValueError naming ``name`` unless lo ≤ value ≤ hi (open ends when asked). Returns value."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ValueError(f"{name} must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise ValueError(f"{name} must be {'<' if hi_open else '<='} {hi}, got {value!r}")
    return value
