"""The planner's search: which channel frequencies, paired into anchors, keep every used sideband clean.

Candidates are the multiples of a grid below fs/2 that the anchor firmware can make; the pairwise clearances of
all candidates (Hz; (K, K) matrices) turn the question into a clique search (branch and bound within node budgets),
whose smallest clearance is then raised by bisection. :func:`plan` runs it on the preferred grids, pairs the
channels into anchors so each is made exactly from one system clock, and on a refusal (:class:`PlanError`) re-plans
to find what would work. The budgets and bounds below are read here at call time (patch them on this module).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import Callable

import numpy as np

from anchor_fw.firmware.pwm_plan import choose_sysclk, solve_pwm
from anchor_fw.planner.frequency_plan import AnchorFrequencies, Plan
from anchor_fw.planner.model import RadarParams, _clearances, _make_model, _Model, _pwm_problem
from radar_hal.config import ALLOWED_SAMPLES, POWER_ON_CHIRP, ChirpConfig, frame_format_adc_rate_hz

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
#: a search still running after this many seconds reports its progress (the CLI prints it on stderr).
PROGRESS_AFTER_S = 2.0


class PlanError(ValueError):
    """No frequency plan exists; ``reason`` says why and what would work (``suggestions``)."""

    def __init__(self, reason: str, suggestions: tuple[str, ...] = ()):
        super().__init__(reason)
        self.reason = reason
        self.suggestions = tuple(suggestions)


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
        radar: the chirp configuration (default: ``radar_hal.config.POWER_ON_CHIRP``, the Position2Go's power-on
            chirp as a fresh board reports it, 213 675 Hz sampling).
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
    radar = POWER_ON_CHIRP if radar is None else radar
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
        fs = float(frame_format_adc_rate_hz(n, radar.ramp_time_s * 1e6))  # what the board sets for n samples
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
