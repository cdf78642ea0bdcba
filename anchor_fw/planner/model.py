"""The planner's spectrum model: the rules that say where a channel's components fall and what counts as clean.

``RadarParams`` (the radar quantities a plan depends on, SI units), the square wave's harmonic levels, the internal
``_Model`` (band centres, widths and gaps, Hz, positions wrapped to [−fs/2, fs/2)), the components and clearances
of explicit channels (gaps in FFT bins), and :func:`check_frequencies`, which judges one anchor's (f_H, f_V) pair.
The model itself is described in the package docstring (:mod:`anchor_fw.planner`) and hw_docs/anchor-planning.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from anchor_fw.firmware.pwm_plan import choose_sysclk, solve_pwm
from radar_hal.config import POWER_ON_CHIRP, ChirpConfig

SIDEBAND_MODES = ("both", "clean")
#: own harmonics closer than this to a used sideband's position count as "the same position" (harmless).
COINCIDENT_TOL_BINS = 0.02
#: harmonics weaker than this amplitude relative to the first order (−40 dB) are left out of the spectrum model:
#: an even harmonic of a duty that misses 50 % by one PWM count (0.500276 → −61 dB) is below any IF noise floor.
HARMONIC_FLOOR = 0.01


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
        radar = POWER_ON_CHIRP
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

