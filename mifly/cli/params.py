"""Click parameter types shared by the ``mifly`` command groups."""
from __future__ import annotations

import math

import click


class FiniteFloat(click.ParamType):
    """A finite number within ``[lo, hi]`` (``lo`` excluded with ``lo_open``): NaN and infinity are refused.

    click's ``FloatRange`` lets NaN through (every comparison with NaN is false), and a NaN duration or interval
    then fails far from the option that caused it.
    """

    name = "number"

    def __init__(self, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 unit: str = ""):
        self.lo, self.hi, self.lo_open, self.unit = lo, hi, lo_open, unit

    def _describe(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"<= {self.hi:g}")
        unit = f" ({self.unit})" if self.unit else ""
        return "a finite number" + (f" {' and '.join(parts)}" if parts else "") + unit

    def convert(self, value, param, ctx):
        if isinstance(value, float) and math.isfinite(value):
            x = value
        else:
            try:
                x = float(value)
            except (TypeError, ValueError):
                self.fail(f"must be {self._describe()}, got {value!r}", param, ctx)
        if not math.isfinite(x) or (self.lo is not None and (x < self.lo or (self.lo_open and x == self.lo))) \
                or (self.hi is not None and x > self.hi):
            self.fail(f"must be {self._describe()}, got {value!r}", param, ctx)
        return x

    def __repr__(self) -> str:
        return f"FiniteFloat({self.lo}, {self.hi})"
