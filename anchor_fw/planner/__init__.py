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


The package's parts: :mod:`~anchor_fw.planner.model` (the spectrum model, components, clearances,
:func:`check_frequencies`), :mod:`~anchor_fw.planner.frequency_plan` (:class:`Plan`, :class:`AnchorFrequencies`),
:mod:`~anchor_fw.planner.search` (the clique search, :func:`plan`, the refusals' suggestions and the search
budgets), :mod:`~anchor_fw.planner.report` (the text chart) and :mod:`~anchor_fw.planner.plot` (the PNG).

This package must not import ``mifly`` (device layer); it uses ``radar_hal.config`` and the firmware's PWM
arithmetic (``anchor_fw.firmware.pwm_plan``) so that only frequencies the anchor can make are planned.
"""
from anchor_fw.planner.frequency_plan import AnchorFrequencies, Plan
from anchor_fw.planner.model import (COINCIDENT_TOL_BINS, HARMONIC_FLOOR, SIDEBAND_MODES, Clearance, Component,
                                     RadarParams, check_frequencies, harmonic_level)
from anchor_fw.planner.plot import plan_figure, plot_plan
from anchor_fw.planner.report import spectrum_chart
from anchor_fw.planner.search import (FINER_GRIDS_HZ, IMPROVE_BUDGET_NODES, MARGIN_RESOLUTION_BINS, MAX_ANCHORS,
                                      MAX_CANDIDATES, MAX_PAIRING_SEARCH_CHANNELS, PROGRESS_AFTER_S,
                                      SEARCH_BUDGET_NODES, SUGGESTION_BUDGET_NODES, PlanError, min_grid_hz, plan)

__all__ = ["AnchorFrequencies", "COINCIDENT_TOL_BINS", "Clearance", "Component", "FINER_GRIDS_HZ", "HARMONIC_FLOOR",
           "IMPROVE_BUDGET_NODES", "MARGIN_RESOLUTION_BINS", "MAX_ANCHORS", "MAX_CANDIDATES",
           "MAX_PAIRING_SEARCH_CHANNELS", "PROGRESS_AFTER_S", "Plan", "PlanError", "RadarParams",
           "SEARCH_BUDGET_NODES", "SIDEBAND_MODES", "SUGGESTION_BUDGET_NODES", "check_frequencies", "harmonic_level",
           "min_grid_hz", "plan", "plan_figure", "plot_plan", "spectrum_chart"]
