"""Error statistics in the paper's Table I layout."""
import numpy as np
import pytest

from mifly.offline.error_stats import AXES, PAPER_TABLE_I, paper_table, percentile_table, pose_errors
from mifly.core.frames import euler_to_matrix


def test_pose_errors_per_axis_and_norm():
    p = np.array([[0.0, -2.0, 0.0], [1.0, -1.0, 0.5]])
    t = np.array([[0.03, -2.04, 0.0], [1.0, -1.0, 0.5]])
    R = euler_to_matrix(np.array([0.0, 0.1]), np.array([0.0, 0.0]), np.array([np.pi - 0.01, 0.0]))
    Rt = euler_to_matrix(np.array([0.0, 0.1]), np.array([0.0, 0.0]), np.array([-np.pi + 0.01, 0.0]))
    e = pose_errors(p, R, t, Rt)
    assert e["x"][0] == pytest.approx(0.03) and e["y"][0] == pytest.approx(0.04)
    assert e["3d"][0] == pytest.approx(0.05)
    assert e["yaw"][0] == pytest.approx(np.degrees(0.02))  # wrapped across ±180°
    assert e["3d"][1] == 0 and e["roll"][1] == pytest.approx(0, abs=1e-9)


def test_percentile_table_layout():
    e = {a: np.arange(11, dtype=float) for a in AXES}
    t = percentile_table(e)
    assert set(t) == set(AXES)
    assert t["x"] == {"p10": 1.0, "p50": 5.0, "p90": 9.0}


def test_paper_table_matches_table_i():
    t = paper_table()
    assert t["3d"] == {"p10": 0.030, "p50": 0.070, "p90": 0.145}
    assert t["yaw"]["p90"] == 3.1 and set(t) == set(PAPER_TABLE_I)


def test_bad_input_names_parameter():
    with pytest.raises(ValueError, match="true_position_m"):
        pose_errors(np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((3, 3)), np.tile(np.eye(3), (2, 1, 1)))
    with pytest.raises(ValueError, match="empty"):
        percentile_table({a: np.array([]) for a in AXES})
