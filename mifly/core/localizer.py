"""The single-shot 6DoF localizer: two radars' frames + the anchor's modulation frequencies + IMU → pose fixes.

Two methods share one pipeline (hw_docs/localizer.md):

* ``"mifly"`` — all chirps and both RX combined, both sidebands (range independent of the exact modulation
  frequency, which is measured), ML sub-bin frequency with clutter/leakage subtraction, Doppler-corrected range,
  a detection test with a stated false-alarm probability (:mod:`mifly.core.detection`), exact direction-cosine
  geometry with lever arms, both frames referred to one instant (rotation and translation).
* ``"baseline"`` — the paper's plain method: first chirp, RX1 range, ×16 zero-padded FFT peak pick of the lower
  sideband with the nominal f_mod (Eq. 1), phase difference at that peak (Eq. 2), Eq. 3–5 with the two ranges
  averaged.

Both apply the same calibration (observation time = stamp − ``latency_s`` − the sampling-centroid offset, i.e. the
frame's sampling centroid, hw_docs/frames.md §8), the RX-range consistency check and the
IMU fusion (Eq. 13–15); the baseline gates on the paper's SNR (Eq. 7), which both report on every observation.

Here: :class:`Localizer` (input checks, pairing each H frame with a V frame, batching). Its parts: the settings
(:mod:`mifly.core.localizer_config`), the per-radar constants (:mod:`mifly.core.radar_setup`), frames →
observation records (:mod:`mifly.core.observations`), observation pairs → pose fixes (:mod:`mifly.core.pair_fix`,
with :mod:`mifly.core.attitude_motion`).
"""
from __future__ import annotations

import bisect
import logging
import os

import numpy as np

from mifly.core.calibration_record import Calibration
from mifly.core import dsp, geometry, radar_setup
from mifly.core.fix import NoFix, PoseFix, RadarObservation
from mifly.core.frames import RADAR_NAMES
from mifly.core.imu import ImuLog
from mifly.core.localizer_config import LocalizerConfig
from mifly.core.mountings import radar_mountings
from mifly.core.observations import FrameObserver
from mifly.core.pair_fix import PairFixer
from radar_hal.frame import RadarFrame

__all__ = ["Localizer", "LocalizerConfig", "PoseFix", "NoFix", "RadarObservation"]

_log = logging.getLogger(__name__)


