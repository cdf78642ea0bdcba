"""What a plan is: :class:`AnchorFrequencies` (one anchor's assignment, Hz) and :class:`Plan` (the anchors, the radar
and the spectrum model the plan was searched with, its grid and its smallest clearance in bins).

A Plan recomputes its components and clearances from the model on demand and gives the ``--json`` document.
"""
from __future__ import annotations

from dataclasses import dataclass

from anchor_fw.planner.model import Clearance, Component, _clearances, _components, _Model
from radar_hal.config import ChirpConfig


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
