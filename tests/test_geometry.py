"""Direction-cosine geometry, the paper's Eq. 3–5 and its difference, pose (Eq. 13–15), covariance."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core import geometry
from mifly.core.frames import DEFAULT_MOUNTING, euler_to_matrix, rot_x, rot_y, rot_z

DEG = np.pi / 180
R_DEF = np.stack([DEFAULT_MOUNTING[n][0] for n in ("H", "V")])
ARMS0 = np.zeros((2, 3))


def measure(p, R_mount, arms):
    """Exact (r, s) of anchor positions p (B, 3) seen by both radars."""
    r = np.empty((p.shape[0], 2))
    s = np.empty((p.shape[0], 2))
    for i in range(2):
        d = p - arms[i]
        r[:, i] = np.linalg.norm(d, axis=1)
        s[:, i] = (d @ R_mount[i][:, 0]) / r[:, i]
    return r, s


angles = st.floats(-50 * DEG, 50 * DEG)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.3, 8.0), angles, angles)
def test_eq3_5_versus_exact_direction_cosines(r, phi, theta):
    sh, sv = np.sin(phi), np.sin(theta)
    paper = geometry.paper_position(r, sh, sv)
    u, excess = geometry.direction_from_cosines(R_DEF[0][:, 0], R_DEF[1][:, 0], np.array([sh]), np.array([sv]),
                                                np.array([0.0, 1.0, 0.0]))
    if sh ** 2 + sv ** 2 > 1:
        assert excess[0] > 0
        return
    exact = r * u[0]
    assert np.linalg.norm(paper) == pytest.approx(r, rel=1e-9)  # both forms keep the range
    assert np.linalg.norm(exact) == pytest.approx(r, rel=1e-9)
    assert paper[2] == pytest.approx(exact[2], abs=1e-12)  # z = r sin θ in both
    assert exact[0] - paper[0] == pytest.approx(geometry.paper_x_shrink_m(r, phi, theta), abs=1e-9)
    assert exact[0] == pytest.approx(r * sh, abs=1e-12)  # the array measures the direction cosine


def test_eq3_5_difference_worked_numbers():
    # r sin φ (1 − cos θ); hw_docs/localizer.md §5 (frames.md §5.1 quotes 1.3 mm / 3.2 cm for these cases)
    assert geometry.paper_x_shrink_m(2.0, 20 * DEG, 5 * DEG) == pytest.approx(2.60e-3, abs=0.01e-3)
    assert geometry.paper_x_shrink_m(2.0, 30 * DEG, 15 * DEG) == pytest.approx(3.41e-2, abs=0.01e-2)
    assert geometry.paper_x_shrink_m(2.0, 30 * DEG, 0.0) == 0.0


@st.composite
def mountings(draw, max_deg=15.0):
    """Default mountings, each misaligned by up to ``max_deg`` about random axes, lever arms up to 10 cm."""
    Rs = []
    for i in range(2):
        a = [draw(st.floats(-max_deg * DEG, max_deg * DEG)) for _ in range(3)]
        Rs.append(rot_z(a[0]) @ rot_x(a[1]) @ rot_y(a[2]) @ R_DEF[i])
    arms = np.array([[draw(st.floats(-0.1, 0.1)) for _ in range(3)] for _ in range(2)])
    return np.stack(Rs), arms


@settings(max_examples=60, deadline=None)
@given(mountings(), st.floats(-0.7, 0.7), st.floats(0.8, 5.0), st.floats(-0.7, 0.7))
def test_round_trip_with_random_mountings_and_lever_arms(mount, x, y, z):
    R_mount, arms = mount
    p = np.array([[x, y, z]])
    r, s = measure(p, R_mount, arms)
    var = np.full((1, 2), 1e-6)
    p_hat, cov, excess, _ = geometry.solve_anchor_position(r, s, var, var, R_mount, arms)
    assert np.allclose(p_hat, p, atol=1e-7)
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)


def test_default_mounting_gives_the_documented_unit_vector():
    sh, sv = np.array([0.3]), np.array([-0.2])
    u, excess = geometry.direction_from_cosines(R_DEF[0][:, 0], R_DEF[1][:, 0], sh, sv, np.array([0, 1.0, 0]))
    assert np.allclose(u[0], [0.3, np.sqrt(1 - 0.09 - 0.04), -0.2])
    assert excess[0] == pytest.approx(0.09 + 0.04 - 1)


def test_inconsistent_cosines_are_flagged():
    r = np.array([[2.0, 2.0]])
    s = np.array([[0.8, 0.8]])  # 0.64 + 0.64 > 1: no real direction
    _, _, excess, sigma = geometry.solve_anchor_position(r, s, np.full((1, 2), 1e-4), np.full((1, 2), 1e-4),
                                                         R_DEF, ARMS0)
    assert excess[0] == pytest.approx(0.28)
    assert excess[0] > 10 * sigma[0]


def test_pose_worked_example_and_yaw():
    # frames.md §2: level, facing the anchor 2 m ahead → p_drone^a = (0, −2, 0)
    pos, _ = geometry.pose_from_anchor(np.array([[0.0, 2.0, 0.0]]), np.eye(3)[None])
    assert np.allclose(pos[0], [0, -2, 0])
    # yawed +90° (nose left) the anchor dead ahead means the drone is at +x of the anchor
    R = euler_to_matrix(0.0, 0.0, np.pi / 2)[None]
    pos, _ = geometry.pose_from_anchor(np.array([[0.0, 2.0, 0.0]]), R)
    assert np.allclose(pos[0], [2, 0, 0])


def test_covariance_matches_monte_carlo():
    rng = np.random.default_rng(3)
    p = np.array([0.4, 2.0, -0.3])
    r0, s0 = measure(p[None], R_DEF, ARMS0)
    var_r, var_s = np.array([[4e-4, 9e-4]]), np.array([[2e-4, 5e-4]])
    n = 2000
    r = r0 + rng.standard_normal((n, 2)) * np.sqrt(var_r)
    s = s0 + rng.standard_normal((n, 2)) * np.sqrt(var_s)
    p_hat, cov, _, _ = geometry.solve_anchor_position(r, s, np.repeat(var_r, n, 0), np.repeat(var_s, n, 0),
                                                      R_DEF, ARMS0)
    emp = np.cov(p_hat.T)
    pred = cov.mean(axis=0)
    assert np.allclose(np.diag(emp), np.diag(pred), rtol=0.15)


def test_baseline_covariance_matches_monte_carlo():
    rng = np.random.default_rng(4)
    n = 2000
    r = 2.0 + rng.standard_normal((n, 2)) * 0.02
    s = np.array([0.3, -0.2]) + rng.standard_normal((n, 2)) * np.array([0.01, 0.02])
    vr = np.full((n, 2), 4e-4)
    vs = np.tile([1e-4, 4e-4], (n, 1))
    p, cov = geometry.paper_position_in_body(r, s, vr, vs, R_DEF, ARMS0)
    assert np.allclose(np.diag(np.cov(p.T)), np.diag(cov.mean(axis=0)), rtol=0.15)


def test_bad_inputs_name_the_parameter():
    ok = np.ones((1, 2))
    with pytest.raises(ValueError, match="range_m"):
        geometry.solve_anchor_position(np.ones(2), ok * 0.1, ok, ok, R_DEF, ARMS0)
    with pytest.raises(ValueError, match="sin_angle contains NaN"):
        geometry.solve_anchor_position(ok, np.array([[np.nan, 0.0]]), ok, ok, R_DEF, ARMS0)
    with pytest.raises(ValueError, match="R_body_from_radar"):
        geometry.solve_anchor_position(ok, ok * 0.1, ok, ok, np.eye(3), ARMS0)
    with pytest.raises(ValueError, match="R_df_a"):
        geometry.pose_from_anchor(np.zeros((2, 3)), np.eye(3)[None])


def test_attitude_error_enters_the_covariance_across_the_line_of_sight():
    p = np.array([[0.0, 2.0, 0.0]])
    zero = np.zeros((1, 3, 3))
    _, cov = geometry.pose_from_anchor(p, np.eye(3)[None], zero, attitude_sigma_rad=0.01)
    # a 0.01 rad attitude error at 2 m: 2 cm across the line of sight (x, z), nothing along it (y)
    assert np.allclose(np.diag(cov[0]), [0.02 ** 2, 0.0, 0.02 ** 2])
    rng = np.random.default_rng(5)
    d = rng.standard_normal((4000, 3)) * 0.01
    moved = np.array([-(euler_to_matrix(*a) @ p[0]) for a in d[:, [1, 0, 2]]])  # roll=y, pitch=x, yaw=z axes
    assert np.allclose(np.cov(moved.T), cov[0], atol=2e-5)


@settings(max_examples=40, deadline=None)
@given(mountings(max_deg=5.0), st.floats(-0.5, 0.5), st.floats(1.2, 4.0), st.floats(-0.5, 0.5))
def test_baseline_applies_the_calibration_and_keeps_eq3_5(mount, x, y, z):
    """Calibrated radars' measurements (misaligned ≤ 5°, lever arms ≤ 10 cm) give the same Eq. 3–5 point as
    ideal co-located radars would."""
    R_mount, arms = mount
    p = np.array([[x, y, z]])
    r, s = measure(p, R_mount, arms)
    var = np.full((1, 2), 1e-6)
    got, _ = geometry.paper_position_in_body(r, s, var, var, R_mount, arms)
    l_m = arms.mean(axis=0)
    r0, s0 = measure(p - l_m, R_DEF, ARMS0)
    ideal, _ = geometry.paper_position_in_body(r0, s0, var, var, R_DEF, ARMS0)
    assert np.allclose(got, ideal + l_m, atol=1e-3)


def _random_rotation(draw):
    q = np.array([draw(st.floats(-1.0, 1.0)) for _ in range(4)])
    n = np.linalg.norm(q)
    if n < 1e-3:
        return np.eye(3)
    w, x, y, z = q / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@st.composite
def any_mountings(draw):
    """Any proper rotation per radar (not only small misalignments), lever arms up to 10 cm."""
    R = np.stack([_random_rotation(draw) for _ in range(2)])
    arms = np.array([[draw(st.floats(-0.1, 0.1)) for _ in range(3)] for _ in range(2)])
    return R, arms


@settings(max_examples=150, deadline=None)
@given(any_mountings(), st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(0.8, 5.0))
def test_baseline_with_any_mounting_is_right_or_refused(mount, a, c, r_true):
    """Every proper mounting either gives the point ideal co-located nominal radars at the mean lever arm would
    give (Eq. 3–5 as the paper has them), or is refused with a ValueError saying why — never a wrong point."""
    R_mount, arms = mount
    b, f = R_mount[:, :, 0], R_mount[:, :, 1]
    fm = f.sum(axis=0)
    # an anchor in front of both radars and of the nominal +y direction, in the direction (a, 1, c) of the mean
    # boresight's frame
    l_m = arms.mean(axis=0)
    var = np.full((1, 2), 1e-6)
    normal = np.cross(b[0], b[1])
    parallel = np.linalg.norm(normal) < 0.1
    off_deg = np.degrees(np.arccos(np.clip(fm[1] / max(np.linalg.norm(fm), 1e-12), -1, 1)))
    face = abs(normal @ fm) / max(np.linalg.norm(normal) * np.linalg.norm(fm), 1e-12)
    tilted = np.degrees(np.arccos(min(1.0, face))) > geometry.PAPER_MAX_BORESIGHT_DEG
    if parallel or tilted or off_deg > geometry.PAPER_MAX_BORESIGHT_DEG:
        with pytest.raises(ValueError, match="R_body_from_radar"):
            geometry.paper_position_in_body(np.ones((1, 2)), np.zeros((1, 2)), var, var, R_mount, arms)
        return
    u = np.array([a, 1.0, c]) / np.linalg.norm([a, 1.0, c])
    p = (l_m + r_true * u)[None]
    if np.any(np.einsum("ij,ij->i", p - arms, f) <= 0.05 * r_true):  # behind a radar: it cannot see it
        return
    if (u @ normal) * np.sign(normal @ fm) < 0.1 * np.linalg.norm(normal):
        return  # on the far side of the baselines' plane: its mirror image gives the same cosines (any method)
    r, s = measure(p, R_mount, arms)
    got, _ = geometry.paper_position_in_body(r, s, var, var, R_mount, arms)
    r0, s0 = measure(p - l_m, R_DEF, ARMS0)
    ideal, _ = geometry.paper_position_in_body(r0, s0, var, var, R_DEF, ARMS0)
    assert np.allclose(got, ideal + l_m, atol=2e-3), (got, ideal + l_m, p)


@pytest.mark.parametrize("which, R_extra", [(0, rot_y(np.pi)), (1, rot_y(np.pi / 2))])
def test_baseline_with_a_radar_upside_down_or_turned_90_degrees(which, R_extra):
    """The two mountings that used to give metre-level baseline errors (H upside down, V turned 90°)."""
    R_mount = R_DEF.copy()
    R_mount[which] = R_extra  # R_body_from_radar itself: H Ry(180°) has baseline −x, V Ry(+90°) baseline −z
    p = np.array([[0.4, 2.0, -0.3], [-0.6, 2.5, 0.5]])
    r, s = measure(p, R_mount, ARMS0)
    var = np.full((2, 2), 1e-6)
    got, _ = geometry.paper_position_in_body(r, s, var, var, R_mount, ARMS0)
    r0, s0 = measure(p, R_DEF, ARMS0)
    ideal, _ = geometry.paper_position_in_body(r0, s0, var, var, R_DEF, ARMS0)
    assert np.allclose(got, ideal, atol=1e-4)
    assert np.all(np.linalg.norm(got - p, axis=1) < 0.1)  # the paper's own Eq. 3–5 error only


def test_baseline_refuses_radars_not_looking_along_body_y():
    R_mount = np.stack([rot_x(np.pi / 2) @ R for R in R_DEF])  # both look along body +z
    var = np.full((1, 2), 1e-6)
    with pytest.raises(ValueError, match="mean boresight is 90°"):
        geometry.paper_position_in_body(np.ones((1, 2)), np.zeros((1, 2)), var, var, R_mount, ARMS0)
    with pytest.raises(ValueError, match="proper rotation"):
        geometry.paper_position_in_body(np.ones((1, 2)), np.zeros((1, 2)), var, var, -R_DEF, ARMS0)


@settings(max_examples=60, deadline=None)
@given(mountings(), st.floats(-0.7, 0.7), st.floats(0.8, 5.0), st.floats(-0.7, 0.7), st.floats(-0.02, 0.02),
       st.floats(-0.05, 0.05), st.integers(1, 4))
def test_single_fix_path_agrees_with_the_batched_solve(mount, x, y, z, dr, ds, iterations):
    """B = 1 runs the Gauss–Newton on Python floats; it must give the batched path's numbers up to rounding,
    also from a noisy (inconsistent) measurement and with few iterations (not yet converged)."""
    R_mount, arms = mount
    p = np.array([[x, y, z]])
    r, s = measure(p, R_mount, arms)
    r, s = r + np.array([[dr, -dr]]), np.clip(s + np.array([[ds, -0.5 * ds]]), -0.99, 0.99)
    vr, vs = np.array([[1e-4, 3e-4]]), np.array([[2e-4, 5e-5]])
    two = geometry.solve_anchor_position(np.repeat(r, 2, 0), np.repeat(s, 2, 0), np.repeat(vr, 2, 0),
                                         np.repeat(vs, 2, 0), R_mount, arms, iterations=iterations)
    one = geometry.solve_anchor_position(r, s, vr, vs, R_mount, arms, iterations=iterations)
    assert np.allclose(one[0][0], two[0][0], rtol=0, atol=1e-11)
    assert np.allclose(one[1][0], two[1][0], rtol=1e-9, atol=1e-18)
    assert one[2][0] == two[2][0] and one[3][0] == two[3][0]
