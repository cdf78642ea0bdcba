"""Click parameter types shared by the ``mifly`` command groups."""
from __future__ import annotations

import math

import click


class FiniteFloat(click.ParamType):
    """A finite number within ``[lo, hi]`` (``lo`` excluded with ``lo_open``, ``hi`` with ``hi_open``): NaN and
    infinity are refused.

    click's ``FloatRange`` lets NaN through (every comparison with NaN is false), and a NaN duration or interval
    then fails far from the option that caused it.
    """

    name = "number"

    def __init__(self, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 unit: str = "", hi_open: bool = False):
        self.lo, self.hi, self.lo_open, self.hi_open, self.unit = lo, hi, lo_open, hi_open, unit

    def _describe(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {self.hi:g}")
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
                or (self.hi is not None and (x > self.hi or (self.hi_open and x == self.hi))):
            self.fail(f"must be {self._describe()}, got {value!r}", param, ctx)
        return x

    def __repr__(self) -> str:
        return f"FiniteFloat({self.lo}, {self.hi})"


class BoundedInt(click.ParamType):
    """An integer within ``[lo, hi]``, refused in the same words as :class:`FiniteFloat` ("must be an integer >= lo
    and <= hi, got '…'"), so every range message of the command line reads alike."""

    name = "integer"

    def __init__(self, lo: int | None = None, hi: int | None = None, *, unit: str = ""):
        self.lo, self.hi, self.unit = lo, hi, unit

    def _describe(self) -> str:
        parts = ([f">= {self.lo}"] if self.lo is not None else []) + ([f"<= {self.hi}"] if self.hi is not None else [])
        unit = f" ({self.unit})" if self.unit else ""
        return "an integer" + (f" {' and '.join(parts)}" if parts else "") + unit

    def convert(self, value, param, ctx):
        if isinstance(value, int) and not isinstance(value, bool):
            x = value
        else:
            try:
                x = int(str(value).strip(), 10)
            except (TypeError, ValueError):
                self.fail(f"must be {self._describe()}, got {value!r}", param, ctx)
        if (self.lo is not None and x < self.lo) or (self.hi is not None and x > self.hi):
            self.fail(f"must be {self._describe()}, got {value!r}", param, ctx)
        return x

    def __repr__(self) -> str:
        return f"BoundedInt({self.lo}, {self.hi})"


#: The shared option types (hw_docs/cli.md §3): one range and one message for the same quantity everywhere.
#: A seed of the simulators (numpy's generators take any integer >= 0).
SEED = BoundedInt(0, 2 ** 32 - 1)
#: A radar's automatic-trigger interval, ms: above 0, at most a minute (the board's own minimum is checked when it
#: is known).
FRAME_INTERVAL_MS = FiniteFloat(0, 60000, lo_open=True, unit="ms")
#: A length of time to record or simulate, s: above 0, at most a day.
SECONDS = FiniteFloat(0, 86400, lo_open=True, unit="s")
#: A time offset between two clocks, s (any finite value; a search range is a separate, positive option).
OFFSET_S = FiniteFloat(unit="s")
