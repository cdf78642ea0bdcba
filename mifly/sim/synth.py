"""IF synthesis from first principles: per-sample geometric delays → complex de-chirped signal → 12-bit ADC codes.

Convention (hw_docs/frames.md §6): the chirp is ``exp(j2π(f0 t + k t²/2))`` with ``f0`` = ``f_lower_hz`` at the
first sample, and the complex IF for ``iq_sign = +1`` is ``TX·conj(RX)``, which for an echo delayed by τ is

    exp(j2π(f0 τ + k t τ − k τ²/2))        (t = fast time since the chirp started)

τ is evaluated at every sample from the actual positions of the TX antenna, the scatterer and each RX antenna at
that sample's absolute time, so Doppler, range migration and attitude change during the frame come out of the
geometry (stop-and-hop per sample: the ns-scale motion during one echo's flight is neglected).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from mifly.core.frames import RADAR_NAMES
from mifly.sim.anchor import CHANNELS, AnchorModulation, fractional_cycles, modulation_waveform, modulation_waveforms
from mifly.sim.ifchain import residual_phase_noise_std_rad
from mifly.sim.interference import burst_samples, crossing_bursts
from mifly.sim.link import (ANCHOR_POLARIZATION, pattern_power_gain, polarization_couplings,
                            sideband_amplitude_codes)
from mifly.sim.trajectory import Trajectory
from mifly.sim.scenario import Scenario
from mifly.core.validate import as_finite_array, check_range
from radar_hal.config import SPEED_OF_LIGHT_M_S as C_M_S, ChirpConfig

__all__ = ["Scatterer", "fmcw_if", "two_way_delay_s", "synthesize_if", "adc_quantize", "sample_times_s",
           "FrameSynthesizer"]


@dataclass(frozen=True, eq=False)
class Scatterer:
    """One point echo source for :func:`synthesize_if`.

    Attributes:
        position_m: (3,) position in the anchor frame, m.
        gain: complex amplitude in ADC codes, broadcastable to (rx, chirps, samples); for the anchor it carries the
            link budget times the switching waveform m(t).
        extra_delay_s: delay added to the geometric two-way delay (anchor internal delay), s.
        rx_position_m: (3,) where the return leg starts when it differs from ``position_m`` (a mirror image for
            multipath: the delay is ``|TX − position| + |rx_position − RX|``); None: ``position_m``.
    """

    position_m: np.ndarray
    gain: np.ndarray | complex
    extra_delay_s: float = 0.0
    rx_position_m: np.ndarray | None = None


def sample_times_s(config: ChirpConfig, t_start_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(t_fast (N,), t_abs (C, N))``: fast time since each chirp started and absolute time of every sample, s."""
    t_fast = np.arange(config.samples_per_chirp) / config.fs_hz
    t_chirp = t_start_s + np.arange(config.chirps_per_frame) * config.chirp_period_s
    return t_fast, t_chirp[:, None] + t_fast


