"""`mifly anchor plan --site`: co-visibility over the flight volume from the radars' and anchors' cones and the
range limits, and the sideband-collision check at the ranges the geometry gives (mifly.core.site_plan)."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from mifly.core.site import site_document, site_from_document
from mifly.core.site_plan import VisibilityModel, check_site_plan, grid_positions, visibility
from mifly.sim.site_flight import corridor_site
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)


def _run(args, capsys):
    from mifly.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(args)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_visibility_follows_the_cones_and_ranges():
    site = corridor_site(1, 3.0)  # A0 at the origin facing −y
    P = np.array([[0.0, -2.0, 0.0], [1.9, -2.0, 0.0], [2.1, -2.0, 0.0], [0.0, -5.5, 0.0], [0.0, 1.0, 0.0]])
    v = visibility(site, P, [0.0, 180.0], VisibilityModel())
    assert v[0, :, 0].tolist() == [True, True, False, False, False]  # 43.5° in, 46.4° out, 5.5 m beyond 5 m, behind
    assert not v[1].any()  # facing away from the wall
    assert grid_positions([[0, 0, 0], [1, 1, 0]], 0.5).shape == (9, 3)


def test_corridor_pairs_seen_together_and_no_collision_with_the_planned_frequencies():
    site = corridor_site(3, 3.0)
    r = check_site_plan(site, [[-1.0, -2.5, 0.0], [7.0, -1.5, 0.0]], step_m=0.25, headings_deg=[0.0], radar=R256)
    assert set(r.together) == {"A0+A1", "A1+A2"} and r.never_together == ["A0+A2"]
    assert r.collisions == {} and r.covered > 0.9


def _close_pair(spacing_m):
    """Two anchors whose H channels are 2 kHz apart (less than a bin at 256 samples): they collide where both are
    seen at about the same range, never when they are never seen together."""
    doc = site_document(corridor_site(2, spacing_m))
    doc["anchors"][1]["f_h_hz"] = doc["anchors"][0]["f_h_hz"] + 2000.0
    return doc


def test_collisions_only_where_the_colliding_anchors_are_seen_together(tmp_path, capsys):
    near = site_from_document(_close_pair(3.0))
    r = check_site_plan(near, [[-1.0, -3.0, 0.0], [4.0, -1.5, 0.0]], step_m=0.25, headings_deg=[0.0], radar=R256)
    assert r.collisions and r.collision_positions > 0
    worst = min(r.collisions.values(), key=lambda c: c["gap_bins"])
    assert "A0.H" in worst["text"] and "A1.H" in worst["text"]
    assert abs(worst["at_m"][0] - 1.5) < 0.6  # where both ranges are equal: midway
    # the same frequencies 12 m apart are never seen together: `site check` refuses them, the geometry does not
    far = tmp_path / "far.yaml"
    far.write_text(yaml.safe_dump(_close_pair(12.0)))
    code, _, err = _run(["site", "check", str(far), "--samples", "256"], capsys)
    assert code == 2
    code, out, err = _run(["anchor", "plan", "--site", str(far), "--samples", "256", "--json"], capsys)
    j = json.loads(out)
    assert code == 0 and j["ok"] and j["never_together"] == ["A0+A1"] and j["collisions"] == {}, err


def test_cli_text_json_and_exit_codes(tmp_path, capsys):
    good = tmp_path / "site.yaml"
    good.write_text(yaml.safe_dump(site_document(corridor_site(3, 3.0))))
    code, out, err = _run(["anchor", "plan", "--site", str(good), "--samples", "256", "--volume",
                           "-1,-2.5,0,7,-1.5,0", "--drone-yaw-deg", "0"], capsys)
    assert code == 0, err
    assert "seen together: A0+A1 at" in out and "never seen together: A0+A2" in out and "collisions: none" in out
    bad = tmp_path / "close.yaml"
    bad.write_text(yaml.safe_dump(_close_pair(3.0)))
    code, out, err = _run(["anchor", "plan", "--site", str(bad), "--samples", "256", "--volume", "-1,-3,0,4,-1.5,0"],
                          capsys)
    assert code == 6 and "collide at" in err and err.count("\n") == 1 and "meets" in out
    for args, msg in ((["--volume", "1,2,3"], "--volume must be X0,Y0,Z0,X1,Y1,Z1"),
                      (["--anchors", "2"], "--anchors does not apply to --site"),
                      (["--step-m", "0.001"], "--step-m must be within"),
                      (["--radar-fov-deg", "120"], "--radar-fov-deg must be within")):
        code, _, err = _run(["anchor", "plan", "--site", str(good)] + args, capsys)
        assert code == 2 and msg in err and err.count("\n") == 1, err
    code, _, err = _run(["anchor", "plan", "--drone-yaw-deg", "0"], capsys)
    assert code == 2 and "--drone-yaw-deg needs --site" in err
    code, out, err = _run(["anchor", "plan", "--site", str(tmp_path / "missing.yaml"), "--json"], capsys)
    assert code == 2 and "error" in json.loads(out)
