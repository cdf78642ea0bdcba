"""`mifly demo`: the Table I comparison, its --json contract, and the acceptance figures."""
import json
import subprocess
import sys

import numpy as np
import pytest

from mifly.offline.demo import ALL_METHODS, METHODS, run_demo
from mifly.offline.error_stats import AXES
from mifly.sim import demo_scenarios, trajectory_1d

KEYS = {"p10", "p50", "p90"}


def _check_table(t):
    assert set(t) == set(AXES)
    for axis in AXES:
        assert set(t[axis]) == KEYS
        assert all(isinstance(v, float) and np.isfinite(v) and v >= 0 for v in t[axis].values())
        assert t[axis]["p10"] <= t[axis]["p50"] <= t[axis]["p90"]


def test_run_demo_on_a_short_flight_reports_every_method():
    name, scenario, _ = demo_scenarios(0)[0]
    flight = [(name, scenario, trajectory_1d(3, duration_s=2.0))]
    stages = []
    result = run_demo(0, progress=lambda s, d, t: stages.append((s, d, t)), flights=flight)
    assert stages[-1][1] == stages[-1][2] == 4
    assert [s for s, _, _ in stages][-1].startswith("filter and smoother")
    assert 0 < result.fixes <= result.pairs
    assert all(result.accepted[m] >= result.fixes for m in ALL_METHODS)
    assert result.accepted["ekf"] == result.accepted["smoother"] <= result.pairs
    assert result.availability["mifly"] == pytest.approx(result.accepted["mifly"] / result.pairs)
    assert 0.0 < result.availability["baseline"] <= result.availability["mifly"] <= 1.0
    assert all(k.startswith(("H: ", "V: ", "pair: ")) and not any(c.isdigit() for c in k)
               for k in result.no_fix_reasons["baseline"])  # countable: radar names and short reasons only
    for m in ALL_METHODS:
        _check_table(result.tables[m])
    assert set(result.no_fix_reasons) == set(METHODS)
    assert result.tables["mifly"]["3d"]["p50"] < result.tables["baseline"]["3d"]["p50"]


def test_run_demo_refuses_an_empty_flight_list():
    with pytest.raises(ValueError, match="flights"):
        run_demo(0, flights=[])


def test_demo_json_contract_and_acceptance():
    """The full demo through the real command: one JSON object on stdout; ours beats the acceptance figures."""
    proc = subprocess.run([sys.executable, "-c", "from mifly.cli.main import main; main()", "demo", "--json",
                           "--seed", "0"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)  # the whole of stdout is one JSON object
    assert set(out) == {"units", "fixes", "methods", "paper"}
    assert out["units"] == {"position": "m", "rotation": "deg"}
    assert isinstance(out["fixes"], int) and out["fixes"] > 800
    assert set(out["methods"]) == {"baseline", "mifly", "ekf", "smoother"}
    for t in list(out["methods"].values()) + [out["paper"]]:
        _check_table(t)
    ours, base = out["methods"]["mifly"]["3d"], out["methods"]["baseline"]["3d"]
    assert ours["p50"] <= 0.035 and ours["p90"] <= 0.070
    assert ours["p50"] <= 0.5 * base["p50"]
    # The baseline is the paper's method at an SNR chosen so that it lands near the paper's 7 cm / 14.5 cm.
    assert 0.045 <= base["p50"] <= 0.10 and 0.09 <= base["p90"] <= 0.22
    # The IMU fused in (the simulator's IMU, the filter's defaults) on the same pairs: better than single-shot, the
    # smoother at least as good as the filter.
    ekf, smoothed = out["methods"]["ekf"]["3d"], out["methods"]["smoother"]["3d"]
    assert ekf["p50"] < ours["p50"] and ekf["p90"] < ours["p90"]
    assert smoothed["p50"] <= ekf["p50"] and smoothed["p90"] <= ekf["p90"]