def fmcw_if(config: ChirpConfig, t_fast_s: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
    """Unit de-chirped tone ``exp(j2π(f0 τ + k t τ − kτ²/2))`` for delays ``tau_s`` (..., N) at fast times (N,)."""
    k = config.slope_hz_per_s
    cycles = tau_s * (config.f_lower_hz + k * t_fast_s - 0.5 * k * tau_s)
    return np.exp(2j * np.pi * fractional_cycles(cycles))


def _norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of a real (..., 3) array, bit for bit: ``sqrt((x² + y²) + z²)``, the order of
    its reduction, without its dispatch and the slow reduction along a length-3 axis."""
    a, b, c = x[..., 0], x[..., 1], x[..., 2]
    s = a * a
    s += b * b
    s += c * c
    return np.sqrt(s, out=s)


def two_way_delay_s(tx_pos_m: np.ndarray, point_m: np.ndarray, rx_pos_m: np.ndarray,
                    rx_point_m: np.ndarray | None = None) -> np.ndarray:
    """``(|tx − p| + |q − rx|) / c`` with ``q = rx_point_m`` (default p); tx (C, N, 3), p and q (3,),
    rx (R, C, N, 3) → (R, C, N), s."""
    d_tx = np.linalg.norm(tx_pos_m - point_m, axis=-1)
    d_rx = np.linalg.norm(rx_pos_m - (point_m if rx_point_m is None else rx_point_m), axis=-1)
    return (d_tx[None] + d_rx) / C_M_S


def synthesize_if(config: ChirpConfig, t_fast_s: np.ndarray, tx_pos_m: np.ndarray, rx_pos_m: np.ndarray,
                  scatterers, *, rx_phase_offset_rad: float = 0.0, iq_sign: int = 1,
                  phase_noise_linewidth_hz: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Noise-free complex IF cube of one frame, ADC codes, shape (R, C, N) — the ``RadarFrame.iq()`` layout.

    Args:
        config: chirp configuration (f0, slope).
        t_fast_s: (N,) fast time of each sample since its chirp started, s.
        tx_pos_m: (C, N, 3) TX antenna position at every sample (anchor frame), m.
        rx_pos_m: (R, C, N, 3) RX antenna positions (RX1 first), m.
        scatterers: iterable of :class:`Scatterer`.
        rx_phase_offset_rad: δ added to RX1's phase, so ``arg(X1·conj(X2))`` = geometric + δ (frames.md §5.2, §7).
        iq_sign: +1 → TX·conj(RX); −1 → the conjugate (δ is defined in the +1 domain).
        phase_noise_linewidth_hz: VCO linewidth Δν; each echo gets the residual ``φ(t) − φ(t − τ)``, Gaussian
            with variance 2πΔντ per sample (mifly.sim.ifchain). Needs ``rng`` when > 0.
    """
    if iq_sign not in (1, -1):
        raise ValueError(f"iq_sign must be +1 or -1, got {iq_sign!r}")
    if phase_noise_linewidth_hz and rng is None:
        raise ValueError("rng must be given when phase_noise_linewidth_hz > 0")
    return _synthesize(config, t_fast_s, _components(tx_pos_m), _components(rx_pos_m), scatterers,
                       rx_phase_offset_rad, iq_sign, phase_noise_linewidth_hz, rng)


def _synthesize(config, t_fast_s, tx_xyz, rx_xyz, scatterers, rx_phase_offset_rad, iq_sign, phase_noise_linewidth_hz,
                rng) -> np.ndarray:
    """:func:`synthesize_if` with the positions as coordinate arrays tx (3, C, N), rx (3, R, C, N)."""
    out = np.zeros(rx_xyz.shape[1:], dtype=complex)
    _add_echoes(out, config, t_fast_s, tx_xyz, rx_xyz, scatterers, phase_noise_linewidth_hz, rng)
    if out.shape[0] >= 2 and rx_phase_offset_rad:
        out[0] *= np.exp(1j * rx_phase_offset_rad)
    return out if iq_sign == 1 else np.conj(out)


#: numpy evaluates ``a * temporary`` in place as ``temporary *= a`` when the temporary has at least this many bytes
#: ("temporary elision"), and a complex product with its operands swapped can differ in the last bit: the tones of a
#: batch stay below it where an expression could elide (a scatterer alone at or above it is computed by the very
#: expressions of fmcw_if and synthesize_if before, elided like them).
ELIDE_BYTES = 256 * 1024
#: Scatterers per batch of synthesize_if's array operations.
MAX_BATCH = 16

_scratch = threading.local()


def _buffer(name: str, shape: tuple, dtype=float) -> np.ndarray:
    """A work array of this thread, kept from call to call: the batches' arrays (~100 KiB) are not allocated and
    freed every frame — glibc returns such blocks to the system and each new one costs page faults, more than the
    arithmetic on it."""
    cache = getattr(_scratch, "arrays", None)
    if cache is None:
        cache = _scratch.arrays = {}
    key = (name, shape, dtype)
    a = cache.get(key)
    if a is None:
        if len(cache) > 64:
            cache.clear()
        a = cache[key] = np.empty(shape, dtype=dtype)
    return a


def _components(points_m) -> np.ndarray:
    """(..., 3) points → (3, ...) contiguous coordinate arrays (x, y, z)."""
    return np.ascontiguousarray(np.moveaxis(np.asarray(points_m, dtype=float), -1, 0))


def _add_echoes(out: np.ndarray, config: ChirpConfig, t_fast_s, tx_xyz: np.ndarray, rx_xyz: np.ndarray, scatterers,
                phase_noise_linewidth_hz: float, rng) -> None:
    """``out (R, C, N) += Σ gain · tone`` of :func:`synthesize_if` (positions as coordinate arrays: tx (3, C, N),
    rx (3, R, C, N)).

    A batch of scatterers per array operation, element by element the same operations as two_way_delay_s and
    fmcw_if for one scatterer at a time (hence the same bits): ``|a − p|`` as ``sqrt((dx² + dy²) + dz²)``, the order
    of np.linalg.norm's reduction, and only commuted real products and sums otherwise; the echoes summed in the
    scatterers' order. The batch's arrays are this thread's work arrays (_buffer); tones that go through an
    expression stay below ELIDE_BYTES, and a scatterer's tone alone at or above it is computed by the very
    expressions of fmcw_if and synthesize_if before (numpy's temporary elision included)."""
    scatterers = list(scatterers)
    if not scatterers:
        return
    k = config.slope_hz_per_s
    beat = config.f_lower_hz + k * np.asarray(t_fast_s, dtype=float)  # f0 + k t of fmcw_if
    half_k = 0.5 * k
    tx_pt = (1,) * (tx_xyz.ndim - 1)
    rx_pt = (1,) * (rx_xyz.ndim - 1)
    n = max(1, out.size)
    per_elide = (ELIDE_BYTES // 16 - 1) // n  # tones per chunk below numpy's elision size
    gained = _buffer("gained", out.shape, complex)
    for lo, hi in _chunks(len(scatterers), MAX_BATCH):
        batch = scatterers[lo:hi]
        b = len(batch)
        p = np.array([np.asarray(s.position_m, dtype=float) for s in batch]).T
        q = np.array([np.asarray(s.position_m if s.rx_position_m is None else s.rx_position_m, dtype=float)
                      for s in batch]).T
        tx_shape = (b,) + tx_xyz.shape[1:]
        shape = (b,) + out.shape
        d_tx = _distances(tx_xyz, p.reshape((3, b) + tx_pt), _buffer("d_tx", tx_shape), _buffer("tx2", tx_shape))
        tau = _distances(rx_xyz, q.reshape((3, b) + rx_pt), _buffer("tau", shape), _buffer("tmp", shape))
        tau += d_tx[:, None]
        tau /= C_M_S
        tau += np.array([s.extra_delay_s for s in batch], dtype=float).reshape((b,) + (1,) * out.ndim)
        cycles = np.multiply(tau, half_k, out=_buffer("cycles", shape))
        np.subtract(beat, cycles, out=cycles)
        cycles *= tau  # tau · (f0 + k t − k τ / 2)
        frac = fractional_cycles(cycles, out=_buffer("tmp", shape))
        if per_elide < 1:  # one scatterer's tone at numpy's elision size: fmcw_if's and synthesize_if's expressions
            for i, s in enumerate(batch):
                tone = np.exp(2j * np.pi * frac[i])
                if phase_noise_linewidth_hz:
                    tone = tone * np.exp(1j * residual_phase_noise_std_rad(phase_noise_linewidth_hz, tau[i])
                                         * rng.standard_normal(tau[i].shape))
                out += s.gain * tone
            continue
        for clo, chi in _chunks(b, per_elide if phase_noise_linewidth_hz else b):
            tone = np.multiply(2j * np.pi, frac[clo:chi], out=_buffer("tone", (chi - clo,) + out.shape, complex))
            np.exp(tone, out=tone)
            if phase_noise_linewidth_hz:
                # One draw of b × tau.shape is the stream of b draws of tau.shape, one per scatterer in order.
                t = tau[clo:chi]
                tone = tone * np.exp(1j * residual_phase_noise_std_rad(phase_noise_linewidth_hz, t)
                                     * rng.standard_normal(t.shape))
            for i, s in enumerate(batch[clo:chi]):
                out += np.multiply(s.gain, tone[i], out=gained)  # gain · tone, as before


def _chunks(n: int, size: int):
    """``(lo, hi)`` ranges of ``size`` (at least 1) covering ``0 … n``."""
    size = max(1, size)
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def _distances(a_xyz: np.ndarray, p_xyz: np.ndarray, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(a − p, axis=-1)`` from coordinate arrays, into ``out``: ``sqrt((dx² + dy²) + dz²)``, the
    same bits."""
    np.subtract(a_xyz[0][None], p_xyz[0], out=out)
    out *= out
    for j in (1, 2):
        np.subtract(a_xyz[j][None], p_xyz[j], out=tmp)
        tmp *= tmp
        out += tmp
    return np.sqrt(out, out=out)


def adc_quantize(iq: np.ndarray, dc_offset_codes=0.0, *, gain_imbalance: float = 0.0,
                 phase_imbalance_rad: float = 0.0, bits: int = 12) -> np.ndarray:
    """Complex IF (R, C, N) in codes → wire-order ADC codes uint16 (C, R, 2, N).

    ``I = round(mid + dc_I + Re x)``, ``Q = round(mid + dc_Q + (1+g)(Im x · cos ψ + Re x · sin ψ))``, clipped to
    ``0 … 2^bits − 1``; ``mid = 2^(bits−1)``; ``dc_offset_codes`` broadcastable to (R, 2) as [I, Q] per RX.
    """
    x = np.asarray(iq)
    dc = np.broadcast_to(np.asarray(dc_offset_codes, dtype=float), (x.shape[0], 2))
    i = x.real
    q = (1.0 + gain_imbalance) * (x.imag * np.cos(phase_imbalance_rad) + x.real * np.sin(phase_imbalance_rad))
    mid = float(2 ** (bits - 1))
    # (i + dc_I) + mid and (q + dc_Q) + mid, rounded and clipped, written straight in wire order (C, R, 2, N).
    R, C, N = x.shape
    iq_codes = np.empty((C, R, 2, N))
    by_rx = iq_codes.transpose(1, 0, 2, 3)  # (R, C, 2, N) view
    np.add(i, dc[:, 0, None, None], out=by_rx[:, :, 0])
    np.add(q, dc[:, 1, None, None], out=by_rx[:, :, 1])
    iq_codes += mid
    np.rint(iq_codes, out=iq_codes)
    np.clip(iq_codes, 0, 2 ** bits - 1, out=iq_codes)
    return iq_codes.astype(np.uint16)


class FrameSynthesizer:
    """Raw frames of one radar flying ``trajectory`` in ``scenario`` — the frame source of a device emulator.

    ``synth(config, frame_number, t_s)`` returns uint16 codes (chirps, rx, 2, samples) for whatever ChirpConfig the
    device currently has; ``t_s`` is the acquisition start on the simulation (host) clock. Deterministic for
    (scenario.seed, radar, frame_number). ``set_anchor`` changes the anchor modulation at run time (the square waves
    keep their clock phase).
    """

    def __init__(self, scenario: Scenario, trajectory: Trajectory, radar: str = "H"):
        if not isinstance(scenario, Scenario):
            raise ValueError("scenario must be a mifly.sim.Scenario")
        if not isinstance(trajectory, Trajectory) and not all(
                callable(getattr(trajectory, m, None)) for m in ("pose", "position")):
            raise ValueError("trajectory must be a mifly.sim.Trajectory (or have its pose and position methods, "
                             "as mifly.sim.sampled_trajectory.SampledTrajectory does)")
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        self.scenario = scenario
        self.trajectory = trajectory
        self.radar = radar
        self._radar_index = RADAR_NAMES.index(radar)
        self._cal = scenario.true_calibration.radars[radar]
        seed = int(scenario.seed)
        # Fixed properties of this world: the anchor's square-wave phases and the leakage phases per RX.
        self._anchor_phase_cycles = np.random.default_rng([seed, 0xA1]).uniform(0.0, 1.0, len(CHANNELS))
        self._leak_phase_rad = np.random.default_rng([seed, 0x1EA, self._radar_index]).uniform(0, 2 * np.pi, 2)
        self._reference_n = scenario.radar.samples_per_chirp
        self.anchor = scenario.anchor
        self._other_starts = None
        self._per_config = {}  # (config, scenario) → _ConfigConstants
        self._clutter_cache = None  # (scenario.clutter, positions (K, 3), amplitudes (K, 1))

    def set_anchor(self, anchor: AnchorModulation) -> None:
        """Use a new anchor modulation from now on (e.g. the frequencies the anchor emulator reports)."""
        if not isinstance(anchor, AnchorModulation):
            raise ValueError("anchor must be an AnchorModulation")
        self.anchor = anchor

    def anchor_t0_s(self, channel: str) -> float:
        """Absolute time at which ``channel``'s square wave switches on, s."""
        return float(self._anchor_phase_cycles[CHANNELS.index(channel)] / self.anchor.actual_hz(channel))

    def __call__(self, config: ChirpConfig, frame_number: int, t_s: float) -> np.ndarray:
        if not isinstance(frame_number, (int, np.integer)) or frame_number < 0:
            raise ValueError(f"frame_number must be a non-negative integer, got {frame_number!r}")
        return self.codes(config, float(check_range(t_s, "t_s")), int(frame_number))

    def codes(self, config: ChirpConfig, t_s: float, noise_key: int) -> np.ndarray:
        """As ``__call__`` but with an explicit noise key (simulate_flight passes the unwrapped frame index)."""
        x, dc, imb = self._analog(config, t_s, noise_key)
        return adc_quantize(x, dc, bits=self.scenario.adc_bits, **imb)

    def complex_if(self, config: ChirpConfig, frame_number: int, t_s: float) -> np.ndarray:
        """The analog complex IF (R, C, N) in codes, before I/Q imbalance, DC offset and quantization."""
        return self._analog(config, float(check_range(t_s, "t_s")), int(frame_number))[0]

    def set_other_radar(self, frame_start_s) -> None:
        """The other radar's acquisition starts (host clock, s), for ``scenario.interference``: its chirps reach
        this radar via the anchor and the direct coupling (mifly.sim.interference). None or empty: no other radar."""
        self._other_starts = None if frame_start_s is None else as_finite_array(frame_start_s, "frame_start_s",
                                                                                 shape=(None,))

    # --- internals ------------------------------------------------------------------------------------------
    def _analog(self, config: ChirpConfig, t_s: float, noise_key: int):
        if not isinstance(config, ChirpConfig):
            raise ValueError("config must be a ChirpConfig")
        sc, cal = self.scenario, self._cal
        cc = self._constants(config)
        t_fast = cc.t_fast
        t_abs = (t_s + cc.chirp_offsets)[:, None] + t_fast  # as sample_times_s
        if isinstance(self.trajectory, Trajectory):
            pos, R_df_a = self.trajectory._pose_of_finite(t_abs)  # (C, N, 3), (C, N, 3, 3)
        else:
            pos, R_df_a = self.trajectory.pose(t_abs)
        self._frame_pose = (pos, R_df_a)
        # Both products as one matrix product over all samples' rows: each row is the same dot products as in the
        # stacked (C, N) products (checked bit for bit by tests/test_sim_speed_identity.py).
        R_a_r = (R_df_a.reshape(-1, 3) @ cal.R_body_from_radar).reshape(R_df_a.shape)
        origin = pos + (R_df_a.reshape(-1, 3) @ cal.lever_arm_m).reshape(pos.shape)
        x_r = R_a_r[..., :, 0]
        origin_xyz = _components(origin)
        rx_xyz = origin_xyz[:, None] + cc.rx_x[:, None, None] * _components(x_r)[:, None]  # (3, R, C, N)

        scatterers = self._anchor_scatterers(config, t_abs, origin, R_a_r)
        if not sc.noise_free:
            scatterers += self._clutter_scatterers(config, origin, R_a_r)
        chain = sc.if_chain
        pn_rng = None
        if chain.phase_noise_linewidth_hz and not sc.noise_free:
            pn_rng = np.random.default_rng([int(sc.seed), self._radar_index, noise_key, 0x9A5E])
        x = _synthesize(config, t_fast, origin_xyz, rx_xyz, scatterers, cal.rx_phase_offset_rad, sc.iq_sign,
                        chain.phase_noise_linewidth_hz if pn_rng else 0.0, pn_rng)
        if not sc.noise_free:
            x += cc.leak(self, config)
            if sc.interference is not None and self._other_starts is not None and self._other_starts.size:
                rx_pos = np.moveaxis(rx_xyz, 0, -1)  # (R, C, N, 3)
                y = self._interference(config, t_abs, origin, R_a_r, rx_pos, noise_key)
                x += y if sc.iq_sign == 1 else np.conj(y)
            rng = np.random.default_rng([int(sc.seed), self._radar_index, noise_key])
            w = rng.standard_normal((2,) + x.shape)
            # = x += σ/√2 · (w[0] + j w[1]): the real scalar times each part, as the complex product computes it
            s = sc.noise_rms_codes / np.sqrt(2.0)
            w *= s
            x.real += w[0]
            x.imag += w[1]
            dc = sc.dc_offset_codes[self.radar][: config.num_rx]
            imb = dict(gain_imbalance=sc.iq_gain_imbalance, phase_imbalance_rad=sc.iq_phase_imbalance_rad)
        else:
            dc, imb = 0.0, {}
        return x, dc, imb

    def _constants(self, config: ChirpConfig) -> "_ConfigConstants":
        key = (config, self.scenario)
        cc = self._per_config.get(key)
        if cc is None:
            if len(self._per_config) > 32:
                self._per_config.clear()
            cc = self._per_config[key] = _ConfigConstants(config)
        return cc

    def _leak(self, config: ChirpConfig) -> np.ndarray:
        """The TX→RX leakage tone (R, C, N) in the iq_sign domain: the same every frame of a configuration."""
        sc, chain = self.scenario, self.scenario.if_chain
        t_fast = self._constants(config).t_fast
        a_leak = sideband_amplitude_codes(sc.leakage_db, sc.noise_rms_codes, self._reference_n)
        tau_leak = np.full(config.samples_per_chirp, 2.0 * sc.leakage_range_m / C_M_S)
        if chain.filters:
            a_leak = a_leak * chain.response(config.slope_hz_per_s * tau_leak[0])
        leak = a_leak * np.exp(1j * self._leak_phase_rad[: config.num_rx])[:, None, None] \
            * fmcw_if(config, t_fast, tau_leak)
        return leak if sc.iq_sign == 1 else np.conj(leak)

    def _unmodulated_amplitude(self) -> float:
        """Echo amplitude of the anchor before switching, codes at 1 m on both boresights (the sideband
        reference a divided by |c_1| = 1/π of a 50 % square wave)."""
        sc = self.scenario
        return np.pi * sideband_amplitude_codes(sc.snr_db_at_1m, sc.noise_rms_codes, self._reference_n)

    def _harmonic_gains(self, config: ChirpConfig, tau_s: np.ndarray, channel: str):
        """IF filter response at each harmonic's analog frequency ``k τ + n f`` per chirp: (C, 1, 2M+1), or None."""
        chain = self.scenario.if_chain
        if not chain.filters:
            return None
        M = self.anchor.max_harmonic
        f = config.slope_hz_per_s * tau_s[:, None] + np.arange(-M, M + 1) * self.anchor.actual_hz(channel)
        return chain.response(f)[:, None, :]

    def _anchor_scatterers(self, config: ChirpConfig, t_abs: np.ndarray, origin: np.ndarray,
                           R_a_r: np.ndarray) -> list[Scatterer]:
        """The anchor at the origin of frame a (link budget per chirp × both channels' m(t) per sample), plus its
        multipath images (mifly.sim.multipath)."""
        sc, cal, anchor = self.scenario, self._cal, self.anchor
        mid = config.samples_per_chirp // 2
        o = origin[:, mid]  # (C, 3) radar position at each chirp's middle sample
        r = _norm(o)
        u = -o / r[:, None]  # line of sight radar → anchor
        y_r = R_a_r[:, mid, :, 1]
        g_radar = pattern_power_gain(np.add.reduce(u * y_r, axis=-1), sc.radar_beamwidth_deg)
        g_anchor = pattern_power_gain(u[:, 1], sc.anchor_beamwidth_deg)  # cos to the anchor boresight −y_a
        a_ref = self._unmodulated_amplitude()
        occ = 10.0 ** (-2.0 * sc.occlusion_db / 20.0)
        # The switch acts on the echo at the anchor, i.e. half-way through the geometric + internal delay.
        t_at_anchor = t_abs - (_norm(origin) + cal.range_bias_m) / C_M_S
        channels = [ch for ch in CHANNELS if anchor.enabled(ch)]
        pol = dict(zip(channels, polarization_couplings(
            u, R_a_r[:, mid, :, 0], [ANCHOR_POLARIZATION[ch] for ch in channels], sc.cross_pol_isolation_db)))
        bias_delay = 2.0 * cal.range_bias_m / C_M_S
        anchor_pos = np.zeros(3)
        # Paths: (TX leg to, RX leg from, amplitude factor per chirp (C,), two-way delay per chirp (C,)).
        paths = [(anchor_pos, None, a_ref * g_radar * g_anchor / (r * r) * occ, 2.0 * r / C_M_S + bias_delay)]
        for plane in sc.multipath:
            img = plane.mirror(anchor_pos)
            v = img - o
            r_img = _norm(v)
            u_img = v / r_img[:, None]
            # The anchor sees a reflected leg arriving from the radar's image: direction image-radar → anchor.
            o_img = plane.mirror(o)
            w = anchor_pos - o_img
            u_anchor_img = w / _norm(w)[:, None]
            gr_img = pattern_power_gain(np.add.reduce(u_img * y_r, axis=-1), sc.radar_beamwidth_deg)
            ga_img = pattern_power_gain(u_anchor_img[:, 1], sc.anchor_beamwidth_deg)
            one = np.sqrt(g_radar * g_anchor) / r  # amplitude of a direct one-way leg
            one_img = np.sqrt(gr_img * ga_img) / r_img  # … of a reflected one
            gamma = plane.amplitude
            paths += [(anchor_pos, img, a_ref * occ * gamma * one * one_img, (r + r_img) / C_M_S + bias_delay),
                      (img, anchor_pos, a_ref * occ * gamma * one_img * one, (r_img + r) / C_M_S + bias_delay),
                      (img, None, a_ref * occ * gamma ** 2 * one_img * one_img, 2.0 * r_img / C_M_S + bias_delay)]
        out = []
        shared = None
        if not sc.if_chain.filters and channels:
            # Without IF filters every path's switching is the same m(t) per channel: computed once per frame.
            shared = dict(zip(channels, modulation_waveforms(
                t_at_anchor, [anchor.actual_hz(ch) for ch in channels], [anchor.duty(ch) for ch in channels],
                [self.anchor_t0_s(ch) for ch in channels], anchor.max_harmonic)))
        for tx_point, rx_point, amp, tau in paths:
            gain = np.zeros(t_abs.shape, dtype=complex)
            for ch, p in pol.items():
                if shared is not None:
                    m = shared[ch]
                else:
                    m = modulation_waveform(t_at_anchor, anchor.actual_hz(ch), anchor.duty(ch),
                                            self.anchor_t0_s(ch), anchor.max_harmonic,
                                            self._harmonic_gains(config, tau, ch))
                gain += (amp * p)[:, None] * m
            # Range bias = anchor internal delay: measured range = true + bias (frames.md §7).
            out.append(Scatterer(tx_point, gain, extra_delay_s=bias_delay, rx_position_m=rx_point))
        return out

    def _clutter_scatterers(self, config: ChirpConfig, origin: np.ndarray, R_a_r: np.ndarray) -> list[Scatterer]:
        sc = self.scenario
        if not sc.clutter:
            return []
        mid = origin.shape[1] // 2
        o = origin[:, mid]
        y_r = R_a_r[:, mid, :, 1]
        cache = self._clutter_cache
        if cache is None or cache[0] is not sc.clutter:
            q_all = np.array([np.asarray(refl.position_m) for refl in sc.clutter])  # (K, 3)
            a_1m = np.array([sideband_amplitude_codes(refl.snr_db_at_1m, sc.noise_rms_codes, self._reference_n)
                             for refl in sc.clutter])[:, None]
            cache = self._clutter_cache = (sc.clutter, q_all, a_1m)
        _, q_all, a_1m = cache
        # All reflectors at once, element by element the same operations as one at a time.
        v = q_all[:, None, :] - o  # (K, C, 3)
        r = _norm(v)
        g = pattern_power_gain(np.add.reduce(v * y_r, axis=-1) / r, sc.radar_beamwidth_deg)
        a = a_1m * g / (r * r)
        if sc.if_chain.filters:
            a = a * sc.if_chain.response(config.slope_hz_per_s * 2.0 * r / C_M_S)
        return [Scatterer(np.asarray(refl.position_m), a[i][:, None]) for i, refl in enumerate(sc.clutter)]

    def _interference(self, config: ChirpConfig, t_abs: np.ndarray, origin: np.ndarray, R_a_r: np.ndarray,
                      rx_pos: np.ndarray, noise_key: int) -> np.ndarray:
        """The other radar's chirps in this radar's IF (mifly.sim.interference), (R, C, N) codes, +1 domain."""
        sc, model, chain = self.scenario, self.scenario.interference, self.scenario.if_chain
        other = RADAR_NAMES[1 - self._radar_index]
        ocfg = sc.config_for(other)
        ocal = sc.true_calibration.radars[other]
        mid = config.samples_per_chirp // 2
        if isinstance(self.trajectory, Trajectory):  # the frame's own pose at the middle samples (same values)
            pos, R_df_a = (a[:, mid] for a in self._frame_pose)
        else:
            _, R_df_a = self.trajectory.pose(t_abs[:, mid])  # (C, 3, 3)
            pos = self.trajectory.position(t_abs[:, mid])
        o_self, o_other = origin[:, mid], pos + R_df_a @ ocal.lever_arm_m
        R_other = R_df_a @ ocal.R_body_from_radar
        rng = np.random.default_rng([int(sc.seed), self._radar_index, noise_key, 0x1F7])
        y = np.zeros(rx_pos.shape[:-1], dtype=complex)
        sources = []  # (amplitude per chirp (C,), modulated?, delay s, per-RX phase (R, C))
        if model.via_anchor:
            r1 = np.linalg.norm(o_other, axis=-1)
            r2 = np.linalg.norm(o_self, axis=-1)
            u1, u2 = -o_other / r1[:, None], -o_self / r2[:, None]
            g1 = pattern_power_gain(np.sum(u1 * R_other[:, :, 1], axis=-1), sc.radar_beamwidth_deg)
            g2 = pattern_power_gain(np.sum(u2 * R_a_r[:, mid, :, 1], axis=-1), sc.radar_beamwidth_deg)
            ga = pattern_power_gain(np.sqrt(np.clip(u1[:, 1] * u2[:, 1], 0.0, None)), sc.anchor_beamwidth_deg)
            occ = 10.0 ** (-2.0 * sc.occlusion_db / 20.0)
            amp = self._unmodulated_amplitude() * occ * np.sqrt(g1 * g2) * ga / (r1 * r2)
            # Carrier phase per RX from the return leg (anchor → each RX), as for the anchor's own echo.
            phase = 2 * np.pi * config.f_lower_hz * np.linalg.norm(rx_pos[:, :, mid], axis=-1) / C_M_S
            tau = float(np.mean(r1 + r2) / C_M_S + 2.0 * self._cal.range_bias_m / C_M_S)
            sources.append((amp, True, tau, phase, (u1, u2, R_other[:, :, 0], R_a_r[:, mid, :, 0])))
        if model.direct_coupling_db is not None:
            amp = np.full(t_abs.shape[0], sideband_amplitude_codes(model.direct_coupling_db, sc.noise_rms_codes,
                                                                    self._reference_n))
            phase = np.broadcast_to(self._leak_phase_rad[: config.num_rx, None], rx_pos.shape[:2])
            tau = float(np.mean(np.linalg.norm(o_self - o_other, axis=-1)) / C_M_S)
            sources.append((amp, False, tau, phase, None))
        band = 3.0 * chain.lowpass_hz
        for amp, modulated, tau, phase, geo in sources:
            crossings, tones = crossing_bursts(config, t_abs[:, 0], ocfg, self._other_starts, tau, model, band)
            events = [(c, t, a, None) for c, t, a in crossings] + [(c, t0, t1, f) for c, t0, t1, f in tones]
            for c, ta, tb, f in events:
                if f is None:  # a crossing at ta with rate tb
                    unit = burst_samples(chain, t_abs[c], ta, tb)
                    t_ev = ta
                else:  # parallel sweeps: a steady filtered tone over [ta, tb)
                    inside = (t_abs[c] >= ta) & (t_abs[c] < tb)
                    unit = np.where(inside, chain.response(f) * np.exp(2j * np.pi * f * (t_abs[c] - ta)), 0.0)
                    t_ev = 0.5 * (ta + tb)
                a = amp[c] * np.exp(1j * rng.uniform(0.0, 2 * np.pi))
                if modulated:
                    u1, u2, e_other, e_self = geo
                    m_sum = 0.0
                    t_anchor = np.array([t_ev - np.linalg.norm(o_self[c]) / C_M_S])
                    for ch in CHANNELS:
                        if not self.anchor.enabled(ch):
                            continue
                        p = _cross_polarization(u1[c], e_other[c], u2[c], e_self[c], ANCHOR_POLARIZATION[ch],
                                                sc.cross_pol_isolation_db)
                        m_sum = m_sum + p * modulation_waveform(t_anchor, self.anchor.actual_hz(ch),
                                                                self.anchor.duty(ch), self.anchor_t0_s(ch),
                                                                self.anchor.max_harmonic)[0]
                    a = a * m_sum
                y[:, c, :] += a * np.exp(-1j * (phase[:, c] - phase[0, c]))[:, None] * unit[None, :]
        return y


class _ConfigConstants:
    """What a synthesizer computes once per chirp configuration (and scenario): the fast-time grid, the chirps'
    start offsets, the RX positions along the radar's x axis, and the leakage tone."""

    def __init__(self, config: ChirpConfig):
        self.t_fast = np.arange(config.samples_per_chirp) / config.fs_hz
        self.chirp_offsets = np.arange(config.chirps_per_frame) * config.chirp_period_s
        d = config.rx_spacing_m
        self.rx_x = np.array([-d / 2, d / 2])[: config.num_rx]
        self._leak = None
        for a in (self.t_fast, self.chirp_offsets, self.rx_x):
            a.flags.writeable = False

    def leak(self, synth: FrameSynthesizer, config: ChirpConfig) -> np.ndarray:
        if self._leak is None:
            self._leak = synth._leak(config)
            self._leak.flags.writeable = False
        return self._leak


def _cross_polarization(u_in, e_tx, u_out, e_rx, p_antenna, isolation_db: float) -> float:
    """Amplitude coupling TX (polarized e_tx, line of sight u_in) → anchor antenna p → RX (e_rx, u_out), with the
    same isolation floor as :func:`mifly.sim.link.polarization_coupling`."""
    def perp(v, u):
        w = np.asarray(v, float) - np.dot(v, u) * u
        n = np.linalg.norm(w)
        return w / n if n > 1e-12 else w

    c = float(np.dot(perp(e_tx, u_in), perp(p_antenna, u_in)) * np.dot(perp(e_rx, u_out), perp(p_antenna, u_out)))
    f = 10.0 ** (-isolation_db / 20.0)
    return float(np.sqrt(c * c + f * f) / np.sqrt(1.0 + f * f))