class Localizer:
    """Single-shot 6DoF localizer (see module docstring).

    Args:
        radar_configs: {"H": ChirpConfig, "V": ChirpConfig}, each with 2 RX.
        f_mod_hz: {"H": nominal modulation frequency of the anchor's H pair, "V": of the V pair}, Hz.
        calibration: phase offsets, range biases, mountings, IMU time offset (identity by default).
        config: :class:`LocalizerConfig`.
    """

    def __init__(self, radar_configs: dict, f_mod_hz: dict, calibration: Calibration | None = None,
                 config: LocalizerConfig | None = None):
        self.config = LocalizerConfig() if config is None else config
        if not isinstance(self.config, LocalizerConfig):
            raise ValueError(f"config must be a LocalizerConfig, got {type(self.config).__name__}")
        self.calibration = Calibration.identity() if calibration is None else calibration
        if not isinstance(self.calibration, Calibration):
            raise ValueError(f"calibration must be a Calibration, got {type(self.calibration).__name__}")
        for name, d in (("radar_configs", radar_configs), ("f_mod_hz", f_mod_hz)):
            if not isinstance(d, dict) or set(d) != set(RADAR_NAMES):
                raise ValueError(f"{name} must be a dict with keys {RADAR_NAMES}, got {d!r}")
        self._setup = {n: radar_setup.make_radar_setup(n, radar_configs[n], f_mod_hz[n], self.config, self.calibration)
                       for n in RADAR_NAMES}
        self._R_mount, self._arms, _ = radar_mountings(self.calibration)
        if self.config.method == "baseline":
            try:
                geometry.check_paper_mounting(self._R_mount)
            except ValueError as exc:
                raise ValueError(f"calibration: {exc}") from None
        self.kernels, self.kernels_status = _resolve_kernels(self.config, radar_configs)
        self._observer = FrameObserver(self._setup, self.config, self.kernels)  # frames → observation records
        self._fixer = PairFixer(self.config, self.calibration, self._R_mount, self._arms)  # pairs → pose fixes

    @property
    def f_mod_hz(self) -> dict:
        """``{"H": Hz, "V": Hz}``: the anchor's nominal modulation frequencies this localizer searches for."""
        return {n: float(self._setup[n].f_mod_hz) for n in RADAR_NAMES}

    def warm_up(self) -> float:
        """Compile ours' estimator kernels (or load them from numba's on-disk cache) now, so that the first frame
        does not pay for it; returns the seconds it took (0.0 on the numpy path). The live pipeline calls it
        before its first frame."""
        if self.kernels != "numba":
            return 0.0
        from mifly.core.dsp import numba_kernels

        return numba_kernels.warm_up()

    def detection_threshold(self, radar: str, num_chirps: int) -> float:
        """Ours' detection threshold on ``T_max`` for a frame of ``radar`` with ``num_chirps`` chirps
        (:func:`mifly.core.detection.detection_threshold` at ``false_alarm_probability``)."""
        return radar_setup.detection_threshold(self._setup[radar], self.config, num_chirps)

    # ------------------------------------------------------------------------------------------------------
    def observe(self, radar: str, frame: RadarFrame) -> RadarObservation | NoFix:
        """Range, direction cosine and quality of the anchor in one radar frame, or NoFix with the reason."""
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        radar_setup.check_frame(self._setup[radar], frame, "frame")
        with dsp.single_thread_blas(), dsp.heap_headroom():
            return self._observer.observe_batch(radar, [frame])[0]

    def observe_batch(self, radar: str, frames: list) -> list:
        """:meth:`observe` for many frames of one radar at once (batched DSP); one result per frame, in order."""
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        for i, f in enumerate(frames):
            radar_setup.check_frame(self._setup[radar], f, f"frames[{i}]")
        with dsp.single_thread_blas(), dsp.heap_headroom():
            return self._observer.observe_batch(radar, list(frames))

    def fix(self, frame_h: RadarFrame, frame_v: RadarFrame, imu: ImuLog) -> PoseFix | NoFix:
        """One pose from an H and a V frame and the IMU log."""
        return self.fix_observed(frame_h, frame_v, imu)

    @property
    def observes_ahead(self) -> bool:
        """Whether :meth:`fix_observed` with observations from :meth:`observe` equals :meth:`fix` bit for bit (the
        compiled estimator runs each frame alone either way; the numpy path batches the pair, which rounds
        differently) — the live loop then observes each frame as it arrives, before its partner does."""
        return self.kernels == "numba" and self.config.method == "mifly"

    def fix_observed(self, frame_h: RadarFrame, frame_v: RadarFrame, imu: ImuLog, obs_h=None,
                     obs_v=None) -> PoseFix | NoFix:
        """:meth:`fix` with either frame's observation already made (``obs_h``/``obs_v``: what :meth:`observe`
        returned for that very frame, or None to observe it now; both None: the pair observed together, in one
        batched call). See :attr:`observes_ahead`."""
        radar_setup.check_frame(self._setup["H"], frame_h, "frame_h")
        radar_setup.check_frame(self._setup["V"], frame_v, "frame_v")
        if not isinstance(imu, ImuLog):
            raise ValueError(f"imu must be an ImuLog, got {type(imu).__name__}")
        t_h = float(frame_h.timestamp_s) - self._setup["H"].stamp_to_obs_s
        t_v = float(frame_v.timestamp_s) - self._setup["V"].stamp_to_obs_s
        with dsp.single_thread_blas(), dsp.heap_headroom():
            both = self._observer.observe_pair_together(frame_h, frame_v) if obs_h is None and obs_v is None \
                else None
            if both is None:
                both = (obs_h if obs_h is not None else self._observer.observe_batch("H", [frame_h])[0],
                        obs_v if obs_v is not None else self._observer.observe_batch("V", [frame_v])[0])
            oh, ov = both
            if self.kernels == "numba":  # the fast path: the pair's pose on Python floats (same steps)
                return self._fixer.fix_one(oh, ov, t_h, t_v, imu)
            return self._fixer.fix_pairs([(oh, ov, t_h, t_v)], imu, history=True)[0]

    def run(self, frames_h: list, frames_v: list, imu: ImuLog) -> list:
        """Fixes for a whole recording: each H frame paired with the closest-in-time unused V frame.

        Returns one ``PoseFix | NoFix`` per H frame, in time order.
        """
        if not isinstance(imu, ImuLog):
            raise ValueError(f"imu must be an ImuLog, got {type(imu).__name__}")
        for name, frames, label in (("H", frames_h, "frames_h"), ("V", frames_v, "frames_v")):
            if not isinstance(frames, (list, tuple)):
                raise ValueError(f"{label} must be a list of RadarFrame, got {type(frames).__name__}")
            for i, f in enumerate(frames):
                radar_setup.check_frame(self._setup[name], f, f"{label}[{i}]")
        th = np.array([f.timestamp_s for f in frames_h], dtype=float) - self._setup["H"].stamp_to_obs_s
        tv = np.array([f.timestamp_s for f in frames_v], dtype=float) - self._setup["V"].stamp_to_obs_s
        order_h = np.argsort(th, kind="stable")
        order_v = np.argsort(tv, kind="stable")
        fh = [frames_h[i] for i in order_h]
        fv = [frames_v[i] for i in order_v]
        th, tv = th[order_h], tv[order_v]
        with dsp.single_thread_blas(), dsp.heap_headroom():
            return self._run_sorted(fh, fv, th, tv, imu)

    def _run_sorted(self, fh: list, fv: list, th: np.ndarray, tv: np.ndarray, imu: ImuLog) -> list:
        pairs = _pair_closest(th, tv, self.config.max_pair_dt_s)
        used_v = sorted({j for j in pairs if j >= 0})
        obs_h = self._observer.observe_batch("H", fh)
        obs_v_list = self._observer.observe_batch("V", [fv[j] for j in used_v])
        obs_v = dict(zip(used_v, obs_v_list))
        out = [None] * len(fh)
        todo = []
        for i, j in enumerate(pairs):
            if j < 0 or abs(tv[j] - th[i]) > self.config.max_pair_dt_s:
                nearest = "none" if j < 0 else f"{abs(tv[j] - th[i]):.4f} s away"
                out[i] = NoFix.of(float(th[i]), "V", "no V frame close in time",
                                  f"none within {self.config.max_pair_dt_s:g} s of the H frame at {th[i]:.4f} s "
                                  f"(closest unused: {nearest})")
            else:
                todo.append((i, (obs_h[i], obs_v[j], th[i], tv[j])))
        for (i, _), res in zip(todo, self._fixer.fix_pairs([p for _, p in todo], imu)):
            out[i] = res
        return out


