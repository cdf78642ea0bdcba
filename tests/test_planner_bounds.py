"""Planner search bounds (candidate count, time) and progress on long searches; the plot's legend."""
import time

import pytest

from anchor_fw import planner
from anchor_fw.planner import plan, plan_figure
from mifly.cli.main import main


def run(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


@pytest.mark.parametrize("grid", [1, 10])
def test_too_fine_a_grid_is_refused_at_once(grid):
    t0 = time.monotonic()
    with pytest.raises(ValueError, match="grid_hz") as e:
        plan(1, 5.0, grid_hz=grid)
    assert time.monotonic() - t0 < 2.0
    assert "candidate" in str(e.value) and "at least" in str(e.value)


def test_cli_fine_grid_exits_2_quickly_with_the_smallest_grid(capsys):
    t0 = time.monotonic()
    code, out, err = run(["anchor", "plan", "--grid-hz", "1"], capsys)
    assert time.monotonic() - t0 < 5.0
    assert code == 2 and err.count("\n") == 1 and "--grid-hz" in err and "at least" in err


def test_the_bound_still_allows_the_grid_it_names(monkeypatch):
    monkeypatch.setattr(planner.search, "MAX_CANDIDATES", 150)    # a small bound keeps the test fast; the rule is the same
    with pytest.raises(ValueError) as e:
        plan(1, 5.0, grid_hz=1)
    smallest = float(str(e.value).split("at least ")[1].split(" Hz")[0])
    assert plan(1, 5.0, grid_hz=smallest, suggest=False).anchors


def test_progress_is_reported_on_long_searches():
    msgs = []
    plan(1, 5.0, grid_hz=500, progress=msgs.append, progress_after_s=0.0)
    assert msgs and any("grid" in m for m in msgs)
    quiet = []
    plan(1, 5.0, progress=quiet.append, progress_after_s=3600.0)
    assert quiet == []


def test_cli_prints_progress_on_stderr_when_slow(capsys, monkeypatch):
    monkeypatch.setattr(planner, "PROGRESS_AFTER_S", 0.0)
    code, out, err = run(["anchor", "plan", "--grid-hz", "500", "--json"], capsys)
    assert code == 0
    assert "planning:" in err


def test_plot_has_a_legend():
    fig = plan_figure(plan(1, 5.0))
    legend = fig.axes[0].get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    assert any("used" in s for s in labels) and any("clutter" in s for s in labels) \
        and any("harmonic" in s for s in labels)


def test_harmonics_below_the_floor_do_not_reject_a_pair():
    from anchor_fw.planner import check_frequencies, harmonic_level

    # the firmware's 0.5 on an odd PWM period: even harmonics at -61 dB, below any IF noise floor
    assert harmonic_level(2, 0.500276) < planner.HARMONIC_FLOOR
    assert check_frequencies(40000, 66000, duty=0.500276) == []
    # a duty really off 50 % still brings in even harmonics that count
    assert harmonic_level(2, 0.45) > planner.HARMONIC_FLOOR
    assert check_frequencies(40000, 66000, duty=0.45) != []
