"""The simulator's speed-ups changed no bit: FrameSynthesizer's ADC codes equal those the previous, slower code made.

``tests/data/sim_speed_identity.npz`` holds, for every frame of :func:`frame_cases` (rehearsal flights of three seeds,
both radars, chirps of 32–256 samples, 4–16 chirps, one RX, noise-free, iq_sign −1, a disabled channel and other
duties, the realistic IF chain with phase noise, multipath and the other radar's interference, no clutter, a sampled
trajectory, and the three site scenarios through SiteFrameSynthesizer), the SHA-256 of its codes as the simulator
computed them before it was made faster (commit 7a99f2b), plus a few whole frames. It was written by running this
file with that code on the path::

    PYTHONPATH=<checkout of 7a99f2b> .venv/bin/python tests/test_sim_speed_identity.py --write

Bit-exact floating point depends on the platform (libm, OpenBLAS kernels, numpy's loops), so the fixture also holds a
digest of a few such computations; where they differ on this machine, the frames cannot be compared and the test
skips, saying so.
"""
from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path

import numpy as np
import pytest

FIXTURE = Path(__file__).with_name("data") / "sim_speed_identity.npz"
#: Frames whose whole codes the fixture keeps (besides every frame's digest).
FULL_FRAMES = ("reh/s0/H/emu/0", "reh/s0/V/n256/3", "var/real/H/1", "site/corridor/V/2")


