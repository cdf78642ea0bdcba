"""mifly eval against simulated motion capture: acceptance figures, file variants, alignment pieces, refusals."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.offline.eval.align import align
from mifly.offline.eval.time_offset import AlignmentError, MocapInterpolator
from mifly.offline.eval.transforms import RigidTransform, read_pose_file, umeyama
from mifly.offline.eval.mocap import format_motive_csv, format_tum, parse_motive_csv, parse_tum
from mifly.offline.eval.session import evaluate_flight
from mifly.offline.error_stats import percentile_table
from mifly.core.frames import euler_to_matrix, matrix_to_quat, quat_to_matrix
from mifly.offline.eval.mocap_sim import simulate_session
from mifly.sim.trajectory import trajectory_linear, trajectory_static

NOISE_M = (0.01, 0.006, 0.008)   # injected position noise per anchor axis, m
NOISE_DEG = (0.5, 0.5, 1.0)      # injected roll, pitch, yaw noise, degrees
MOCAP = {"rate_hz": 120.0, "noise_m": 1e-4, "noise_deg": 0.01, "dropouts_per_s": 0.0}


def _angle_deg(Ra, Rb):
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def _injected_table(session, rows):
    e = session.injected["position_m"][rows]
    d = session.injected["rpy_deg"][rows]
    return percentile_table({"x": np.abs(e[:, 0]), "y": np.abs(e[:, 1]), "z": np.abs(e[:, 2]),
                             "3d": np.linalg.norm(e, axis=1), "roll": np.abs(d[:, 0]), "pitch": np.abs(d[:, 1]),
                             "yaw": np.abs(d[:, 2])})


@pytest.fixture(scope="module")
def session():
    """A 90-s 3D flight, poses at 90 Hz (both radars at their fastest) = truth + known noise; the Motive take at
    120 Hz without dropouts. The anchor ↔ mocap translation's σ is then ≈ 0.5 mm (the anchor lies 2–3 m from the
    flight, so the rotation's uncertainty moves its origin): the 1 mm acceptance holds with a margin of ~2 σ."""
    return simulate_session(5, 90.0, pose_rate_hz=90.0, mocap_kw=MOCAP, noise_m=NOISE_M, noise_deg=NOISE_DEG)


@pytest.fixture(scope="module")
def reference(session):
    track = parse_motive_csv(format_motive_csv(session.take), "drone", source="ref.csv")
    return evaluate_flight(session.poses, track, lever_arm_m=session.setup.body_in_rigid.t_m)


def test_acceptance_time_offset_alignment_and_percentiles(session, reference):
    a, s = reference.alignment, session.setup
    assert abs(a.time_offset_s - s.clock_offset_s) < 1e-3           # within 1 ms …
    assert abs(a.time_offset_s - s.clock_offset_s) < 4 * a.time_offset_sigma_s + 1e-5   # … and its σ is honest
    assert _angle_deg(a.anchor_in_mocap.R, s.anchor_in_mocap.R) < 0.05
    assert np.max(np.abs(a.anchor_in_mocap.t_m - s.anchor_in_mocap.t_m)) < 1e-3
    assert _angle_deg(a.body_in_rigid.R, s.body_in_rigid.R) < 0.05
    assert reference.evaluated > 7000 and reference.pairs == len(session.poses)
    assert reference.availability == pytest.approx(session.poses.availability)
    got, want = reference.table, _injected_table(session, reference.rows)
    for axis in want:
        for q in ("p10", "p50", "p90"):
            rel = abs(got[axis][q] / want[axis][q] - 1)
            # The p10 of an absolute per-axis error lies near zero, where an alignment error far below a
            # millimetre moves samples across it: it is held to 8 %; every other figure to 2 %.
            limit = 0.08 if (q == "p10" and axis != "3d") else 0.02
            assert rel < limit, (axis, q, got[axis][q], want[axis][q])


def _with_dropouts(take, seed=3, per_s=1.0, mean_s=0.1):
    rng = np.random.default_rng(seed)
    pos, q = take.bodies["drone"]
    pos = pos.copy()
    t = take.t_s
    for start, dur in zip(rng.uniform(t[0], t[-1], int(per_s * (t[-1] - t[0]))),
                          rng.exponential(mean_s, int(per_s * (t[-1] - t[0])))):
        pos[(t >= start) & (t < start + dur)] = np.nan
    bodies = dict(take.bodies)
    bodies["drone"] = (pos, q)
    return type(take)(frame_rate_hz=take.frame_rate_hz, t_s=t, bodies=bodies, markers=take.markers,
                      frame0=take.frame0)


