"""Frames → per-radar observation records for the localizer: :class:`FrameObserver` turns a batch of one radar's
frames (or the H and V frames of one pair) into a :class:`~mifly.core.fix.RadarObservation` or a
:class:`~mifly.core.fix.NoFix` with the reason, per frame.

Ours ("mifly"): the sideband pair of every frame (:mod:`mifly.core.dsp`), then range (m, Doppler-corrected, bias
removed), direction cosine, the paper's SNR (Eq. 7, dB), their variances and the checks (detection test, sideband
balance, mirror image, f_mod off nominal). The baseline: the paper's FFT peak pick (Eq. 1–2). Both end in
:meth:`FrameObserver._records`, which applies the checks common to both (hw_docs/localizer.md §5).
"""
from __future__ import annotations

import numpy as np

from mifly.core import detection, dsp
from mifly.core.dsp.baseline import _paper_snr_db
from mifly.core.dsp.sideband import _sideband_pair
from mifly.core.fix import NoFix, RadarObservation
from mifly.core.frames import wrap_angle
from mifly.core.localizer_config import LocalizerConfig
from mifly.core.radar_setup import detection_threshold
from radar_hal.config import SPEED_OF_LIGHT_M_S
from radar_hal.frame import RadarFrame

__all__ = ["FrameObserver", "RX_DIFF_SIGMA", "MIRROR_REJECT_DB"]

#: The RX-range check's limit is at least this many σ of the difference's noise (hw_docs/localizer.md §5).
RX_DIFF_SIGMA = 5.0
#: A frame whose sideband pair is this much stronger mirrored through DC is refused as "wrong iq_sign", dB.
MIRROR_REJECT_DB = 6.0


