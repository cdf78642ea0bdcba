"""Anchor modulation-frequency planner: which (f_H, f_V) per anchor keep every used sideband clean.

The model (hw_docs/anchor-planning.md, hw_docs/frames.md §6, anchor-hardware §5): an anchor channel switched by
a square wave of frequency ``f`` and duty ``D`` puts a band of width ``W = β·(R_max − R_min)`` (β = 2k/c, the
beat per metre) at ``n·f + f_b`` for every harmonic ``n`` with a non-zero Fourier coefficient (odd n at 50 %
duty, plus the unmodulated copy n = 0), at relative level ``|sin(πnD)| / (|n| sin(πD))``, all wrapped modulo the
complex sample rate ``fs``. Static clutter and DC fill ``iq_sign·[0, β·R_clutter]``. Both radars see every
channel of every anchor (the cross-polarized copy is weaker, never absent), so one spectrum holds them all.

A plan is valid when every *used* sideband (both first-order sidebands ±f by default, or only the clean-half one
``n = −1``) keeps at least ``guard_bins`` FFT bins from every other component (its own harmonics included, except
those that alias exactly onto the same position), from the DC/clutter zone and from the Nyquist point ±fs/2.
All frequencies here are in Hz, ranges in metres; positions are complex-IF frequencies in [−fs/2, fs/2).

This module must not import ``mifly`` (device layer); it uses ``radar_hal.config`` and the firmware's PWM
arithmetic (``anchor_fw.firmware.pwm_plan``) so that only frequencies the anchor can make are planned.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Callable

import numpy as np

from anchor_fw.firmware.pwm_plan import choose_sysclk, solve_pwm
from radar_hal.config import ALLOWED_SAMPLES, ChirpConfig

SIDEBAND_MODES = ("both", "clean")
#: own harmonics closer than this to a used sideband's position count as "the same position" (harmless).
COINCIDENT_TOL_BINS = 0.02
#: at most this many anchors are planned (2 channels each).
MAX_ANCHORS = 16
#: node budget of the clique search that decides whether a plan exists; exhausting it counts as "not found"
#: (and the refusal says so).
SEARCH_BUDGET_NODES = 50_000
#: node budget of each search that tries to raise the smallest clearance of a plan already found.
IMPROVE_BUDGET_NODES = 10_000
#: node budget shared by all the re-plans a refusal runs to find working alternatives.
SUGGESTION_BUDGET_NODES = 200_000
#: the smallest clearance is maximized to this resolution, bins.
MARGIN_RESOLUTION_BINS = 0.05
#: fallback grids tried in a refusal's suggestions when the preferred grids gave nothing.
FINER_GRIDS_HZ = (1000.0, 500.0)
#: at most this many candidate frequencies (multiples of the grid below fs/2) are searched: the pairwise clearance
#: matrices grow with their square (about 1 s and 100 MB at this bound on a 2-core machine; a 1 Hz grid would need
#: terabytes). A finer grid is refused with the smallest grid that fits.
MAX_CANDIDATES = 1200
#: harmonics weaker than this amplitude relative to the first order (−40 dB) are left out of the spectrum model:
#: an even harmonic of a duty that misses 50 % by one PWM count (0.500276 → −61 dB) is below any IF noise floor.
HARMONIC_FLOOR = 0.01
#: a search still running after this many seconds reports its progress (the CLI prints it on stderr).
PROGRESS_AFTER_S = 2.0


class PlanError(ValueError):
    """No frequency plan exists; ``reason`` says why and what would work (``suggestions``)."""

    def __init__(self, reason: str, suggestions: tuple[str, ...] = ()):
        super().__init__(reason)
        self.reason = reason
        self.suggestions = tuple(suggestions)


# --- radar ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RadarParams:
    """The radar quantities the plan depends on, derived from a :class:`ChirpConfig` (SI units).

    Attributes:
        fs_hz: complex sample rate (the band is [−fs/2, fs/2)).
        samples_per_chirp: N; the band holds N FFT bins.
        bin_hz: FFT bin width fs/N.
        beat_hz_per_m: β = 2k/c, beat frequency per metre of one-way range.
        ramp_time_s: sampled ramp duration (1/T_ramp is the bin-centred grid).
        chirp_period_s: chirp repetition period (its inverse is the slow-time-coherent grid).
        bandwidth_hz: swept bandwidth.
    """

    fs_hz: float
    samples_per_chirp: int
    bin_hz: float
    beat_hz_per_m: float
    ramp_time_s: float
    chirp_period_s: float
    bandwidth_hz: float

    @classmethod
    def from_config(cls, cfg: ChirpConfig) -> "RadarParams":
        if not isinstance(cfg, ChirpConfig):
            raise ValueError(f"radar must be a radar_hal.config.ChirpConfig, got {type(cfg).__name__}")
        return cls(fs_hz=cfg.fs_hz, samples_per_chirp=cfg.samples_per_chirp, bin_hz=cfg.bin_hz,
                   beat_hz_per_m=cfg.beat_hz_per_m, ramp_time_s=cfg.ramp_time_s,
                   chirp_period_s=cfg.chirp_period_s, bandwidth_hz=cfg.bandwidth_hz)

    @property
    def nyquist_hz(self) -> float:
        return 0.5 * self.fs_hz

    @property
    def chirp_rate_hz(self) -> float:
        """Chirp repetition rate 1/T_chirp, Hz."""
        return 1.0 / self.chirp_period_s

    @property
    def range_per_bin_m(self) -> float:
        return self.bin_hz / self.beat_hz_per_m

    def preferred_grids(self) -> list[tuple[str, float]]:
        """Grids in order of preference (anchor-hardware §5 rule 3), as (name, step Hz).

        1. common multiples of the bin width and of the chirp rate (a whole number of modulation periods in the
           sampled ramp, and the same modulation phase in every chirp), 2. multiples of the chirp rate (the anchor
           then shows no slow-time phase drift, so chirps integrate coherently), 3. multiples of the bin width.
           The beat moves each tone off the bin centre anyway, so the chirp-rate grid ranks above the bin grid.
           A common grid coarser than fs/4 is useless and left out.
        """
        grids = []
        t_bin_ns = round(1e9 / self.bin_hz)
        t_chirp_ns = round(self.chirp_period_s * 1e9)
        common_ns = math.gcd(t_bin_ns, t_chirp_ns)
        if common_ns > 0:
            common_hz = 1e9 / common_ns
            if common_hz <= self.fs_hz / 4:
                grids.append(("multiples of the bin width and of the chirp rate", common_hz))
        grids.append(("multiples of the chirp rate", self.chirp_rate_hz))
        grids.append(("multiples of the bin width", self.bin_hz))
        out, seen = [], []
        for name, step in grids:
            if any(abs(step - s) < 1e-6 * s for s in seen):
                continue
            seen.append(step)
            out.append((name, step))
        return out


# --- the spectrum model ------------------------------------------------------------------------------------

def harmonic_level(n: int, duty: float) -> float:
    """Amplitude of harmonic ``n`` of a {0,1} square wave of duty ``duty``, relative to the first order.

    ``|sin(π n D)| / (|n| sin(π D))`` for n ≠ 0 (1/n at 50 %); ``π D / sin(π D)`` for the unmodulated copy n = 0.
    """
    s1 = math.sin(math.pi * duty)
    if n == 0:
        return math.pi * duty / s1
    return abs(math.sin(math.pi * n * duty)) / (abs(n) * s1)


def _ordinal(n: int) -> str:
    n = abs(n)
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _khz(f_hz: float, signed: bool = True) -> str:
    v = f_hz / 1e3
    if abs(v) < 5e-4:
        v = 0.0
    return f"{v:+.1f} kHz" if signed else f"{v:.1f} kHz"


@dataclass(frozen=True)
class _Model:
    """Everything that fixes where components fall (internal; built by :func:`_make_model`)."""

    radar: RadarParams
    min_range_m: float
    max_range_m: float
    clutter_range_m: float
    guard_bins: float
    max_harmonic: int
    duty: float
    sidebands: str
    if_lowpass_hz: float | None
    iq_sign: int
    harmonics: tuple[int, ...] = field(init=False)
    used: tuple[int, ...] = field(init=False)

    def __post_init__(self):
        hs = [n for n in range(-self.max_harmonic, self.max_harmonic + 1)
              if n == 0 or abs(n) == 1 or harmonic_level(n, self.duty) >= HARMONIC_FLOOR]
        object.__setattr__(self, "harmonics", tuple(hs))
        object.__setattr__(self, "used", (1, -1) if self.sidebands == "both" else (-1,))

    @property
    def guard_hz(self) -> float:
        return self.guard_bins * self.radar.bin_hz

    @property
    def fb_center_hz(self) -> float:
        return 0.5 * self.radar.beat_hz_per_m * (self.min_range_m + self.max_range_m)

    @property
    def half_width_hz(self) -> float:
        return 0.5 * self.radar.beat_hz_per_m * (self.max_range_m - self.min_range_m)

    @property
    def clutter_center_hz(self) -> float:
        return self.iq_sign * 0.5 * self.radar.beat_hz_per_m * self.clutter_range_m

    @property
    def clutter_half_hz(self) -> float:
        return 0.5 * self.radar.beat_hz_per_m * self.clutter_range_m

    def wrap(self, f):
        fs = self.radar.fs_hz
        return np.mod(np.asarray(f, dtype=float) + 0.5 * fs, fs) - 0.5 * fs

    def dist(self, a, b):
        """Circular distance between positions (Hz)."""
        return np.abs(self.wrap(np.asarray(a) - np.asarray(b)))

    def center(self, f_mod_hz, n):
        """Wrapped centre of harmonic n's band for modulation f_mod_hz (broadcasts)."""
        return self.wrap(self.iq_sign * (np.multiply(n, f_mod_hz) + self.fb_center_hz))

    def passes_if(self, f_mod_hz, n):
        """True where harmonic n's band (unwrapped) reaches below the IF low-pass corner (broadcasts)."""
        if self.if_lowpass_hz is None:
            return np.ones(np.broadcast(np.asarray(f_mod_hz), np.asarray(n)).shape, dtype=bool)
        beta = self.radar.beat_hz_per_m
        lo = np.multiply(n, f_mod_hz) + beta * self.min_range_m
        hi = np.multiply(n, f_mod_hz) + beta * self.max_range_m
        nearest = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
        return nearest <= self.if_lowpass_hz

    def coincident(self, f_mod_hz, n, m):
        """True where harmonic n lands on the same position as harmonic m of the same channel."""
        return self.dist(np.multiply(n - m, f_mod_hz), 0.0) <= COINCIDENT_TOL_BINS * self.radar.bin_hz

    def band_gap(self, c1, c2):
        """Gap between two component bands (same width) given their centres; negative = overlap (Hz)."""
        return self.dist(c1, c2) - 2.0 * self.half_width_hz

    def clutter_gap(self, c):
        return self.dist(c, self.clutter_center_hz) - self.half_width_hz - self.clutter_half_hz

    def nyquist_gap(self, c):
        return self.dist(c, 0.5 * self.radar.fs_hz) - self.half_width_hz