@pytest.mark.parametrize("variant", ["millimetres", "tum", "dropouts"])
def test_dropouts_millimetres_and_tum_give_the_same_figures(session, reference, variant):
    take = session.take
    lever = session.setup.body_in_rigid.t_m
    if variant == "millimetres":
        track = parse_motive_csv(format_motive_csv(take, "Millimeters"), "drone")
    elif variant == "tum":
        pos, q = take.bodies["drone"]
        track = parse_tum(format_tum(take.t_s, pos, q), up_axis="y")
    else:
        track = parse_motive_csv(format_motive_csv(_with_dropouts(take)), "drone")
        assert track.missing > 500
    r = evaluate_flight(session.poses, track, lever_arm_m=lever)
    a, b = r.alignment, reference.alignment
    exact = variant != "dropouts"  # the same samples to the file's 6 decimals; dropouts remove some of them
    assert abs(a.time_offset_s - b.time_offset_s) < (2e-6 if exact else b.time_offset_sigma_s)
    assert abs(a.time_offset_s - session.setup.clock_offset_s) < 1e-3
    assert np.max(np.abs(a.anchor_in_mocap.t_m - b.anchor_in_mocap.t_m)) < (1e-6 if exact else 5e-4)
    assert _angle_deg(a.anchor_in_mocap.R, b.anchor_in_mocap.R) < (1e-4 if exact else 0.02)
    if exact:
        assert r.evaluated == reference.evaluated
    else:
        assert 0.8 * reference.evaluated < r.evaluated < reference.evaluated  # fixes inside a gap: no truth
    for axis, row in reference.table.items():
        for q, v in row.items():
            loose = 0.08 if (q == "p10" and axis != "3d") else 0.02  # a subset: see the acceptance test
            assert r.table[axis][q] == pytest.approx(v, rel=1e-3 if exact else loose), (axis, q)


def test_given_anchor_pose_and_time_offset(session, reference):
    s = session.setup
    r = evaluate_flight(session.poses, parse_motive_csv(format_motive_csv(session.take), "drone"),
                        time_offset_s=s.clock_offset_s, anchor_in_mocap=s.anchor_in_mocap,
                        lever_arm_m=s.body_in_rigid.t_m)
    a = r.alignment
    assert a.given["time"] and a.given["anchor"] and a.time_offset_sigma_s == 0
    assert np.array_equal(a.anchor_in_mocap.R, s.anchor_in_mocap.R) and a.coarse == []
    assert r.table["3d"]["p50"] == pytest.approx(reference.table["3d"]["p50"], rel=0.02)


def test_lever_arm_estimated_within_its_sigma(session):
    track = parse_motive_csv(format_motive_csv(session.take), "drone")
    try:
        r = evaluate_flight(session.poses, track, estimate_lever_arm=True)
    except AlignmentError as exc:  # observability depends on the flight's attitude changes
        assert "lever arm" in str(exc) and "--lever-arm" in str(exc)
        return
    a = r.alignment
    err = np.abs(a.body_in_rigid.t_m - session.setup.body_in_rigid.t_m)
    assert np.all(err < 4 * a.lever_sigma_m + 1e-4), (err, a.lever_sigma_m)


def test_umeyama_recovers_a_rigid_transform():
    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, (50, 3))
    R = euler_to_matrix(0.3, -0.2, 2.5)
    t = np.array([1.0, -2.0, 0.5])
    Rh, th, rms = umeyama(src, src @ R.T + t)
    assert np.allclose(Rh, R, atol=1e-12) and np.allclose(th, t, atol=1e-12) and rms < 1e-12
    mirrored = src * np.array([1, 1, -1])
    Rm, _, _ = umeyama(src, mirrored)
    assert np.linalg.det(Rm) == pytest.approx(1.0)          # never a reflection
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(src[:2], src[:2])