class FrameObserver:
    """Observation records of radar frames (module docstring); the frames are checked by the caller
    (:func:`mifly.core.radar_setup.check_frame`).

    Args:
        setup: {"H": RadarSetup, "V": RadarSetup} (:func:`mifly.core.radar_setup.make_radar_setup`).
        config: the :class:`~mifly.core.localizer_config.LocalizerConfig` the setups were made with.
        kernels: "numpy" (the reference estimator, :func:`mifly.core.dsp.sideband._sideband_pair`) or "numba"
            (its compiled form, :func:`mifly.core.dsp.numba_kernels.sideband_pair`), as resolved by the localizer.
    """

    def __init__(self, setup: dict, config: LocalizerConfig, kernels: str = "numpy"):
        if kernels not in ("numpy", "numba"):
            raise ValueError(f"kernels must be 'numpy' or 'numba', got {kernels!r}")
        self._setup = setup
        self.config = config
        self.kernels = kernels
        self._row_cache: dict = {}  # per-radar constants of the records, per (radars, chirps)

    def observe_batch(self, name: str, frames: list) -> list:
        """A record per frame of radar ``name``, in order (frames grouped by chirp count, ``batch_size`` at a time)."""
        out = [None] * len(frames)
        by_chirps: dict[int, list[int]] = {}
        for i, f in enumerate(frames):
            by_chirps.setdefault(f.num_chirps, []).append(i)
        bs = self.config.batch_size
        for idx in by_chirps.values():
            for k in range(0, len(idx), bs):
                chunk = idx[k:k + bs]
                if self.kernels == "numba":  # the codes straight to the DC-removed cube
                    from mifly.core.dsp.numba_kernels import prepare_frames

                    x, dead = prepare_frames([frames[i].codes for i in chunk], self.config.iq_sign)
                else:
                    cube = np.stack([frames[i].iq() for i in chunk])  # (B, R, M, N)
                    x = dsp.prepare_cube(cube, self.config.iq_sign)
                    dead = np.all(x == 0.0, axis=(1, 2, 3))  # constant codes: stuck ADC or RX disconnected
                lat = self._setup[name].stamp_to_obs_s
                for i in np.asarray(chunk)[dead]:
                    out[i] = NoFix.of(float(frames[i].timestamp_s) - lat, name, "frame carries no signal",
                                      "every sample of every chirp equal (ADC stuck or RX disconnected)")
                live = [i for i, d in zip(chunk, dead) if not d]
                if not live:
                    continue
                # observation time: the stamp minus this radar's calibrated latency (hw_docs/localizer.md §6)
                t = np.array([frames[i].timestamp_s for i in live], dtype=float) - lat
                xl = x[~dead] if dead.any() else x  # (no copy of the cube when every frame is live)
                if self.config.method == "mifly":
                    res = self._observe_ours(name, xl, t)
                else:
                    res = self._observe_baseline(name, xl, t)
                for i, r in zip(live, res):
                    out[i] = r
        return out

    def _sideband_pairs(self, names: list, x: np.ndarray) -> dsp.SidebandPair:
        """:func:`dsp.find_sideband_pair` on ``x (B, R, M, N)``, frame b from radar ``names[b]`` (one radar for
        a batch, or the H and V frames of one pair together when their setups allow it)."""
        c = self.config
        B, R, M, N = x.shape
        st = self._setup[names[0]]
        if len(set(names)) == 1:
            km, steering = np.full(B, st.kappa_mod), st.scan_steering
        else:  # the per-frame modulation frequencies and steerings of a mixed batch, built once per radar order
            key = ("steering", tuple(names))
            if key not in self._row_cache:
                self._row_cache[key] = (np.array([self._setup[n].kappa_mod for n in names]),
                                        np.stack([self._setup[n].scan_steering for n in names]))
            km, steering = self._row_cache[key]
        # the search limits and the configuration were checked once (construction), the cube is prepare_cube's:
        # the unchecked entry point, with find_sideband_pair's defaults for what the configuration does not set
        estimator = _sideband_pair
        if self.kernels == "numba":
            from mifly.core.dsp.numba_kernels import sideband_pair as estimator
        return estimator(
            x.reshape(B, R * M, N), km, st.kappa_beat_lo, st.kappa_beat_hi,
            **dict(dsp.SEARCH_DEFAULTS, n_rx=R, tol_bins=st.tol_bins, pad=c.detection_zero_pad,
                   max_interferers=c.max_interferers, interferer_min_db=c.interferer_min_db,
                   trend_order=c.trend_order, scan_steering=steering))

    def observe_pair_together(self, frame_h: RadarFrame, frame_v: RadarFrame):
        """Ours on one H and one V frame in a single batched call (half the per-call overhead of two), or None
        when their shapes or search windows differ or a frame carries no signal (then the general path)."""
        sh, sv = self._setup["H"], self._setup["V"]
        if self.config.method != "mifly" or frame_h.codes.shape != frame_v.codes.shape or any(
                getattr(sh, k) != getattr(sv, k) for k in ("kappa_beat_lo", "kappa_beat_hi", "tol_bins")) \
                or sh.scan_steering.shape != sv.scan_steering.shape:
            return None
        if self.kernels == "numba":  # the codes straight to the DC-removed cube, and whether a frame is dead
            from mifly.core.dsp.numba_kernels import prepare_pair

            x, dead = prepare_pair(frame_h.codes, frame_v.codes, self.config.iq_sign)
        else:
            x = dsp.prepare_cube(np.stack([frame_h.iq(), frame_v.iq()]), self.config.iq_sign)
            dead = np.any(np.all(x == 0.0, axis=(1, 2, 3)))
        if dead:
            return None
        sp = self._sideband_pairs(["H", "V"], x)
        t = np.array([float(frame_h.timestamp_s) - sh.stamp_to_obs_s, float(frame_v.timestamp_s) - sv.stamp_to_obs_s])
        return self._ours_records(["H", "V"], sp, t, x.shape[1:])

    def _observe_ours(self, name: str, x: np.ndarray, t: np.ndarray) -> list:
        return self._ours_records([name] * x.shape[0], self._sideband_pairs([name] * x.shape[0], x), t, x.shape[1:])

    def _row_constants(self, names: list, num_chirps: int) -> dict:
        """The per-radar constants ``_ours_records`` needs, for frames from radars ``names``: scalars when they are
        all one radar's, else ``(B,)`` arrays (the H and V frames of one pair). Cached per (names, chirps)."""
        key = (tuple(names) if len(set(names)) > 1 else (names[0],), num_chirps)
        cache = self._row_cache
        if key in cache:
            return cache[key]
        keys = ("bin_hz", "chirp_period_s", "center_hz", "beat_hz_per_m")
        skeys = ("range_per_bin_m", "range_bias_m", "sin_per_rad", "rx_phase_offset_rad", "kappa_mod", "f_mod_hz")

        def one(n):
            st = self._setup[n]
            return [getattr(st.cfg, k) for k in keys] + [getattr(st, k) for k in skeys] + \
                [detection_threshold(st, self.config, num_chirps)]
        names_all = keys + skeys + ("threshold",)
        if len(set(names)) == 1:
            out = dict(zip(names_all, one(names[0])))
        else:
            out = dict(zip(names_all, np.array([one(n) for n in names]).T))
        cache[key] = out
        return out

    def _ours_numbers(self, names: list, sp: dsp.SidebandPair, k: dict, shape: tuple) -> dict:
        """The numbers of ours' records of frames from radars ``names`` (numpy; the compiled counterpart is
        :func:`mifly.core.dsp.numba_kernels.record_numbers`): ``(B,)`` arrays ``f_mod_meas`` (Hz), ``velocity``
        (m/s), ``rng`` (m), ``s``, ``snr`` (dB, Eq. 7), ``var_range`` (m²), ``var_sin``, ``snr_post`` (dB),
        ``stat`` and its threshold ``u``, ``imbalance_db``, ``outside`` (bool), and ``rng_rx (B, R)`` (m)."""
        c = self.config
        st = self._setup[names[0]]
        R, M, N = shape
        col = (lambda v: v) if np.ndim(k["kappa_mod"]) == 0 else (lambda v: v[:, None])
        f_mod_meas = 0.5 * (sp.kappa[:, 1] - sp.kappa[:, 0]) * k["bin_hz"]
        f_d = dsp.doppler_hz_from_sidebands(sp.amplitude[:, 0], sp.amplitude[:, 1], k["chirp_period_s"])
        velocity = f_d * SPEED_OF_LIGHT_M_S / (2.0 * k["center_hz"])
        corr = np.where(np.isfinite(f_d) & c.doppler_correction, f_d, 0.0) / k["beat_hz_per_m"]
        rng = 0.5 * sp.kappa.sum(axis=1) * k["range_per_bin_m"] - corr - k["range_bias_m"]
        rng_rx = 0.5 * sp.kappa_rx.sum(axis=1) * col(k["range_per_bin_m"]) - corr[:, None] - col(k["range_bias_m"])
        dphi = dsp.phase_difference(sp.amplitude[:, :, 0, :], sp.amplitude[:, :, 1, :], axis=(1, 2))
        s = k["sin_per_rad"] * wrap_angle(dphi - k["rx_phase_offset_rad"])
        # the paper's SNR over each sideband's band; the bands depend on the radar's f_mod
        snr = np.empty(len(names))
        for name in dict.fromkeys(names):
            rows = [b for b, n in enumerate(names) if n == name]
            rows = slice(None) if len(rows) == len(names) else rows
            km = self._setup[name].kappa_mod
            # the estimator's own (finite) spectra: the checks of the public paper_snr_db are not needed here
            snr[rows] = np.minimum(*(_paper_snr_db(
                sp.own_power_bins[rows, i], sp.own_peak_power[rows, i], st.kappa_beat_lo + sg * km - st.tol_bins,
                st.kappa_beat_hi + sg * km + st.tol_bins, sp.kappa[rows, i], c.snr_gap_bins)
                for i, sg in enumerate((-1.0, 1.0))))
        eta_total = sp.eta * (R * M)  # per sideband, integrated over blocks
        var_range = k["range_per_bin_m"] ** 2 / 4.0 * dsp.frequency_crb_bins2(eta_total, N).sum(axis=1)
        var_sin = k["sin_per_rad"] ** 2 / (M * sp.eta.sum(axis=1))
        snr_post = 10.0 * np.log10(0.5 * sp.eta.sum(axis=1))
        # a real anchor's two first-order sidebands carry equal power (a real switching waveform: |c₋₁| = |c₁|);
        # a strong tone on one side and a weak one on the other is a pair of unrelated tones (the other
        # channel's sideband and a harmonic, say) that happens to sit at this channel's spacing
        lo_up = sp.detection_sides
        imbalance_db = 10.0 * np.log10(np.maximum(lo_up.max(axis=1), 1e-300) / np.maximum(lo_up.min(axis=1), 1e-300))
        outside = detection.pair_outside_scan(sp.kappa, st.kappa_beat_lo, st.kappa_beat_hi)
        return dict(f_mod_meas=f_mod_meas, velocity=velocity, rng=rng, rng_rx=rng_rx, s=s, snr=snr,
                    var_range=var_range, var_sin=var_sin, snr_post=snr_post, stat=sp.detection_statistic,
                    u=np.broadcast_to(k["threshold"], rng.shape), imbalance_db=imbalance_db, outside=outside)

    def _compiled_numbers(self, names: list, sp: dsp.SidebandPair, k: dict) -> dict:
        """:meth:`_ours_numbers` by the compiled kernel (:func:`mifly.core.dsp.numba_kernels.record_numbers`)."""
        from mifly.core.dsp import numba_kernels

        key = ("consts", tuple(names), sp.kappa.shape[0])
        cache = self._row_cache
        consts = cache.get(key)
        if consts is None:
            consts = np.ascontiguousarray(np.broadcast_to(
                np.array([k[n] for n in numba_kernels.RECORD_CONSTANTS], dtype=float).T,
                (len(names), len(numba_kernels.RECORD_CONSTANTS))))
            cache[key] = consts
        st = self._setup[names[0]]
        c = self.config
        return numba_kernels.record_numbers(sp, consts, st.kappa_beat_lo, st.kappa_beat_hi, st.tol_bins,
                                            c.snr_gap_bins, c.doppler_correction, SPEED_OF_LIGHT_M_S)

    def _ours_records(self, names: list, sp: dsp.SidebandPair, t: np.ndarray, shape: tuple) -> list:
        """Records (RadarObservation or NoFix) of frames ``b`` from radar ``names[b]``: one radar's batch, or the H
        and V frames of one pair (the search window and its tolerance are then the same for both)."""
        c = self.config
        st = self._setup[names[0]]
        R, M, N = shape
        k = self._row_constants(names, M)
        at = (lambda v, b: v) if np.ndim(k["kappa_mod"]) == 0 else (lambda v, b: v[b])
        if self.kernels == "numba":
            v = self._compiled_numbers(names, sp, k)
        else:
            v = self._ours_numbers(names, sp, k, shape)
        f_mod_meas, stat, u, imbalance_db, outside = (v[n] for n in ("f_mod_meas", "stat", "u", "imbalance_db",
                                                                     "outside"))
        first = [(sp.mirror_ratio_db > MIRROR_REJECT_DB, "spectrum looks conjugated",
                  lambda b: f"the anchor's sideband pair is {sp.mirror_ratio_db[b]:.1f} dB stronger mirrored "
                            f"through DC; check iq_sign (now {c.iq_sign:+d}, hw_docs/frames.md §6)"),
                 (~(stat >= u), "anchor not detected",
                  lambda b: f"detection statistic {stat[b]:.1f} below threshold {u[b]:.1f} "
                            f"(false-alarm probability {c.false_alarm_probability:.0e} per frame)"),
                 (imbalance_db > c.max_sideband_imbalance_db, "anchor not detected",
                  lambda b: f"the sideband pair's powers differ by {imbalance_db[b]:.1f} dB (limit "
                            f"{c.max_sideband_imbalance_db:g} dB): unrelated tones at this channel's spacing"),
                 (outside, "anchor not detected",
                  lambda b: f"the sideband pair found is centred at {sp.kappa[b].mean():.2f} bins, outside the "
                            f"scanned beat window {st.kappa_beat_lo:.2f}–{st.kappa_beat_hi:.2f} bins: other tones "
                            f"beyond its edge")]
        f_nom = k["f_mod_hz"]
        checks = [(np.abs(f_mod_meas - f_nom) > c.f_mod_tolerance_hz, "modulation frequency off nominal",
                   lambda b: f"measured {f_mod_meas[b]:.0f} Hz is {abs(f_mod_meas[b] - at(f_nom, b)):.0f} Hz from "
                             f"nominal {at(f_nom, b):.0f} Hz (tolerance {c.f_mod_tolerance_hz:.0f} Hz)")]
        return self._records(names, t, v["rng"], v["s"], v["snr"], v["snr_post"], f_mod_meas, v["rng_rx"],
                             v["velocity"], v["var_range"], v["var_sin"], extra_checks=checks, first_checks=first,
                             detection_statistic=stat / u, rx_diff_noise_m=np.sqrt(4.0 * v["var_range"]))

    def _observe_baseline(self, name: str, x: np.ndarray, t: np.ndarray) -> list:
        st, c = self._setup[name], self.config
        lo = st.kappa_beat_lo - st.kappa_mod
        hi = st.kappa_beat_hi - st.kappa_mod
        bp = dsp.baseline_peak(x, lo, hi, pad=c.baseline_zero_pad, gap_bins=c.snr_gap_bins)
        rng_rx = (bp.kappa_rx + st.kappa_mod) * st.range_per_bin_m - st.range_bias_m  # Eq. 1, lower sideband
        s = st.sin_per_rad * wrap_angle(bp.delta_phi_rad - st.rx_phase_offset_rad)  # Eq. 2
        N = x.shape[-1]
        quant = (1.0 / c.baseline_zero_pad) ** 2 / 12.0
        var_range = st.range_per_bin_m ** 2 * (dsp.frequency_crb_bins2(bp.eta, N) + quant)
        var_sin = st.sin_per_rad ** 2 / bp.eta
        nan = np.full(t.shape, np.nan)
        return self._records([name] * len(t), t, rng_rx[:, 0], s, bp.snr_paper_db, 10.0 * np.log10(bp.eta), nan,
                             rng_rx, nan, var_range, var_sin, extra_checks=[])

    def _records(self, names, t, rng, s, snr, snr_post, f_mod_meas, rng_rx, velocity, var_range, var_sin,
                 extra_checks, first_checks=(), detection_statistic=None, rx_diff_noise_m=None) -> list:
        """RadarObservation or NoFix per frame (frame b from radar ``names[b]``); checks are ``(bad (B,), short
        reason, details(b) -> str)``, the first failing one names the NoFix (order: first_checks, Eq. 7 gate, RX
        ranges, |s| ≤ 1, extra_checks)."""
        c = self.config
        thr = c.snr_threshold_db
        # a sideband may sit up to a bin or so outside its search zone; beyond that (or a range ≤ 0, which the
        # geometry cannot use) the pick is not the anchor
        per_bin = np.array([self._setup[n].range_per_bin_m for n in names])
        lo_m = np.maximum(c.min_range_m - 2.0 * per_bin, 0.0)
        hi_m = c.max_range_m + 2.0 * per_bin
        checks = list(first_checks)
        if thr is not None:
            checks.append((~(snr >= thr), "anchor sideband SNR below threshold",
                           lambda b: f"Eq. 7 SNR {snr[b]:.1f} dB below threshold {thr:.1f} dB"))
        # ours: the RX ranges' difference has noise 4·var(range) (each RX alone has half the blocks); the limit
        # is the configured one or RX_DIFF_SIGMA of that noise, whichever is larger (weak anchors stay usable)
        limit = np.full(t.shape, c.max_rx_range_diff_m)
        if rx_diff_noise_m is not None:  # ours
            limit = np.maximum(limit, RX_DIFF_SIGMA * rx_diff_noise_m)
        checks += [(np.abs(rng_rx[:, 0] - rng_rx[:, 1]) > limit, "RX ranges disagree",
                    lambda b: f"RX1 {rng_rx[b, 0]:.3f} m, RX2 {rng_rx[b, 1]:.3f} m "
                              f"(limit {limit[b]:.3f} m)"),
                   (np.abs(s) > 1.0, "no physical angle",
                    lambda b: f"phase difference gives |sin φ| = {abs(s[b]):.3f} > 1"),
                   (~((rng > lo_m) & (rng < hi_m)), "range outside the search window",
                    lambda b: f"{rng[b]:.3f} m, window {c.min_range_m:g}–{c.max_range_m:g} m")]
        checks += list(extra_checks)
        det = np.full(t.shape, np.nan) if detection_statistic is None else detection_statistic
        B = t.shape[0]
        out = []
        if B < 8:  # a pair or a few frames: per frame (the batch form's fixed cost is more than it saves)
            for b in range(B):
                failed = next(((why, detail) for bad, why, detail in checks if bad[b]), None)
                if failed is not None:
                    out.append(NoFix.of(float(t[b]), names[b], failed[0], failed[1](b)))
                    continue
                out.append(RadarObservation(
                    radar=names[b], t_s=float(t[b]), range_m=float(rng[b]), sin_angle=float(s[b]),
                    angle_rad=float(np.arcsin(s[b])), snr_db=float(snr[b]), snr_post_fft_db=float(snr_post[b]),
                    f_mod_measured_hz=float(f_mod_meas[b]), range_rx_m=np.array(rng_rx[b], dtype=float),
                    radial_velocity_m_s=float(velocity[b]), var_range_m2=float(var_range[b]),
                    var_sin=float(var_sin[b]), detection_ratio=float(det[b])))
            return out
        # a batch: the first failing check of every frame at once (in the checks' order), then one record per
        # frame from Python floats (tolist: the same values as float() of each element; np.arcsin elementwise the
        # same as of each element, its argument zeroed only where "no physical angle" fails)
        bad = np.zeros((len(checks), B), dtype=bool)
        for i, chk in enumerate(checks):
            bad[i] = chk[0]
        first = np.where(bad.any(axis=0), bad.argmax(axis=0), -1).tolist()
        angle = np.arcsin(np.where(np.abs(s) > 1.0, 0.0, s))
        cols = [np.asarray(v, dtype=float).tolist() for v in (t, rng, s, angle, snr, snr_post, f_mod_meas, velocity,
                                                               var_range, var_sin, det)]
        rx = np.array(rng_rx, dtype=float)
        for b, (tb, rb, sb, ab, snb, spb, fb, vb, vrb, vsb, db) in enumerate(zip(*cols)):
            k = first[b]
            if k >= 0:
                out.append(NoFix.of(tb, names[b], checks[k][1], checks[k][2](b)))
                continue
            out.append(RadarObservation(
                radar=names[b], t_s=tb, range_m=rb, sin_angle=sb, angle_rad=ab, snr_db=snb, snr_post_fft_db=spb,
                f_mod_measured_hz=fb, range_rx_m=rx[b].copy(), radial_velocity_m_s=vb, var_range_m2=vrb,
                var_sin=vsb, detection_ratio=db))
        return out