def frame_cases():
    """Yield ``(label, synthesizer, config, frame_number, t_s)`` — only public API, so the old code runs it too."""
    from mifly.field.rehearsal import flight_for, site_flight_for
    from mifly.sim import FrameSynthesizer, Scenario, trajectory_2d
    from mifly.sim.anchor import AnchorModulation
    from mifly.sim.flight import frame_start_times_s
    from mifly.sim.sampled_trajectory import SampledTrajectory
    from mifly.sim.scenario import realistic_calibration, realistic_fidelity
    from mifly.sim.site_flight import SiteFrameSynthesizer
    from radar_hal.config import ChirpConfig
    from radar_hal.emulator import Position2GoEmulator

    emu = Position2GoEmulator(lambda *a: None, clock=time.monotonic).chirp_config()
    cfgs = {"emu": emu, "n128": emu.with_(samples_per_chirp=128), "n256": emu.with_(samples_per_chirp=256),
            "c8n32": ChirpConfig().with_(samples_per_chirp=32, chirps_per_frame=8),
            "rx1": ChirpConfig().with_(num_rx=1, chirps_per_frame=4)}
    n = 40
    # The rehearsal flights (what the emulated boards synthesize).
    for seed in (0, 1, 2):
        sc, tr, _ = flight_for(seed, 20.0)
        for radar in ("H", "V"):
            s = FrameSynthesizer(sc, tr, radar=radar)
            for cname in (("emu", "n128", "n256", "c8n32", "rx1") if seed == 0 else ("emu", "n256")):
                for k in range(n if cname == "emu" else n // 4):
                    yield f"reh/s{seed}/{radar}/{cname}/{k}", s, cfgs[cname], k, 0.37 * seed + k * 0.011
    # Other worlds.
    sc0, tr0, _ = flight_for(3, 20.0)
    variants = {
        "noise_free": sc0.with_(noise_free=True),
        "iqneg": sc0.with_(iq_sign=-1, occlusion_db=6.0),
        "vdis": sc0.with_(anchor=AnchorModulation(enabled_v=False, duty_h=0.3, max_harmonic=3, clock_error_ppm=-7.0)),
        "real": realistic_fidelity(sc0),
        "real_noint": realistic_fidelity(sc0, interference=False),
        "real_iqneg": realistic_fidelity(sc0).with_(iq_sign=-1),
        "noclutter": sc0.with_(clutter=()),
    }
    for vname, sc in variants.items():
        for radar in ("H", "V"):
            s = FrameSynthesizer(sc, tr0, radar=radar)
            if sc.interference is not None:
                s.set_other_radar(frame_start_times_s(sc, "V" if radar == "H" else "H", 20.0))
            cfg = sc.config_for(radar)
            for k in range(n // 2):
                yield f"var/{vname}/{radar}/{k}", s, cfg, k, sc.frame_phase_s[radar] + k * sc.frame_period_s[radar] + 2.0
            for k in range(n // 8):
                yield f"var/{vname}/{radar}/n128/{k}", s, cfgs["n128"], k + 100, 1.1 + 0.013 * k
    # A trajectory known by samples (the SITL autopilot's).
    tr = trajectory_2d(5, duration_s=10.0)
    st = SampledTrajectory(horizon_s=0.05)
    for t in np.arange(0.0, 3.0, 0.01):
        p, R = tr.pose(t)
        st.append(t, p, R, tr.velocity(t), tr.angular_velocity_body(t))
    sc = Scenario(true_calibration=realistic_calibration(5), seed=77)
    for radar in ("H", "V"):
        s = FrameSynthesizer(sc, st, radar=radar)
        for k in range(n // 2):
            yield f"sampled/{radar}/{k}", s, cfgs["emu"], k, 0.5 + 0.057 * k
    # Several anchors (256 samples per chirp).
    for name in ("corridor", "l_hall", "docking_pads"):
        scenario, world, trajectory, _, _ = site_flight_for(name, 1, 10.0)
        for radar in ("H", "V"):
            s = SiteFrameSynthesizer(scenario, world, trajectory, radar=radar)
            for k in range(n // 4):
                yield f"site/{name}/{radar}/{k}", s, scenario.config_for(radar), k, 0.25 * k


def codes_digest(codes: np.ndarray) -> bytes:
    return hashlib.sha256(np.ascontiguousarray(codes).tobytes() + repr(codes.shape).encode()).digest()


def platform_digest() -> bytes:
    """SHA-256 over the platform-dependent computations the frames rest on (libm's exp/sin, the BLAS products,
    numpy's complex product and normal draws)."""
    rng = np.random.default_rng(12345)
    x = rng.uniform(0.0, 30.0, 4096)
    a, b = rng.standard_normal((64, 3, 3)), rng.standard_normal((3, 3))
    s = rng.standard_normal((1024, 13))
    parts = [np.exp(2j * np.pi * (x % 1.0)), np.sin(x), a @ a, a @ b, a @ b[0], a.reshape(-1, 3) @ b, s @ s[:13, :3],
             (x[:2048] + 1j * x[2048:]) * (x[2048:] - 1j * x[:2048]), rng.standard_normal(1000)]
    return hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in parts)).digest()


def write_fixture(path: Path = FIXTURE) -> None:
    labels, digests, full = [], [], {}
    for label, synth, cfg, k, t in frame_cases():
        codes = synth(cfg, k, t)
        labels.append(label)
        digests.append(np.frombuffer(codes_digest(codes), dtype=np.uint8))
        if label in FULL_FRAMES:
            full[label] = codes
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, labels=np.array(labels), digests=np.stack(digests),
                        platform=np.frombuffer(platform_digest(), dtype=np.uint8),
                        full_labels=np.array(list(full)), **{f"full_{i}": v for i, v in enumerate(full.values())})
    print(f"{len(labels)} frames → {path} ({path.stat().st_size / 1e3:.0f} kB)")


@pytest.fixture(scope="module")
def fixture():
    with np.load(FIXTURE) as z:
        data = {k: z[k] for k in z.files}
    if bytes(data["platform"]) != platform_digest():
        pytest.skip("this platform's libm/BLAS/numpy round differently from the one the fixture was made on: "
                    "its frames cannot be compared bit for bit")
    return data


def test_codes_are_those_of_the_slower_code(fixture):
    want = dict(zip(fixture["labels"].tolist(), map(bytes, fixture["digests"])))
    full = {label: fixture[f"full_{i}"] for i, label in enumerate(fixture["full_labels"].tolist())}
    seen, differ = 0, []
    for label, synth, cfg, k, t in frame_cases():
        codes = synth(cfg, k, t)
        seen += 1
        if label in full:
            assert np.array_equal(codes, full[label]), label
        if codes_digest(codes) != want.get(label):
            differ.append(label)
    assert seen == len(want) and not differ, f"{len(differ)} of {seen} frames differ, e.g. {differ[:5]}"


def test_the_batched_helpers_match_their_one_at_a_time_forms():
    """The helpers the synthesizer batches with, against the per-item functions they replace (random inputs)."""
    from mifly.sim.anchor import fractional_cycles, modulation_waveform, modulation_waveforms
    from mifly.sim.link import polarization_coupling, polarization_couplings
    from mifly.sim.trajectory import trajectory_3d

    rng = np.random.default_rng(7)
    x = np.concatenate([rng.uniform(-5.0, 5.0, 5000), rng.uniform(0.0, 1e12, 5000), [0.0, -0.0, 1.0, -1.0, 2.0**60]])
    f = fractional_cycles(x)
    assert np.array_equal(f, np.mod(x, 1.0)) and np.array_equal(np.signbit(f), np.signbit(np.mod(x, 1.0)))
    for _ in range(20):
        t = rng.uniform(-1e-4, 30.0, (8, 32))
        fr, du, t0 = rng.uniform(1e3, 2e5, 2), rng.uniform(0.05, 0.95, 2), rng.uniform(0.0, 1e-4, 2)
        m = int(rng.integers(1, 12))
        assert np.array_equal(modulation_waveforms(t, fr, du, t0, m),
                              np.stack([modulation_waveform(t, fr[i], du[i], t0[i], m) for i in range(2)]))
    u = rng.standard_normal((16, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    e = rng.standard_normal((16, 3))
    p = np.eye(3)[[0, 2]]
    assert np.array_equal(polarization_couplings(u, e, p, 22.0),
                          np.stack([polarization_coupling(u, e, pk, 22.0) for pk in p]))
    tr = trajectory_3d(4, duration_s=5.0)
    t = rng.uniform(0.0, 5.0, (16, 64))
    for got, want in zip(tr._pose_of_finite(t), tr.pose(t)):
        assert np.array_equal(got, want)


if __name__ == "__main__":
    if sys.argv[1:2] != ["--write"]:
        sys.exit("usage: tests/test_sim_speed_identity.py --write   (with the reference simulator on PYTHONPATH)")
    write_fixture()


def test_a_trajectory_with_motion_of_its_own_is_synthesized_from_it():
    """The synthesizer's fast pose evaluates the generated sinusoids; a subclass that moves otherwise (a bench's
    tripod, a sampled flight) must get its own pose: the bench calibration's stations are such motions."""
    from calibration.bench import PROCEDURE, station_motion

    motion = station_motion(PROCEDURE[0], (0.0, 1.5, 0.0))
    t = np.linspace(0.0, motion.duration_s, 64).reshape(4, 16)
    fast, slow = motion._pose_of_finite(t), motion.pose(t)
    assert np.array_equal(fast[0], slow[0]) and np.array_equal(fast[1], slow[1])
    assert np.ptp(slow[1][..., 0, 0]) > 0.01  # it really turns (the base class's terms would hold it still)
