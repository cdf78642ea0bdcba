"""Everything a simulated flight depends on except the trajectory: radars, anchor, channel, errors, IMU, seed.

Meanings, units and defaults are tabulated in hw_docs/simulator.md.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, euler_to_matrix
from mifly.sim.anchor import AnchorModulation
from mifly.sim.ifchain import IfChain
from mifly.sim.interference import RadarInterference
from mifly.sim.multipath import MultipathPlane
from mifly.core.validate import as_finite_array, check_range
from radar_hal.config import ChirpConfig

__all__ = ["Scenario", "ImuModel", "ClutterReflector", "DEFAULT_CLUTTER", "realistic_calibration",
           "REALISTIC_IF_CHAIN", "realistic_fidelity"]


@dataclass(frozen=True, eq=False)
class ImuModel:
    """Attitude output of the drone's IMU/flight controller.

    Attributes:
        rate_hz: sample rate on the IMU clock, Hz.
        noise_rad: white noise per Euler angle (standard deviation), rad.
        bias_rad: (3,) constant roll, pitch, yaw bias, rad.
        yaw_drift_rad_per_s: linear yaw drift on top of the bias, rad/s (0 by default).
    """

    rate_hz: float = 200.0
    noise_rad: float = float(np.deg2rad(0.2))
    bias_rad: tuple = (float(np.deg2rad(0.3)), float(np.deg2rad(-0.25)), float(np.deg2rad(0.35)))
    yaw_drift_rad_per_s: float = 0.0

    def __post_init__(self):
        check_range(self.rate_hz, "rate_hz", 1.0, 10000.0)
        check_range(self.noise_rad, "noise_rad", 0.0, 0.5)
        b = as_finite_array(self.bias_rad, "bias_rad", shape=(3,))
        if np.any(np.abs(b) > 0.5):
            raise ValueError(f"bias_rad must be within ±0.5 rad per angle, got {b.tolist()}")
        object.__setattr__(self, "bias_rad", tuple(float(x) for x in b))
        check_range(self.yaw_drift_rad_per_s, "yaw_drift_rad_per_s", -0.1, 0.1)


@dataclass(frozen=True, eq=False)
class ClutterReflector:
    """A static point reflector (wall corner, furniture) in the anchor frame.

    Attributes:
        position_m: (3,) position in the anchor frame, m.
        snr_db_at_1m: post-FFT SNR its echo would have at 1 m on the radar's boresight (same definition as
            ``Scenario.snr_db_at_1m``); it falls as 40·log10(r) and with the radar pattern. Not polarization
            selective (rough surfaces depolarize), not modulated, not occluded.
    """

    position_m: tuple
    snr_db_at_1m: float

    def __post_init__(self):
        p = as_finite_array(self.position_m, "position_m", shape=(3,))
        object.__setattr__(self, "position_m", tuple(float(x) for x in p))
        check_range(self.snr_db_at_1m, "snr_db_at_1m", -50.0, 150.0)


#: A room around the anchor: walls, furniture and floor 1.4–2.7 m from it, weaker than the co-pol anchor
#: sideband at similar range (the anchor's own body echo is its modulation's DC term).
DEFAULT_CLUTTER = (
    ClutterReflector((-1.3, 0.4, 0.5), 29.0),
    ClutterReflector((1.6, 0.8, -0.6), 30.0),
    ClutterReflector((0.2, 2.5, 1.0), 31.0),
    ClutterReflector((-0.4, -0.3, -1.4), 27.0),
)


def realistic_calibration(seed: int = 0) -> Calibration:
    """Errors a freshly built drone and anchor have (hw_docs/simulator.md §Errors): RX phase offsets of tenths of a
    radian, 8–20 cm anchor delay, ~1° mounting misalignment, centimetre lever arms, and an IMU time offset.
    """
    rng = np.random.default_rng([int(seed), 0xCA1])
    radars = {}
    for i, name in enumerate(RADAR_NAMES):
        R_nominal, _ = DEFAULT_MOUNTING[name]
        mis = euler_to_matrix(*np.deg2rad(rng.uniform(-1.2, 1.2, 3)))
        lever = np.array([(-1) ** i * 0.03, 0.04, 0.01 * (1 - 2 * i)]) + rng.uniform(-0.005, 0.005, 3)
        radars[name] = RadarCalibration(rx_phase_offset_rad=float(rng.uniform(-0.9, 0.9)),
                                        range_bias_m=float(rng.uniform(0.08, 0.20)),
                                        R_body_from_radar=R_nominal @ mis, lever_arm_m=lever)
    return Calibration(radars=radars, imu_time_offset_s=float(rng.uniform(-0.03, 0.03)))


#: Assumed Position2Go IF chain (the corners are not published; hw_docs/simulator.md §10): a first-order high-pass
#: at 2 kHz (blocks DC and the TX leakage), a fourth-order Butterworth anti-alias low-pass at 90 kHz (below the
#: 106.7 kHz complex Nyquist of the default 64 samples / 300 µs), and a 1 kHz VCO linewidth.
REALISTIC_IF_CHAIN = IfChain(highpass_hz=2e3, highpass_order=1, lowpass_hz=90e3, lowpass_order=4,
                             phase_noise_linewidth_hz=1e3)


def realistic_fidelity(scenario: "Scenario", *, if_chain: bool = True, interference: bool = True,
                       multipath: bool = True, floor_m: float = -1.2) -> "Scenario":
    """``scenario`` with the receiver and channel effects a real board and room add: the assumed IF chain, the
    other radar's chirps (via the anchor, 30 dB direct coupling) and a floor ``floor_m`` below the anchor
    (6 dB per reflection)."""
    changes = {}
    if if_chain or interference:
        changes["if_chain"] = REALISTIC_IF_CHAIN
    if interference:
        changes["interference"] = RadarInterference()
    if multipath:
        changes["multipath"] = (MultipathPlane(point_m=(0.0, 0.0, float(floor_m)), normal=(0.0, 0.0, 1.0),
                                               reflection_loss_db=6.0),)
    return scenario.with_(**changes)


def _per_radar(value, name: str, lo: float, hi: float, **kw) -> dict:
    if not isinstance(value, dict) or set(value) != set(RADAR_NAMES):
        raise ValueError(f"{name} must be a dict with keys {RADAR_NAMES}, got {value!r}")
    return {k: float(check_range(value[k], f"{name}[{k!r}]", lo, hi, **kw)) for k in RADAR_NAMES}


@dataclass(frozen=True, eq=False)
class Scenario:
    """A simulated world (every field defaulted; see hw_docs/simulator.md for the full table).

    Link budget:
        snr_db_at_1m: post-FFT SNR η = N a²/σ² (rectangular window, one chirp, one RX, N = the reference
            config's samples) of the co-polarized first-order sideband of a 50 %-duty anchor channel with the radar
            at 1 m on both boresights, no occlusion. Scales −40·log10(r), with both antennas' two-way patterns,
            the polarization coupling, −2·occlusion_db and sin(πD)/sin(π/2) for other duties.
        noise_rms_codes: σ, complex thermal noise in ADC codes (E|w|² = σ²; σ/√2 per I and per Q).
        occlusion_db: ONE-WAY loss of an occluder between drone and anchor (NLOS); the echo loses twice this.
        cross_pol_isolation_db: amplitude floor of the polarization coupling (co-pol/cross-pol ratio, two-way).
        radar_beamwidth_deg, anchor_beamwidth_deg: one-way half-power beamwidths of the cos^q patterns.
    Radar:
        radar: ChirpConfig of both radars (reference for η); radar_configs: optional per-radar override.
        iq_sign: +1 → I + jQ = TX·conj(RX) (frames.md §6); −1 → its conjugate.
        frame_period_s, frame_phase_s, clock_drift_ppm: per-radar frame timing (host clock), first frame start,
            and frame-clock error; frame_latency_s: acquisition mid-point → host stamp (both radars): the residual
            latency the driver's time base does not remove, which RadarCalibration.latency_s calibrates.
        first_frame_number: per-radar device counter of the first frame (uint16, wraps).
        dc_offset_codes: per radar (2 rx, 2 [I, Q]) ADC offsets; iq_gain_imbalance (Q gain − 1) and
            iq_phase_imbalance_rad (Q phase error); adc_bits: 12.
        leakage_db: post-FFT SNR of the TX→RX leakage tone; leakage_range_m: its equivalent one-way range.
        clutter: static point reflectors.
        if_chain: IF high-pass / anti-alias filters and VCO phase noise (mifly.sim.ifchain; default: none).
        interference: the other radar's chirps via the anchor and the direct coupling
            (mifly.sim.interference; None: none). Needs ``if_chain.lowpass_hz``.
        multipath: specular reflectors (mifly.sim.multipath.MultipathPlane) that add image paths of the anchor.
    Errors applied:
        true_calibration: RX phase offsets, range biases (anchor internal delay), mounting (misalignment) and lever
            arms, imu_time_offset_s — hw_docs/frames.md §7 meanings exactly.
    Other:
        imu: ImuModel. noise_free: no thermal noise, clutter, leakage, DC offset, I/Q imbalance or IMU noise/bias
            (quantization stays). seed: all randomness.
    """

    radar: ChirpConfig = field(default_factory=ChirpConfig)
    radar_configs: dict | None = None
    anchor: AnchorModulation = field(default_factory=AnchorModulation)
    snr_db_at_1m: float = 32.0
    noise_rms_codes: float = 3.0
    occlusion_db: float = 0.0
    cross_pol_isolation_db: float = 22.0
    radar_beamwidth_deg: float = 70.0
    anchor_beamwidth_deg: float = 90.0
    true_calibration: Calibration = field(default_factory=Calibration.identity)
    iq_sign: int = 1
    frame_period_s: dict = field(default_factory=lambda: {"H": 0.020, "V": 0.021})
    frame_phase_s: dict = field(default_factory=lambda: {"H": 0.0013, "V": 0.0071})
    clock_drift_ppm: dict = field(default_factory=lambda: {"H": 25.0, "V": -40.0})
    frame_latency_s: float = 0.004
    first_frame_number: dict = field(default_factory=lambda: {"H": 0, "V": 0})
    imu: ImuModel = field(default_factory=ImuModel)
    clutter: tuple = DEFAULT_CLUTTER
    leakage_db: float = 40.0
    leakage_range_m: float = 0.04
    dc_offset_codes: dict = field(default_factory=lambda: {"H": ((9.0, -6.0), (-4.0, 11.0)),
                                                           "V": ((-7.0, 5.0), (12.0, -3.0))})
    iq_gain_imbalance: float = 0.01
    iq_phase_imbalance_rad: float = float(np.deg2rad(1.0))
    adc_bits: int = 12
    if_chain: IfChain = field(default_factory=IfChain)
    interference: RadarInterference | None = None
    multipath: tuple = ()
    noise_free: bool = False
    seed: int = 0

    def __post_init__(self):
        if not isinstance(self.radar, ChirpConfig):
            raise ValueError(f"radar must be a ChirpConfig, got {type(self.radar).__name__}")
        if self.radar_configs is not None:
            if not isinstance(self.radar_configs, dict) or not set(self.radar_configs) <= set(RADAR_NAMES) \
                    or not all(isinstance(c, ChirpConfig) for c in self.radar_configs.values()):
                raise ValueError(f"radar_configs must map a subset of {RADAR_NAMES} to ChirpConfig")
        if not isinstance(self.anchor, AnchorModulation):
            raise ValueError("anchor must be an AnchorModulation")
        check_range(self.snr_db_at_1m, "snr_db_at_1m", -30.0, 120.0)
        check_range(self.noise_rms_codes, "noise_rms_codes", 0.0, 500.0, lo_open=True)
        check_range(self.occlusion_db, "occlusion_db", 0.0, 60.0)
        check_range(self.cross_pol_isolation_db, "cross_pol_isolation_db", 0.0, 80.0)
        check_range(self.radar_beamwidth_deg, "radar_beamwidth_deg", 5.0, 179.0)
        check_range(self.anchor_beamwidth_deg, "anchor_beamwidth_deg", 5.0, 179.0)
        if not isinstance(self.true_calibration, Calibration):
            raise ValueError("true_calibration must be a mifly.core.calibration_record.Calibration")
        if self.iq_sign not in (1, -1):
            raise ValueError(f"iq_sign must be +1 or -1, got {self.iq_sign!r}")
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("frame_period_s", _per_radar(self.frame_period_s, "frame_period_s", 1e-3, 10.0))
        set_("frame_phase_s", _per_radar(self.frame_phase_s, "frame_phase_s", 0.0, 10.0))
        set_("clock_drift_ppm", _per_radar(self.clock_drift_ppm, "clock_drift_ppm", -1e4, 1e4))
        first = self.first_frame_number
        if not isinstance(first, dict) or set(first) != set(RADAR_NAMES) or not all(
                isinstance(v, (int, np.integer)) and 0 <= v <= 0xFFFF for v in first.values()):
            raise ValueError(f"first_frame_number must map {RADAR_NAMES} to integers 0…65535, got {first!r}")
        check_range(self.frame_latency_s, "frame_latency_s", 0.0, 1.0)
        for name in RADAR_NAMES:
            cfg = self.config_for(name)
            if self.frame_period_s[name] < cfg.frame_duration_s:
                raise ValueError(f"frame_period_s[{name!r}] ({self.frame_period_s[name]} s) is shorter than the "
                                 f"frame's chirps ({cfg.frame_duration_s} s)")
        if not isinstance(self.imu, ImuModel):
            raise ValueError("imu must be an ImuModel")
        if not all(isinstance(c, ClutterReflector) for c in self.clutter):
            raise ValueError("clutter must be a sequence of ClutterReflector")
        set_("clutter", tuple(self.clutter))
        check_range(self.leakage_db, "leakage_db", -50.0, 150.0)
        check_range(self.leakage_range_m, "leakage_range_m", 0.0, 1.0)
        dc = self.dc_offset_codes
        if not isinstance(dc, dict) or set(dc) != set(RADAR_NAMES):
            raise ValueError(f"dc_offset_codes must be a dict with keys {RADAR_NAMES}")
        set_("dc_offset_codes", {k: as_finite_array(dc[k], f"dc_offset_codes[{k!r}]", shape=(2, 2))
                                 for k in RADAR_NAMES})
        check_range(self.iq_gain_imbalance, "iq_gain_imbalance", -0.5, 0.5)
        check_range(self.iq_phase_imbalance_rad, "iq_phase_imbalance_rad", -0.5, 0.5)
        if not isinstance(self.if_chain, IfChain):
            raise ValueError("if_chain must be a mifly.sim.ifchain.IfChain")
        if self.interference is not None:
            if not isinstance(self.interference, RadarInterference):
                raise ValueError("interference must be a mifly.sim.interference.RadarInterference or None")
            if not self.if_chain.lowpass_hz:
                raise ValueError("interference needs if_chain.lowpass_hz (the anti-alias filter shapes every burst)")
        if not all(isinstance(m, MultipathPlane) for m in self.multipath):
            raise ValueError("multipath must be a sequence of mifly.sim.multipath.MultipathPlane")
        set_("multipath", tuple(self.multipath))
        if self.adc_bits not in (8, 10, 12, 14, 16):
            raise ValueError(f"adc_bits must be one of 8, 10, 12, 14, 16, got {self.adc_bits!r}")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    def config_for(self, radar: str) -> ChirpConfig:
        """The chirp configuration of ``radar`` ("H" or "V")."""
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        if self.radar_configs and radar in self.radar_configs:
            return self.radar_configs[radar]
        return self.radar

    @property
    def imu_clock_offset_s(self) -> float:
        """IMU clock minus host clock, s: chosen so that the IMU sample for a frame stamped t (host) is at IMU time
        ``t + true_calibration.imu_time_offset_s`` (frames.md §7), i.e. offset + latency."""
        return float(self.true_calibration.imu_time_offset_s + self.frame_latency_s)

    def with_(self, **changes) -> "Scenario":
        """A validated copy with some fields changed."""
        return replace(self, **changes)