def test_interpolator_never_bridges_a_gap():
    t = np.array([0.0, 0.01, 0.02, 0.5, 0.51])
    p = np.arange(15, dtype=float).reshape(5, 3)
    q = np.tile([1.0, 0, 0, 0], (5, 1))
    m = MocapInterpolator(t, p, q, max_gap_s=0.025)
    ok = m.valid(np.array([-0.001, 0.005, 0.015, 0.1, 0.505, 0.6]))
    assert list(ok) == [False, True, True, False, True, False]
    assert list(m.valid(np.array([0.015]), margin_s=0.01)) == [False]   # the window reaches the gap
    pi, _ = m(np.array([0.005]))
    np.testing.assert_allclose(pi[0], (p[0] + p[1]) / 2)


def test_pose_file_yaml_and_json(tmp_path):
    R = euler_to_matrix(0.01, 0.02, 1.0)
    q = matrix_to_quat(R)
    f = tmp_path / "anchor.yaml"
    f.write_text(f"position_m: [1.0, 1.5, -2.0]\nquaternion_wxyz: [{', '.join(map(str, q))}]\n")
    T = read_pose_file(f)
    assert np.allclose(T.R, R) and np.allclose(T.t_m, [1.0, 1.5, -2.0])
    g = tmp_path / "anchor.json"
    g.write_text('{"t_m": [0, 0, 1], "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]]}')
    assert np.allclose(read_pose_file(g).apply([0, 1, 0]), [0, 0, 2])
    bad = tmp_path / "bad.yaml"
    bad.write_text("position_m: [1, 2]\n")
    with pytest.raises(ValueError, match="bad.yaml.*position_m must have shape"):
        read_pose_file(bad, "--anchor-pose")
    bad.write_text("R: [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n")
    with pytest.raises(ValueError, match="rotation matrix"):
        read_pose_file(bad, "--anchor-pose")
    bad.write_text("quaternion_wxyz: [1, 1, 0, 0]\n")
    with pytest.raises(ValueError, match="norm"):
        read_pose_file(bad)


def _mocap_of(session):
    return MocapInterpolator.of(parse_motive_csv(format_motive_csv(session.take), "drone"))


def test_refuses_a_flight_too_short():
    s = simulate_session(2, 2.0, mocap_kw=MOCAP)
    f = s.poses.fix
    with pytest.raises(AlignmentError, match="too short"):
        align(s.poses.t_s[f], s.poses.position_m[f], s.poses.quat_wxyz[f], _mocap_of(s), lever_arm_m=np.zeros(3))


def test_refuses_a_static_flight():
    traj = trajectory_static([0.1, -2.0, 0.2], duration_s=20.0)
    s = simulate_session(4, 20.0, trajectory=traj, mocap_kw=MOCAP, noise_m=(0.01, 0.01, 0.01))
    f = s.poses.fix
    with pytest.raises(AlignmentError, match="too static to estimate the time offset"):
        align(s.poses.t_s[f], s.poses.position_m[f], s.poses.quat_wxyz[f], _mocap_of(s), lever_arm_m=np.zeros(3))


def test_straight_flight_cannot_fix_the_rotation_about_its_line():
    traj = trajectory_linear([-0.5, -2.2, 0.1], [0.05, 0.0, 0.0], duration_s=20.0)
    s = simulate_session(3, 20.0, trajectory=traj, mocap_kw=MOCAP, noise_m=NOISE_M, noise_deg=NOISE_DEG)
    f = s.poses.fix
    args = (s.poses.t_s[f], s.poses.position_m[f], s.poses.quat_wxyz[f], _mocap_of(s))
    kw = dict(time_offset_s=s.setup.clock_offset_s, lever_arm_m=s.setup.body_in_rigid.t_m)
    with pytest.raises(AlignmentError, match="too straight .*--anchor-pose"):
        align(*args, **kw)
    # with the anchor pose given (markers on the anchor) the same flight is evaluated
    a = align(*args, anchor_in_mocap=s.setup.anchor_in_mocap, **kw)
    assert a.rms_m < 0.03 and _angle_deg(a.body_in_rigid.R, s.setup.body_in_rigid.R) < 0.1