def _make_model(radar, *, max_range_m, min_range_m, clutter_range_m, guard_bins, max_harmonic, duty, sidebands,
                if_lowpass_hz, iq_sign) -> _Model:
    if radar is None:
        radar = ChirpConfig()
    params = RadarParams.from_config(radar)
    for name, v in (("max_range_m", max_range_m), ("min_range_m", min_range_m), ("guard_bins", guard_bins),
                    ("duty", duty)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    if min_range_m < 0:
        raise ValueError(f"min_range_m must be >= 0, got {min_range_m!r}")
    if not max_range_m > min_range_m:
        raise ValueError(f"max_range_m must be > min_range_m ({min_range_m} m), got {max_range_m!r}")
    if clutter_range_m is None:
        clutter_range_m = max_range_m
    if isinstance(clutter_range_m, bool) or not isinstance(clutter_range_m, (int, float)) \
            or not math.isfinite(clutter_range_m) or clutter_range_m < 0:
        raise ValueError(f"clutter_range_m must be a finite number >= 0, got {clutter_range_m!r}")
    if guard_bins < 0:
        raise ValueError(f"guard_bins must be >= 0, got {guard_bins!r}")
    if isinstance(max_harmonic, bool) or not isinstance(max_harmonic, int) or not 1 <= max_harmonic <= 99:
        raise ValueError(f"max_harmonic must be an integer within 1…99, got {max_harmonic!r}")
    if not 0 < duty < 1:
        raise ValueError(f"duty must be within (0, 1), got {duty!r}")
    if sidebands not in SIDEBAND_MODES:
        raise ValueError(f"sidebands must be one of {SIDEBAND_MODES}, got {sidebands!r}")
    if if_lowpass_hz is not None and (isinstance(if_lowpass_hz, bool) or not isinstance(if_lowpass_hz, (int, float))
                                      or not math.isfinite(if_lowpass_hz) or if_lowpass_hz <= 0):
        raise ValueError(f"if_lowpass_hz must be a positive number or None, got {if_lowpass_hz!r}")
    if iq_sign not in (1, -1):
        raise ValueError(f"iq_sign must be +1 or -1, got {iq_sign!r}")
    width_hz = params.beat_hz_per_m * (max_range_m - min_range_m)
    if width_hz >= params.nyquist_hz:
        raise ValueError(f"max_range_m {max_range_m} m spans {width_hz / params.bin_hz:.0f} of the "
                         f"{params.samples_per_chirp} bins: the band cannot hold even one sideband")
    return _Model(radar=params, min_range_m=float(min_range_m), max_range_m=float(max_range_m),
                  clutter_range_m=float(clutter_range_m), guard_bins=float(guard_bins),
                  max_harmonic=max_harmonic, duty=float(duty), sidebands=sidebands,
                  if_lowpass_hz=None if if_lowpass_hz is None else float(if_lowpass_hz), iq_sign=iq_sign)


# --- components and clearances of explicit channels -----------------------------------------------------------

@dataclass(frozen=True)
class Component:
    """One band in the complex IF spectrum.

    Attributes:
        channel: the channel's label ("H", "V", "A0.H", …).
        f_mod_hz: that channel's modulation frequency.
        n: harmonic index (±1 = first-order sidebands, 0 = unmodulated copy at the beat).
        center_hz, low_hz, high_hz: wrapped band centre and edges in [−fs/2, fs/2); ``low_hz > high_hz`` when
            the band wraps around ±fs/2.
        level_db: amplitude relative to a first-order sideband, dB.
        used: whether the localizer uses this band (it must stay clean).
        nominal_hz: ``iq_sign · n · f_mod``, the component's frequency at zero range before wrapping.
        fs_hz: the complex sample rate the positions wrap at.
    """

    channel: str
    f_mod_hz: float
    n: int
    center_hz: float
    low_hz: float
    high_hz: float
    level_db: float
    used: bool
    nominal_hz: float
    fs_hz: float

    def describe(self) -> str:
        """E.g. "V 3rd harmonic +198.0 kHz (aliased to -15.3 kHz)"."""
        nominal = self.nominal_hz
        if self.n == 0:
            return f"{self.channel} unmodulated copy (at the beat)"
        name = "sideband" if abs(self.n) == 1 else f"{_ordinal(self.n)} harmonic"
        text = f"{self.channel} {name} {_khz(nominal)}"
        aliased = float((nominal + self.fs_hz / 2) % self.fs_hz - self.fs_hz / 2)
        if abs(aliased - nominal) > 1e-6:
            text += f" (aliased to {_khz(aliased)})"
        return text


def _components(channels, model: _Model) -> list[Component]:
    out = []
    for label, f in channels:
        for n in model.harmonics:
            if not bool(model.passes_if(f, n)):
                continue
            c = float(model.center(f, n))
            out.append(Component(
                channel=label, f_mod_hz=float(f), n=n, center_hz=c,
                low_hz=float(model.wrap(c - model.half_width_hz)), high_hz=float(model.wrap(c + model.half_width_hz)),
                level_db=20.0 * math.log10(harmonic_level(n, model.duty)), used=n in model.used,
                nominal_hz=float(model.iq_sign * n * f), fs_hz=model.radar.fs_hz))
    return out


@dataclass(frozen=True)
class Clearance:
    """How far a used sideband is from one obstacle (another component, the clutter zone or Nyquist)."""

    sideband: Component
    obstacle: str
    gap_bins: float  # negative = overlap
    obstacle_channel: str | None = None  # the channel the obstacle belongs to (None: clutter or Nyquist)


def _clearances(channels, model: _Model) -> list[Clearance]:
    """Every (used sideband, obstacle) pair with its gap in bins."""
    comps = _components(channels, model)
    bin_hz = model.radar.bin_hz
    beta = model.radar.beat_hz_per_m
    clutter_name = (f"the DC/clutter zone ({_khz(0.0, False)}…{_khz(model.iq_sign * beta * model.clutter_range_m)})")
    out = []
    for u in comps:
        if not u.used:
            continue
        for o in comps:
            if o is u:
                continue
            if o.channel == u.channel and bool(model.coincident(u.f_mod_hz, o.n, u.n)):
                continue
            out.append(Clearance(u, o.describe(), float(model.band_gap(u.center_hz, o.center_hz)) / bin_hz,
                                 o.channel))
        out.append(Clearance(u, clutter_name, float(model.clutter_gap(u.center_hz)) / bin_hz))
        out.append(Clearance(u, f"Nyquist (±{model.radar.nyquist_hz / 1e3:.1f} kHz)",
                             float(model.nyquist_gap(u.center_hz)) / bin_hz))
    return out


def _clearance_text(c: Clearance, model: _Model) -> str:
    u = c.sideband
    band = f"band {u.low_hz / 1e3:+.1f}…{u.high_hz / 1e3:+.1f} kHz"
    need = f"{model.guard_bins:g}-bin guard"
    if c.gap_bins < 0:
        return f"{u.describe()} ({band}) overlaps {c.obstacle} by {-c.gap_bins:.2f} bins (needs a {need})"
    return f"{u.describe()} ({band}) is only {c.gap_bins:.2f} bins from {c.obstacle} (needs a {need})"


@lru_cache(maxsize=4096)
def _pwm_problem(f_hz: float, duty: float) -> str | None:
    try:
        solve_pwm(f_hz, duty, choose_sysclk([f_hz]))
    except ValueError as exc:
        return str(exc)
    return None


def check_frequencies(f_h_hz: float, f_v_hz: float, radar: ChirpConfig | None = None, *, max_range_m: float = 5.0,
                      min_range_m: float = 0.3, clutter_range_m: float | None = None, guard_bins: float = 1.0,
                      max_harmonic: int = 5, other_anchors=(), duty: float = 0.5, sidebands: str = "both",
                      if_lowpass_hz: float | None = None, iq_sign: int = 1) -> list[str]:
    """Problems with modulating one anchor's H and V channels at (f_h_hz, f_v_hz) Hz for this radar.

    ``other_anchors`` is an iterable of (f_h_hz, f_v_hz) of anchors sharing the space: their components count as
    interference and their used sidebands must stay clean too. Returns an empty list when the pair is usable;
    otherwise one sentence per problem, naming the sideband, what it hits and by how much. The model and options
    are those of :func:`plan` (module docstring). Raises ValueError for malformed arguments.
    """
    model = _make_model(radar, max_range_m=max_range_m, min_range_m=min_range_m, clutter_range_m=clutter_range_m,
                        guard_bins=guard_bins, max_harmonic=max_harmonic, duty=duty, sidebands=sidebands,
                        if_lowpass_hz=if_lowpass_hz, iq_sign=iq_sign)
    ours = [("H", f_h_hz), ("V", f_v_hz)]
    names = {"H": "f_h_hz", "V": "f_v_hz"}
    try:
        others = []
        for i, pair in enumerate(other_anchors):
            for pol, f in zip("HV", _pair(pair, f"other_anchors[{i}]")):
                others.append((f"anchor {i + 1} {pol}", f))
                names[f"anchor {i + 1} {pol}"] = f"other_anchors[{i}]"
    except TypeError:
        raise ValueError("other_anchors must be an iterable of (f_h_hz, f_v_hz) pairs") from None
    problems = []
    for label, f in ours + others:
        if isinstance(f, bool) or not isinstance(f, (int, float, np.floating, np.integer)) or not math.isfinite(f):
            raise ValueError(f"{names[label]} must be a finite number, got {f!r}")
        if not 0 < f < model.radar.nyquist_hz:
            problems.append(f"{label} modulation {_khz(f, False)} must be within 0…fs/2 = "
                            f"{_khz(model.radar.nyquist_hz, False)}")
        elif label in ("H", "V"):
            bad = _pwm_problem(float(f), model.duty)
            if bad is not None:
                problems.append(f"{label} modulation {_khz(f, False)}: the anchor firmware cannot make it ({bad})")
    if problems:
        return problems
    for label, f in ours:
        for n in model.used:
            if not bool(model.passes_if(f, n)):
                problems.append(f"{label} sideband {_khz(model.iq_sign * n * f)} lies beyond the IF low-pass "
                                f"({_khz(model.if_lowpass_hz, False)})")
    mine = {"H", "V"}
    reported = set()
    for c in _clearances(ours + others, model):
        if c.gap_bins >= model.guard_bins:
            continue
        if c.sideband.channel in mine or c.obstacle_channel in mine:
            pair = frozenset((c.sideband.describe(), c.obstacle))
            if pair in reported:      # two used sidebands too close: one sentence, not one from each side
                continue
            reported.add(pair)
            problems.append(_clearance_text(c, model))
    return problems


def _pair(pair, name):
    vals = tuple(pair)
    if len(vals) != 2:
        raise ValueError(f"{name} must be a (f_h_hz, f_v_hz) pair, got {pair!r}")
    return vals


# --- the plan -----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class AnchorFrequencies:
    """One anchor's assignment.

    Attributes:
        id: anchor index (0-based).
        f_h_hz, f_v_hz: the frequencies the firmware really makes (achieved), Hz.
        f_h_nominal_hz, f_v_nominal_hz: the planned grid frequencies, Hz.
        sysclk_hz: the RP2040 system clock that makes them (``choose_sysclk``).
        exact: True when the firmware makes both nominal frequencies (taken to 1 mHz) with no error at sysclk_hz,
            i.e. when `mifly anchor set` reports both as exact.
    """

    id: int
    f_h_hz: float
    f_v_hz: float
    f_h_nominal_hz: float
    f_v_nominal_hz: float
    sysclk_hz: int
    exact: bool


@dataclass(frozen=True)
class Plan:
    """A frequency plan and the model it was made with.

    Attributes:
        anchors: one :class:`AnchorFrequencies` per anchor.
        radar: the chirp configuration planned for; ``params`` its derived quantities.
        planning_model: the model the plan was searched with; ``params``, ``min_range_m``, ``max_range_m``,
            ``clutter_range_m``, ``guard_bins``, ``max_harmonic``, ``duty``, ``sidebands``, ``if_lowpass_hz`` and
            ``iq_sign`` read through to it (see :func:`plan`).
        grid_hz, grid_name: the grid the frequencies were chosen on.
        margin_bins: the smallest clearance of any used sideband from anything, bins (≥ guard_bins).
    """

    anchors: tuple[AnchorFrequencies, ...]
    radar: ChirpConfig
    planning_model: _Model
    grid_hz: float
    grid_name: str
    margin_bins: float

    # the planning model's terms, read through (one source of truth: the model the plan was searched with)
    params = property(lambda self: self.planning_model.radar)
    min_range_m = property(lambda self: self.planning_model.min_range_m)
    max_range_m = property(lambda self: self.planning_model.max_range_m)
    clutter_range_m = property(lambda self: self.planning_model.clutter_range_m)
    guard_bins = property(lambda self: self.planning_model.guard_bins)
    max_harmonic = property(lambda self: self.planning_model.max_harmonic)
    duty = property(lambda self: self.planning_model.duty)
    sidebands = property(lambda self: self.planning_model.sidebands)
    if_lowpass_hz = property(lambda self: self.planning_model.if_lowpass_hz)
    iq_sign = property(lambda self: self.planning_model.iq_sign)

    def channels(self) -> list[tuple[str, float]]:
        """(label, achieved f_mod Hz) of every channel: "A0.H", "A0.V", "A1.H", …"""
        return [(f"A{a.id}.{pol}", f) for a in self.anchors for pol, f in (("H", a.f_h_hz), ("V", a.f_v_hz))]

    def model(self) -> _Model:
        return self.planning_model

    def components(self) -> list[Component]:
        """Every band of every channel in the complex IF spectrum."""
        return _components(self.channels(), self.model())

    def clearances(self) -> list[Clearance]:
        return _clearances(self.channels(), self.model())

    def radar_json(self) -> dict:
        r, p = self.radar, self.params
        return {"samples_per_chirp": r.samples_per_chirp, "chirps_per_frame": r.chirps_per_frame,
                "f_lower_hz": r.f_lower_hz, "f_upper_hz": r.f_upper_hz, "bandwidth_hz": r.bandwidth_hz,
                "ramp_time_s": r.ramp_time_s, "sample_rate_hz": p.fs_hz, "chirp_period_s": p.chirp_period_s,
                "bin_hz": p.bin_hz, "range_resolution_m": p.range_per_bin_m, "beat_hz_per_m": p.beat_hz_per_m}

    def to_json(self) -> dict:
        """``{"anchors": [{"id", "f_h_hz", "f_v_hz"}], "radar": {...}, "guard_bins": g}`` (achieved Hz)."""
        return {"anchors": [{"id": a.id, "f_h_hz": a.f_h_hz, "f_v_hz": a.f_v_hz} for a in self.anchors],
                "radar": self.radar_json(), "guard_bins": self.guard_bins}


class _TooManyCandidates(Exception):
    pass


def min_grid_hz(radar: RadarParams) -> float:
    """The finest grid [Hz] whose candidates (multiples below fs/2) stay within MAX_CANDIDATES."""
    return float(math.ceil(radar.nyquist_hz / MAX_CANDIDATES))


def _candidates(model: _Model, grid_hz: float) -> np.ndarray:
    if math.floor(model.radar.nyquist_hz / grid_hz) > MAX_CANDIDATES:
        raise _TooManyCandidates
    k = np.arange(1, int(math.floor(model.radar.nyquist_hz / grid_hz)) + 1)
    f = k * grid_hz
    f = f[f < model.radar.nyquist_hz]
    ok = [(_pwm_problem(float(x), model.duty) is None) for x in f]
    return f[np.asarray(ok, dtype=bool)] if len(f) else f


def _margins(model: _Model, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unary clearance (K,) and pairwise clearance (K, K) of candidate channels ``f`` (K,), in Hz.

    unary[i]: the smallest gap of i's used sidebands from its own other components, the clutter zone and Nyquist
    (−inf if a used sideband is cut by the IF low-pass). pair[i, j]: the smallest gap between a used sideband of
    one and any component of the other, both ways.
    """
    n_all = np.asarray(model.harmonics)
    present = model.passes_if(f[:, None], n_all[None, :])                       # (K, M)
    centers = model.center(f[:, None], n_all[None, :])                           # (K, M)
    unary = np.full(len(f), np.inf)
    cross = np.full((len(f), len(f)), np.inf)
    for m in model.used:
        mi = int(np.nonzero(n_all == m)[0][0])
        u = centers[:, mi]                                                       # (K,)
        unary = np.where(present[:, mi], unary, -np.inf)
        own = model.band_gap(u[:, None], centers)                                # (K, M)
        own = np.where(present & ~model.coincident(f[:, None], n_all[None, :], m), own, np.inf)
        unary = np.minimum(unary, own.min(axis=1))
        unary = np.minimum(unary, model.clutter_gap(u))
        unary = np.minimum(unary, model.nyquist_gap(u))
        for j in range(len(n_all)):
            g = model.band_gap(u[:, None], centers[None, :, j])                  # (K, K)
            g = np.where(present[None, :, j], g, np.inf)
            cross = np.minimum(cross, g)
    cross = np.minimum(cross, cross.T)
    return unary, cross


def _bits(mask: np.ndarray) -> int:
    """Bool vector → Python int with bit i set where mask[i]."""
    return int.from_bytes(np.packbits(mask, bitorder="little").tobytes(), "little")


class _Budget(Exception):
    pass


def _color_bound(cand: int, adj: list[int]) -> int:
    """Colours of a greedy colouring of the candidate set: no clique in it is larger (the branch-and-bound cut)."""
    colors = 0
    uncolored = cand
    while uncolored:
        colors += 1
        q = uncolored
        while q:
            low = q & -q
            q &= ~low & ~adj[low.bit_length() - 1]
            uncolored &= ~low
    return colors


def _find_clique(adj: list[int], nodes: int, size: int, budget: list[int]) -> list[int] | None:
    """A clique of ``size`` among node bitmask ``nodes`` (lowest indices first), or None."""
    # k-core pruning: a member needs size-1 neighbours within the candidate set.
    changed = True
    while changed:
        changed = False
        rest = nodes
        while rest:
            low = rest & -rest
            i = low.bit_length() - 1
            rest ^= low
            if (adj[i] & nodes).bit_count() < size - 1:
                nodes &= ~low
                changed = True
    if nodes.bit_count() < size:
        return None

    def dfs(chosen, cand):
        budget[0] -= 1
        if budget[0] < 0:
            raise _Budget
        if len(chosen) == size:
            return chosen
        if len(chosen) + _color_bound(cand, adj) < size:
            return None
        while cand:
            if len(chosen) + cand.bit_count() < size:
                return None
            low = cand & -cand
            i = low.bit_length() - 1
            cand ^= low
            found = dfs(chosen + [i], cand & adj[i])
            if found is not None:
                return found
        return None

    return dfs([], nodes)


class _Progress:
    """Passes messages on to ``callback`` once ``after_s`` seconds have passed since it was made."""

    #: at most one message per this many seconds (a refusal's suggestions run many small searches).
    MIN_INTERVAL_S = 1.0

    def __init__(self, callback: Callable[[str], None] | None, after_s: float):
        self.callback, self.after_s, self.t0 = callback, after_s, time.monotonic()
        self.last: float | None = None

    def __call__(self, message: str) -> None:
        now = time.monotonic()
        elapsed = now - self.t0
        if self.callback is None or elapsed < self.after_s:
            return
        if self.last is not None and now - self.last < min(self.MIN_INTERVAL_S, max(self.after_s, 0.0)):
            return
        self.last = now
        self.callback(f"{message} ({elapsed:.1f} s)")


@dataclass
class _SearchLog:
    """What the searches of one planning attempt ran into (internal)."""

    truncated: bool = False      # a feasibility search hit its node budget (a plan may exist)
    nodes_left: int | None = None  # a budget shared by all searches of this log (None: per-search budgets only)
    progress: "_Progress | None" = None

    def report(self, message: str) -> None:
        if self.progress is not None:
            self.progress(message)

    def budget(self, per_search: int) -> int:
        return per_search if self.nodes_left is None else max(0, min(per_search, self.nodes_left))

    def spend(self, nodes: int) -> None:
        if self.nodes_left is not None:
            self.nodes_left -= nodes

    @property
    def exhausted(self) -> bool:
        return self.nodes_left is not None and self.nodes_left <= 0


def _search(model: _Model, f: np.ndarray, size: int, log: _SearchLog, *,
            optimize: bool = True) -> tuple[list[float], float] | None:
    """The channel set of ``size`` frequencies from ``f`` with the largest smallest clearance, or None.

    ``optimize=False`` returns the first valid set found (feasibility only). The clearance is maximized to
    ``MARGIN_RESOLUTION_BINS``; an improvement search that exhausts its budget just ends the improvement.
    """
    if len(f) < size:
        return None
    unary, cross = _margins(model, f)
    guard = model.guard_hz - 1e-9
    if size == 1:
        best = int(np.argmax(unary))
        return ([float(f[best])], float(unary[best])) if unary[best] >= guard else None
    values = np.concatenate([unary, cross[np.triu_indices(len(f), 1)]])
    values = np.unique(values[values >= guard])
    if len(values) == 0:
        return None

    def clique_at(t, per_search):
        nodes_ok = unary >= t
        ok = (cross >= t) & nodes_ok[:, None] & nodes_ok[None, :]
        np.fill_diagonal(ok, False)
        budget = [log.budget(per_search)]
        start = budget[0]
        try:
            return _find_clique([_bits(row) for row in ok], _bits(nodes_ok), size, budget)
        finally:
            log.spend(start - max(budget[0], 0))

    try:
        found = clique_at(values[0], SEARCH_BUDGET_NODES)
    except _Budget:
        log.truncated = True
        return None
    if found is None:
        return None
    resolution = MARGIN_RESOLUTION_BINS * model.radar.bin_hz
    lo, hi = 0, len(values) - 1          # invariant: a clique exists at values[lo]
    while optimize and lo < hi and values[hi] - values[lo] > resolution:
        log.report(f"{size} channels found; raising the smallest clearance, now "
                   f"{values[lo] / model.radar.bin_hz:.2f} bins")
        mid = (lo + hi + 1) // 2
        try:
            c = clique_at(values[mid], IMPROVE_BUDGET_NODES)
        except _Budget:
            c = None
        if c is not None:
            lo, found = mid, c
        else:
            hi = mid - 1
    chosen = sorted(float(f[i]) for i in found)
    idx = list(found)
    margin = min(float(unary[idx].min()), min(float(cross[a, b]) for a in idx for b in idx if a != b))
    return chosen, margin


#: channel sets up to this size try every pairing into anchors (945 for 10); larger ones pair neighbours.
MAX_PAIRING_SEARCH_CHANNELS = 10


@lru_cache(maxsize=4096)
def _anchor_pwm(fh: float, fv: float, duty: float) -> AnchorFrequencies:
    """One anchor's PWM solution (id 0) for nominal (fh, fv) on the system clock that suits both."""
    sysclk = choose_sysclk([fh, fv])
    sh, sv = solve_pwm(fh, duty, sysclk), solve_pwm(fv, duty, sysclk)
    # exact is the firmware's own verdict (the request taken to 1 mHz is made with no error), so the plan calls a
    # frequency exact only when `mifly anchor set` will: 73 333.333 Hz is never exact, whatever the clock
    return AnchorFrequencies(id=0, f_h_hz=float(sh["achieved_hz"]), f_v_hz=float(sv["achieved_hz"]),
                             f_h_nominal_hz=fh, f_v_nominal_hz=fv, sysclk_hz=int(sysclk),
                             exact=bool(sh["exact"] and sv["exact"]))


def _pairings(items: list[float]):
    """Every way to split ``items`` (even length, sorted) into ordered pairs; neighbours-first comes first."""
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for j in range(len(rest)):
        for tail in _pairings(rest[:j] + rest[j + 1:]):
            yield [(first, rest[j])] + tail


def _assign(freqs: list[float], duty: float) -> list[AnchorFrequencies]:
    """Pair the planned channels into anchors so that as many anchors as possible are made exactly.

    Every channel is interchangeable in the spectrum model, so the pairing only matters to the firmware: both
    channels of one anchor share its system clock. Ties keep the lowest frequencies together.
    """
    freqs = sorted(freqs)
    if len(freqs) <= MAX_PAIRING_SEARCH_CHANNELS:
        candidates = _pairings(freqs)
    else:
        candidates = [[(freqs[2 * i], freqs[2 * i + 1]) for i in range(len(freqs) // 2)]]
    best, best_key = None, None
    for pairing in candidates:
        anchors = [_anchor_pwm(fh, fv, duty) for fh, fv in pairing]
        worst_err = max(max(abs(a.f_h_hz - a.f_h_nominal_hz), abs(a.f_v_hz - a.f_v_nominal_hz)) for a in anchors)
        key = (-sum(a.exact for a in anchors), worst_err)
        if best_key is None or key < best_key:
            best, best_key = anchors, key
        if best_key[0] == -len(anchors):
            break
    return [replace(a, id=i) for i, a in enumerate(best)]


def _try_plan(n_anchors, model: _Model, radar: ChirpConfig, grid_hz, log: _SearchLog, *,
              optimize: bool = True) -> Plan | None:
    grids = model.radar.preferred_grids() if grid_hz is None else [("a fixed grid", float(grid_hz))]
    for name, step in grids:
        f = _candidates(model, step)
        log.report(f"grid {step:g} Hz ({name}): {len(f)} candidate frequencies for {2 * n_anchors} channels")
        excluded = np.zeros(len(f), dtype=bool)
        while True:
            got = _search(model, f[~excluded], 2 * n_anchors, log, optimize=optimize)
            if got is None:
                break
            freqs, _ = got
            anchors = _assign(freqs, model.duty)
            channels = [(f"A{a.id}.{p}", x) for a in anchors for p, x in (("H", a.f_h_hz), ("V", a.f_v_hz))]
            clear = _clearances(channels, model)
            margin = min(c.gap_bins for c in clear)
            if margin >= model.guard_bins - 1e-9:
                return Plan(anchors=tuple(anchors), radar=radar, planning_model=model, grid_hz=step, grid_name=name,
                            margin_bins=margin)
            # the firmware's achieved frequencies broke the guard: drop the worst offender and search again
            worst = min(clear, key=lambda c: c.gap_bins).sideband.f_mod_hz
            nominal = {a.f_h_hz: a.f_h_nominal_hz for a in anchors} | {a.f_v_hz: a.f_v_nominal_hz for a in anchors}
            drop = np.isclose(f, nominal[worst]) & ~excluded
            if not drop.any():
                break
            excluded |= drop
    return None


def plan(n_anchors: int, max_range_m: float, *, min_range_m: float = 0.3, clutter_range_m: float | None = None,
         radar: ChirpConfig | None = None, guard_bins: float = 1.0, max_harmonic: int = 5,
         grid_hz: float | None = None, duty: float = 0.5, sidebands: str = "both",
         if_lowpass_hz: float | None = None, iq_sign: int = 1, suggest: bool = True,
         progress: Callable[[str], None] | None = None, progress_after_s: float = PROGRESS_AFTER_S) -> Plan:
    """Assign (f_H, f_V) to ``n_anchors`` anchors so every used sideband stays clean at ranges up to ``max_range_m``.

    Args:
        n_anchors: anchors to plan (1…16); each has an H and a V channel.
        max_range_m, min_range_m: the anchor's range interval (m); it sets each band's width.
        clutter_range_m: static clutter extends to this range (m); None = max_range_m.
        radar: the chirp configuration (default: the Position2Go power-on one).
        guard_bins: minimum gap in FFT bins between a used sideband and anything else.
        max_harmonic: highest harmonic order |n| considered.
        grid_hz: plan on multiples of this step; None = the preferred grids in order (RadarParams.preferred_grids).
        duty: the square waves' duty (0.5 → odd harmonics only).
        sidebands: "both" (the localizer's default: both first-order sidebands clean) or "clean" (only the
            clean-half sideband n = −1, away from the clutter).
        if_lowpass_hz: None = every harmonic aliases into the band (default; the IF anti-alias corner is not
            known); a value = harmonics whose band lies wholly above it are treated as filtered out.
        iq_sign: +1 or −1, the I/Q sign convention (hw_docs/frames.md §6). It mirrors every position (clutter
            included), so it changes where components are drawn, never which frequencies are valid.
        suggest: compute what would work when refusing (slower).
        progress: called with a one-line message at each stage of a search still running after
            ``progress_after_s`` seconds (None: silent).

    Among all valid channel sets on the first grid that has one, the plan maximizes the smallest clearance and
    then prefers the lowest frequencies. The channels are paired into anchors so that as many anchors as possible
    get both frequencies exactly from one system clock (the lower of each pair is f_H).
    Raises PlanError(reason) when no plan exists, ValueError for bad arguments.
    """
    if isinstance(n_anchors, bool) or not isinstance(n_anchors, (int, np.integer)) \
            or not 1 <= n_anchors <= MAX_ANCHORS:
        raise ValueError(f"n_anchors must be an integer within 1…{MAX_ANCHORS}, got {n_anchors!r}")
    n_anchors = int(n_anchors)
    radar = ChirpConfig() if radar is None else radar
    kw = dict(min_range_m=min_range_m, clutter_range_m=clutter_range_m, guard_bins=guard_bins,
              max_harmonic=max_harmonic, duty=duty, sidebands=sidebands, if_lowpass_hz=if_lowpass_hz, iq_sign=iq_sign)
    model = _make_model(radar, max_range_m=max_range_m, **kw)
    if grid_hz is not None:
        if isinstance(grid_hz, bool) or not isinstance(grid_hz, (int, float)) or not math.isfinite(grid_hz) \
                or not 0 < grid_hz < model.radar.nyquist_hz:
            raise ValueError(f"grid_hz must be within (0, fs/2 = {model.radar.nyquist_hz:.0f} Hz), got {grid_hz!r}")
        count = math.floor(model.radar.nyquist_hz / grid_hz)
        if count > MAX_CANDIDATES:
            raise ValueError(f"grid_hz {grid_hz:g} Hz gives {count} candidate frequencies below fs/2; the planner "
                             f"searches at most {MAX_CANDIDATES} (its memory grows with their square): use a grid "
                             f"of at least {min_grid_hz(model.radar):g} Hz")
    report = _Progress(progress, progress_after_s)
    log = _SearchLog(progress=report)
    got = _try_plan(n_anchors, model, radar, grid_hz, log)
    if got is not None:
        return got
    p = model.radar
    what = (f"{n_anchors} anchor{'s' if n_anchors > 1 else ''} at {min_range_m:g}–{max_range_m:g} m "
            f"({2 * n_anchors} channels of {2 * model.half_width_hz / p.bin_hz:.1f} bins each, harmonics to "
            f"{max_harmonic}{' aliasing' if if_lowpass_hz is None else ''}, {guard_bins:g}-bin guard) do not fit in "
            f"{p.samples_per_chirp} bins of {p.range_per_bin_m:.2f} m")
    grid_text = "the preferred grids" if grid_hz is None else f"a {grid_hz:g} Hz grid"
    if suggest:
        report("no plan; checking what would work instead")
    suggestions = _suggestions(n_anchors, radar, max_range_m, grid_hz, kw, report) if suggest else []
    reason = f"no plan: {what} on {grid_text}"
    if log.truncated:
        reason += (f" (the search stopped at its limit of {SEARCH_BUDGET_NODES} nodes, so a plan may still exist; "
                   f"a coarser grid searches faster)")
    if suggestions:
        reason += "; it would work with " + ", or ".join(suggestions)
    raise PlanError(reason, tuple(suggestions))


def _feasible(n_anchors, radar, max_range_m, grid_hz, kw, log: _SearchLog) -> bool:
    if log.exhausted:
        return False
    try:
        model = _make_model(radar, max_range_m=max_range_m, **kw)
    except ValueError:
        return False
    try:
        return _try_plan(n_anchors, model, radar, grid_hz, log, optimize=False) is not None
    except _TooManyCandidates:
        return False


def _suggestions(n_anchors, radar: ChirpConfig, max_range_m, grid_hz, kw, progress=None) -> list[str]:
    """Alternatives that do plan (each one verified), within a shared search budget."""
    log = _SearchLog(nodes_left=SUGGESTION_BUDGET_NODES, progress=progress)

    def _feasible_(n, r, m, g, k):
        return _feasible(n, r, m, g, k, log)

    return _suggest(n_anchors, radar, max_range_m, grid_hz, kw, _feasible_)


def _suggest(n_anchors, radar, max_range_m, grid_hz, kw, _feasible) -> list[str]:
    out = []
    n_now = radar.samples_per_chirp
    for n in ALLOWED_SAMPLES:
        if n <= n_now:
            continue
        fs = None if radar.sample_rate_hz is None else radar.sample_rate_hz * n / n_now
        try:
            bigger = radar.with_(samples_per_chirp=n, sample_rate_hz=fs)
        except ValueError:
            continue
        if _feasible(n_anchors, bigger, max_range_m, grid_hz, kw):
            out.append(f"{n} samples per chirp")
            break
    lo = kw["min_range_m"]
    tied = kw["clutter_range_m"] is None
    if _feasible(n_anchors, radar, lo + 0.1, grid_hz, kw):
        good, bad = lo + 0.1, max_range_m
        while bad - good > 0.05:
            mid = 0.5 * (good + bad)
            if _feasible(n_anchors, radar, mid, grid_hz, kw):
                good = mid
            else:
                bad = mid
        note = "" if tied else f" (clutter to {kw['clutter_range_m']:g} m)"
        out.append(f"a max range of {math.floor(good * 10) / 10:.1f} m{note}")
    if n_anchors > 1 and _feasible(1, radar, max_range_m, grid_hz, kw):
        good, bad = 1, n_anchors          # fewer anchors never make it harder: bisect
        while bad - good > 1:
            mid = (good + bad) // 2
            if _feasible(mid, radar, max_range_m, grid_hz, kw):
                good = mid
            else:
                bad = mid
        out.append(f"{good} anchor{'s' if good > 1 else ''}")
    b_now = radar.bandwidth_hz
    center = radar.center_hz

    def with_bw(b):
        return radar.with_(f_lower_hz=center - b / 2, f_upper_hz=center + b / 2)

    if _feasible(n_anchors, with_bw(b_now / 16), max_range_m, grid_hz, kw):
        good, bad = b_now / 16, b_now
        while bad - good > 1e6:
            mid = 0.5 * (good + bad)
            if _feasible(n_anchors, with_bw(mid), max_range_m, grid_hz, kw):
                good = mid
            else:
                bad = mid
        res = with_bw(good).range_resolution_m
        out.append(f"a bandwidth of {math.floor(good / 1e6):.0f} MHz ({res:.2f} m range bins)")
    if kw["sidebands"] == "both":
        clean = dict(kw, sidebands="clean")
        if _feasible(n_anchors, radar, max_range_m, grid_hz, clean):
            out.append("only the clean-half sideband used (sidebands='clean')")
    for step in FINER_GRIDS_HZ:
        if grid_hz is not None and step >= grid_hz:
            continue
        if _feasible(n_anchors, radar, max_range_m, step, kw):
            out.append(f"a {step:g} Hz grid")
            break
    return out


# --- presentation -------------------------------------------------------------------------------------------

_SYMBOL_FIRST_USED = "#"
_SYMBOL_FIRST_UNUSED = "="
_SYMBOL_DC = "0"
_SYMBOL_CLUTTER = "C"


def _symbol(c: Component) -> str:
    if c.used:
        return _SYMBOL_FIRST_USED
    if abs(c.n) == 1:
        return _SYMBOL_FIRST_UNUSED
    if c.n == 0:
        return _SYMBOL_DC
    return str(abs(c.n)) if abs(c.n) < 10 else "+"


def _priority(sym: str) -> int:
    return {"#": 4, "=": 3, "C": 2}.get(sym, 1)


def _spans(low, high, fs):
    """Non-wrapping pieces of a wrapped band [low, high] (low > high when it wraps)."""
    if low <= high:
        return [(low, high)]
    return [(low, fs / 2), (-fs / 2, high)]


def spectrum_chart(plan_: Plan, width: int | None = None) -> str:
    """A text chart of the complex IF band [−fs/2, fs/2): the DC/clutter zone and every channel's bands.

    One row per channel; one column per FFT bin (or per group of bins when N > 128). ``#`` = used sideband,
    ``=`` = unused first-order sideband, digits = harmonic order, ``0`` = unmodulated copy, ``C`` = clutter.
    Followed by the list of bands and the tightest clearance of each used sideband.
    """
    p = plan_.params
    fs = p.fs_hz
    n_cols = width if width is not None else min(p.samples_per_chirp, 128)
    col_hz = fs / n_cols
    model = plan_.model()
    comps = plan_.components()
    labels = [f"{lab} {f / 1e3:7.3f} kHz" for lab, f in plan_.channels()]
    lw = max([len(s) for s in labels] + [len("DC/clutter")]) + 2

    def row_for(bands):
        cells = [" "] * n_cols
        for lo, hi, sym in bands:
            for a, b in _spans(lo, hi, fs):
                c0 = int(math.floor((a + fs / 2) / col_hz))
                c1 = int(math.floor((b + fs / 2) / col_hz))
                for c in range(max(c0, 0), min(c1, n_cols - 1) + 1):
                    if cells[c] == " " or _priority(sym) > _priority(cells[c]):
                        cells[c] = sym
        return "".join("." if ch == " " else ch for ch in cells)

    beta = p.beat_hz_per_m
    cl = sorted([0.0, plan_.iq_sign * beta * plan_.clutter_range_m])
    lines = [f"complex IF band {-fs / 2e3:+.1f}…{fs / 2e3:+.1f} kHz, {n_cols} columns of {col_hz / 1e3:.2f} kHz "
             f"(1 bin = {p.bin_hz / 1e3:.2f} kHz = {p.range_per_bin_m:.2f} m); anchors at "
             f"{plan_.min_range_m:g}–{plan_.max_range_m:g} m, guard {plan_.guard_bins:g} bin(s), "
             f"harmonics to {plan_.max_harmonic}, grid {plan_.grid_hz:g} Hz ({plan_.grid_name})"]
    zero_col = int(math.floor((fs / 2) / col_hz))
    axis = [" "] * n_cols
    axis[0], axis[-1], axis[min(zero_col, n_cols - 1)] = "|", "|", "0"
    head_l, head_r = f"{-fs / 2e3:.1f}", f"+{fs / 2e3:.1f}"
    scale = head_l + " " * max(1, n_cols - len(head_l) - len(head_r)) + head_r
    lines.append(" " * lw + scale)
    lines.append(" " * lw + "".join(axis))
    lines.append("DC/clutter".ljust(lw) + row_for([(cl[0], cl[1], _SYMBOL_CLUTTER)]))
    for (lab, _), text in zip(plan_.channels(), labels):
        bands = [(c.low_hz, c.high_hz, _symbol(c)) for c in comps if c.channel == lab]
        lines.append(text.ljust(lw) + row_for(bands))
    lines.append("legend: # used sideband, = unused sideband, 3/5/7… harmonic order, 0 unmodulated copy, "
                 "C DC/clutter")
    lines.append("bands:")
    for c in comps:
        role = "used" if c.used else ""
        lines.append(f"  {c.describe():<52} {c.low_hz / 1e3:+8.1f} … {c.high_hz / 1e3:+8.1f} kHz "
                     f"{c.level_db:+6.1f} dB {role}".rstrip())
    lines.append("tightest clearance of each used sideband:")
    by_sb = {}
    for c in _clearances(plan_.channels(), model):
        key = (c.sideband.channel, c.sideband.n)
        if key not in by_sb or c.gap_bins < by_sb[key].gap_bins:
            by_sb[key] = c
    for c in by_sb.values():
        lines.append(f"  {c.sideband.describe():<40} {c.gap_bins:5.2f} bins from {c.obstacle}")
    return "\n".join(lines)


def plot_plan(plan_: Plan, path) -> None:
    """Write the spectrum allocation as a PNG (matplotlib, Agg backend): one row per channel plus clutter."""
    plan_figure(plan_).savefig(path, format="png")


def plan_figure(plan_: Plan):
    """The spectrum allocation as a matplotlib Figure (no pyplot state): one row per channel plus clutter, legend."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    p = plan_.params
    fs = p.fs_hz
    comps = plan_.components()
    chans = plan_.channels()
    fig = Figure(figsize=(11, 1.2 + 0.6 * (len(chans) + 1)), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    colors = {"used": "tab:green", "first": "tab:olive", "harm": "tab:orange", "dc": "tab:gray"}
    cl = sorted([0.0, plan_.iq_sign * p.beat_hz_per_m * plan_.clutter_range_m])
    ax.broken_barh([(cl[0] / 1e3, max((cl[1] - cl[0]) / 1e3, 0.05))], (-0.4, 0.8), color="tab:red", alpha=0.5)
    for row, (lab, _) in enumerate(chans, start=1):
        for c in comps:
            if c.channel != lab:
                continue
            kind = "used" if c.used else "first" if abs(c.n) == 1 else "dc" if c.n == 0 else "harm"
            for a, b in _spans(c.low_hz, c.high_hz, fs):
                ax.broken_barh([(a / 1e3, (b - a) / 1e3)], (row - 0.4, 0.8), color=colors[kind],
                               alpha=0.9 if c.used else 0.55)
                if c.n not in (0,) and b - a > 0.3 * (c.high_hz - c.low_hz if c.low_hz <= c.high_hz else b - a):
                    ax.text(0.5 * (a + b) / 1e3, row, f"{c.n:+d}", ha="center", va="center", fontsize=7)
    for x in (-fs / 2e3, fs / 2e3):
        ax.axvline(x, color="k", lw=0.8)
    ax.axvline(0, color="k", lw=0.5, ls=":")
    ax.set_yticks(range(len(chans) + 1))
    ax.set_yticklabels(["DC/clutter"] + [f"{lab} {f / 1e3:.2f} kHz" for lab, f in chans])
    ax.set_xlim(-fs / 2e3 * 1.02, fs / 2e3 * 1.02)
    ax.set_xlabel("complex IF frequency (kHz)")
    ax.set_title(f"anchor frequency plan: {p.samples_per_chirp} samples, fs {fs / 1e3:.1f} kHz, "
                 f"{plan_.min_range_m:g}–{plan_.max_range_m:g} m, guard {plan_.guard_bins:g} bin, "
                 f"min clearance {plan_.margin_bins:.2f} bins", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    legend = [Patch(color="tab:green", alpha=0.9, label="used sideband (must stay clean)"),
              Patch(color="tab:olive", alpha=0.55, label="first-order sideband, not used"),
              Patch(color="tab:orange", alpha=0.55, label="harmonic (label: order n), aliased mod fs"),
              Patch(color="tab:gray", alpha=0.55, label="unmodulated copy (n = 0)"),
              Patch(color="tab:red", alpha=0.5, label=f"DC and static clutter to {plan_.clutter_range_m:g} m")]
    ax.legend(handles=legend, loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=3, fontsize=7, frameon=False)
    fig.set_size_inches(11, 2.2 + 0.6 * (len(chans) + 1))
    fig.tight_layout()
    return fig