def _resolve_kernels(config: LocalizerConfig, radar_configs: dict) -> tuple:
    """``(kernels, status)``: the estimator implementation this localizer runs ("numba" or "numpy") and a
    sentence saying which (and why not numba, when it was asked for and cannot run); logged once."""
    want = config.kernels
    if want == "auto":
        env = os.environ.get("MIFLY_KERNELS", "").strip().lower()
        if env == "numpy":
            return "numpy", "numpy estimator (MIFLY_KERNELS=numpy)"
    if config.method != "mifly":
        return "numpy", "numpy (the baseline has no compiled path)"
    if want == "numpy":
        return "numpy", "numpy estimator (selected)"
    from mifly.core.dsp import numba_kernels

    kinds = [numba_kernels.resolve(want, radar_configs[n].samples_per_chirp, config.detection_zero_pad)
             for n in RADAR_NAMES]
    kernels, status = next((k for k in kinds if k[0] == "numpy"), kinds[0])
    asked = want == "numba" or os.environ.get("MIFLY_KERNELS", "").strip().lower() == "numba"
    (_log.warning if asked and kernels != "numba" else _log.info)("localizer: %s", status)
    return kernels, status


def _pair_closest(th: np.ndarray, tv: np.ndarray, max_dt_s: float) -> list:
    """For sorted H times, the index of the closest not-yet-used sorted V time (−1 if none left), greedily in
    H time order. A V frame is used up only by a pair within ``max_dt_s``. (On Python floats and lists: the same
    comparisons as numpy's float64 ones; the nearest unused V frame on either side found through skip pointers
    over the used ones, with path compression, instead of stepping over each.)"""
    tvl = tv.tolist()
    n = len(tvl)
    # left[k]: a V index ≤ k to look at next for "the largest unused index ≤ k" (−1: none); right[k] likewise for
    # "the smallest unused index ≥ k" (n: none). Unused k points at itself.
    left = list(range(n))
    right = list(range(n + 1))

    def unused_left(k):
        root = k
        while root >= 0 and left[root] != root:
            root = left[root]
        while k >= 0 and left[k] != k:  # path compression
            left[k], k = root, left[k]
        return root

    def unused_right(k):
        root = k
        while root < n and right[root] != root:
            root = right[root]
        while k < n and right[k] != k:
            right[k], k = root, right[k]
        return root

    out = []
    for t in th.tolist():
        j = bisect.bisect_left(tvl, t)  # np.searchsorted(tv, t) (side "left")
        lo = unused_left(j - 1)
        hi = unused_right(j)
        if lo < 0 and hi >= n:
            out.append(-1)
            continue
        if lo < 0:
            best = hi
        elif hi >= n:
            best = lo
        else:  # the first of the two on a tie, as min() picks it
            best = hi if abs(tvl[hi] - t) < abs(tvl[lo] - t) else lo
        if abs(tvl[best] - t) <= max_dt_s:
            left[best] = best - 1  # used
            right[best] = best + 1
        out.append(best)
    return out