def test_rigid_transform_checks():
    with pytest.raises(ValueError, match="rotation matrix"):
        RigidTransform(np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    T = RigidTransform(euler_to_matrix(0.1, 0.2, 0.3), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(T.inverse().apply(T.apply([[0.5, -1, 2]])), [[0.5, -1, 2]])


def test_z_up_export_gives_the_same_figures_and_a_wrong_up_axis_warns(session, reference):
    from mifly.offline.eval.mocap_sim import Y_UP_FROM_Z_UP

    pos, q = session.take.bodies["drone"]
    Rz = Y_UP_FROM_Z_UP.T  # Y-up room coordinates → a Z-up export of the same room
    q_z = matrix_to_quat(np.einsum("ij,njk->nik", Rz, quat_to_matrix(q)))
    text = format_tum(session.take.t_s, pos @ Rz.T, q_z)
    lever = session.setup.body_in_rigid.t_m
    r = evaluate_flight(session.poses, parse_tum(text, up_axis="z"), lever_arm_m=lever)
    assert r.warnings == []
    assert np.allclose(r.alignment.anchor_in_mocap.R, Rz @ reference.alignment.anchor_in_mocap.R, atol=1e-6)
    assert r.table["3d"] == pytest.approx(reference.table["3d"], rel=1e-4)
    wrong = evaluate_flight(session.poses, parse_tum(text, up_axis="y"), lever_arm_m=lever)
    assert len(wrong.warnings) == 1 and "--mocap-up" in wrong.warnings[0]


def test_poses_from_the_localizer_itself():
    s = simulate_session(6, 4.0, localizer=True, mocap_kw=MOCAP)
    assert s.injected is None and s.poses.availability > 0.5
    r = evaluate_flight(s.poses, parse_motive_csv(format_motive_csv(s.take), "drone"),
                        anchor_in_mocap=s.setup.anchor_in_mocap, lever_arm_m=s.setup.body_in_rigid.t_m)
    # the localizer's stamps trail the world by its frame latency (a few ms): τ absorbs it
    assert abs(r.alignment.time_offset_s - s.setup.clock_offset_s) < 0.01
    assert 0.005 < r.table["3d"]["p50"] < 0.06  # the demo's MiFly figures are ~2 cm median


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 31), n=st.integers(3, 60), spread=st.floats(0.05, 10.0))
def test_umeyama_round_trip_property(seed, n, spread):
    rng = np.random.default_rng(seed)
    src = rng.normal(0, spread, (n, 3))
    if np.linalg.svd(src - src.mean(axis=0), compute_uv=False)[1] < 1e-3 * spread:
        return  # (nearly) collinear points do not fix a rotation
    R = euler_to_matrix(*rng.uniform(-np.pi, np.pi, 3))
    t = rng.uniform(-100, 100, 3)
    Rh, th, rms = umeyama(src, src @ R.T + t)
    assert np.allclose(Rh, R, atol=1e-8) and np.allclose(th, t, atol=1e-6 * max(1.0, spread)) and rms < 1e-6


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31), as_json=st.booleans())
def test_pose_file_round_trip_property(tmp_path_factory, seed, as_json):
    import json as _json

    import yaml

    rng = np.random.default_rng(seed)
    R = euler_to_matrix(*rng.uniform(-np.pi, np.pi, 3))
    t = rng.uniform(-50, 50, 3)
    data = {"position_m": t.tolist(), "quaternion_wxyz": matrix_to_quat(R).tolist()}
    f = tmp_path_factory.mktemp("pose") / ("p.json" if as_json else "p.yaml")
    f.write_text(_json.dumps(data) if as_json else yaml.safe_dump(data))
    T = read_pose_file(f)
    assert np.allclose(T.R, R, atol=1e-12) and np.allclose(T.t_m, t, atol=1e-12)


def test_time_offset_found_across_the_search_range_and_refused_beyond_it():
    s = simulate_session(8, 20.0, mocap_kw=dict(MOCAP, lead_s=50.0))
    pos, q = s.take.bodies["drone"]
    m = MocapInterpolator(s.take.t_s, pos, q, max_gap_s=0.03)
    f = s.poses.fix
    args = (s.poses.t_s[f], s.poses.position_m[f], s.poses.quat_wxyz[f], m)
    a = align(*args, lever_arm_m=s.setup.body_in_rigid.t_m)  # the take started 50 s before the poses
    assert abs(a.time_offset_s - s.setup.clock_offset_s) < 1e-3
    assert s.poses.t_s[0] - s.take.t_s[0] - a.time_offset_s == pytest.approx(50.0, abs=0.05)
    with pytest.raises(AlignmentError, match="±30 s"):
        align(*args, lever_arm_m=s.setup.body_in_rigid.t_m, max_offset_s=30.0)
