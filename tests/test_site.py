"""The site file (mifly.core.site, `mifly site show|check`): the document round trip, every refusal naming the
anchor and field, and the CLI's one-line errors."""
from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.cli.main import main
from mifly.core.site import Site, SiteError, check_site_frequencies, site_document, site_from_document

# two anchors whose frequencies the planner accepts with 256 samples per chirp (`mifly anchor plan --anchors 2
# --samples 256`)
GOOD = {"version": 1, "site_frame": "corridor: x along the wall, z up", "heading_deg": 12.5, "anchors": [
    {"id": "A", "f_h_hz": 50000, "f_v_hz": 200000, "position_m": [0.0, 0.0, 1.2], "yaw_deg": 0.0,
     "sigma": {"position_m": 0.005, "yaw_deg": 0.3}},
    {"id": "B", "f_h_hz": 320000, "f_v_hz": 370000, "position_m": [3.0, 0.0, 1.2], "yaw_deg": 90.0,
     "sigma": {"position_m": [0.005, 0.005, 0.003], "yaw_deg": 0.3}, "source": "solved"}]}


def _radar256():
    from radar_hal.config import ChirpConfig
    return ChirpConfig().with_(samples_per_chirp=256)


def test_good_site_loads_and_transforms():
    s = site_from_document(copy.deepcopy(GOOD), "site.yaml")
    assert [a.id for a in s.anchors] == ["A", "B"] and s.heading_deg == 12.5
    b = s.anchor("B")
    np.testing.assert_allclose(b.sigma_position_m, [0.005, 0.005, 0.003])
    # yaw 90°: the anchor's x axis is the site's y axis
    np.testing.assert_allclose(b.to_site([1.0, 0.0, 0.0]), [3.0, 1.0, 1.2], atol=1e-12)
    np.testing.assert_allclose(b.to_anchor(b.to_site([0.3, -2.0, 0.1])), [0.3, -2.0, 0.1], atol=1e-12)
    assert s.separations_m()[0, 1] == pytest.approx(3.0)
    check_site_frequencies(s, _radar256())


ids = st.from_regex(r"[A-Za-z][A-Za-z0-9_-]{0,8}", fullmatch=True)


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 4), seed=st.integers(0, 2**16), heading=st.none() | st.floats(-360, 360))
def test_document_round_trip(n, seed, heading):
    rng = np.random.default_rng(seed)
    doc = {"version": 1, "site_frame": "f", "heading_deg": heading, "anchors": [
        {"id": f"a{i}", "f_h_hz": 1000.0 * (10 + 2 * i), "f_v_hz": 1000.0 * (11 + 2 * i),
         "position_m": [float(v) for v in rng.uniform(-20, 20, 3) + [30 * i, 0, 0]],
         "yaw_deg": float(rng.uniform(-180, 180)), "sigma": {"position_m": float(rng.uniform(0, 0.1)),
                                                               "yaw_deg": float(rng.uniform(0, 2))}}
        for i in range(n)]}
    s = site_from_document(doc)
    again = site_from_document(yaml.safe_load(yaml.safe_dump(site_document(s))))
    for a, b in zip(s.anchors, again.anchors):
        assert (a.id, a.f_h_hz, a.f_v_hz, a.source) == (b.id, b.f_h_hz, b.f_v_hz, b.source)
        np.testing.assert_allclose(a.position_m, b.position_m)
        np.testing.assert_allclose(a.R_site_from_anchor, b.R_site_from_anchor, atol=1e-12)
    assert again.heading_deg == s.heading_deg


def test_rotation_matrix_gives_the_yaw_and_refuses_what_is_not_a_level_rotation():
    d = copy.deepcopy(GOOD)
    del d["anchors"][1]["yaw_deg"]
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    d["anchors"][1]["R_site_from_anchor"] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    assert site_from_document(d).anchor("B").yaw_deg == pytest.approx(30.0)
    d["anchors"][1]["R_site_from_anchor"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    with pytest.raises(SiteError, match=r"anchor B\.R_site_from_anchor: is not a rotation"):
        site_from_document(d)
    t = math.radians(5)
    d["anchors"][1]["R_site_from_anchor"] = [[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]]
    with pytest.raises(SiteError, match=r"anchor B\.R_site_from_anchor: tilts the anchor's z axis 5\.0°"):
        site_from_document(d)


def _with(path, value):
    d = copy.deepcopy(GOOD)
    obj = d
    for k in path[:-1]:
        obj = obj[k]
    if value is KeyError:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value
    return d


@pytest.mark.parametrize("path, value, message", [
    (("version",), 2, "version: unsupported version 2"),
    (("anchors",), [], "anchors: missing or not a non-empty list"),
    (("bogus",), 1, "bogus: unknown field"),
    (("heading_deg",), float("nan"), "heading_deg: must be finite"),
    (("anchors", 1, "id"), "A", r"anchor A.id: duplicate: anchors\[0\] has the same id"),
    (("anchors", 1, "id"), "a b", r"anchors\[1\]\.id: must be a short name"),
    (("anchors", 1, "f_h_hz"), 50000, "anchor B.f_h_hz: 50000 Hz is already used by anchor A f_h_hz"),
    (("anchors", 0, "f_v_hz"), 50000, "anchor A.f_v_hz: 50000 Hz is already used by anchor A f_h_hz"),
    (("anchors", 0, "f_h_hz"), -5, "anchor A.f_h_hz: must be > 0"),
    (("anchors", 0, "f_h_hz"), KeyError, "anchor A.f_h_hz: missing"),
    (("anchors", 0, "position_m"), [0, 0], r"anchor A.position_m: must be a list of 3 numbers"),
    (("anchors", 1, "position_m"), [0.05, 0, 1.2], "anchor B.position_m: 0.050 m from anchor A"),
    (("anchors", 0, "R_site_from_anchor"), [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
     "anchor A.yaw_deg: give exactly one of yaw_deg and R_site_from_anchor"),
    (("anchors", 0, "sigma"), KeyError, "anchor A.sigma: missing"),
    (("anchors", 0, "sigma", "yaw_deg"), -1, "anchor A.sigma.yaw_deg: must be ≥ 0"),
    (("anchors", 0, "source"), "guessed", "anchor A.source: must be one of surveyed, solved"),
    (("anchors", 0, "colour"), "red", "anchor A.colour: unknown field"),
])
def test_refusals_name_the_anchor_and_field(path, value, message):
    with pytest.raises(SiteError, match=message):
        site_from_document(_with(path, value), "site.yaml")


def test_yaml_numbers_as_a_person_writes_them(tmp_path):
    # YAML 1.1 reads 5.0e4 (no sign after the e) as a string; the site file is read as a person means it
    from mifly.cli.site import load_site

    text = yaml.safe_dump(GOOD).replace("50000", "5.0e4")
    assert isinstance(yaml.safe_load(text)["anchors"][0]["f_h_hz"], str)
    path = tmp_path / "site.yaml"
    path.write_text(text)
    assert load_site(str(path), check_frequencies=False).anchor("A").f_h_hz == 50000.0
    with pytest.raises(SiteError, match="anchor A.f_h_hz: must be a number, got '5.0e4'"):
        site_from_document(yaml.safe_load(text))  # the record itself takes numbers only


def test_colliding_and_unresolvable_frequencies_are_named():
    s = site_from_document(_with(("anchors", 1, "f_h_hz"), 52000))
    with pytest.raises(SiteError, match=r"anchor [AB]\.f_h_hz: .*(anchor [AB] H)"):
        check_site_frequencies(s, _radar256())
    # 200 kHz is beyond the power-on chirp's fs/2 (64 samples per chirp)
    with pytest.raises(SiteError, match=r"anchor A\.f_v_hz: V modulation 200\.0 kHz must be within 0…fs/2"):
        check_site_frequencies(site_from_document(copy.deepcopy(GOOD)))


def _write(tmp_path, doc, name="site.yaml"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc), encoding="utf-8")
    return str(p)


def _run(capsys, args):
    with pytest.raises(SystemExit) as e:
        main(args)
    out, err = capsys.readouterr()
    return e.value.code, out, err


def test_cli_show_and_check(tmp_path, capsys):
    path = _write(tmp_path, GOOD)
    code, out, err = _run(capsys, ["site", "show", path, "--json"])
    assert code == 0, err
    j = json.loads(out)
    assert [a["id"] for a in j["anchors"]] == ["A", "B"] and j["anchors"][0]["nearest"] == {"id": "B",
                                                                                              "distance_m": 3.0}
    code, out, err = _run(capsys, ["site", "show", path])
    assert code == 0 and out.startswith("site frame: corridor") and "nearest A at 3.00 m" in out
    code, out, err = _run(capsys, ["site", "check", path, "--samples", "256", "--json"])
    assert code == 0 and json.loads(out) == {"ok": True, "anchors": 2, "max_range_m": 5.0,
                                             "samples_per_chirp": 256, "ids": ["A", "B"]}
    code, out, err = _run(capsys, ["site", "check", path])
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith(f"mifly: error: {path}: anchor A.f_v_hz: V modulation")


@pytest.mark.parametrize("text, message", [
    ("", "the file is empty"), ("version: 1\nanchors: [\n", "not valid YAML at line"),
    ("- 1\n- 2\n", "not a site file"), (b"\xff\xfe\x00", "not UTF-8"),
])
def test_cli_bad_files_one_line(tmp_path, capsys, text, message):
    p = tmp_path / "bad.yaml"
    (p.write_bytes if isinstance(text, bytes) else p.write_text)(text)
    code, out, err = _run(capsys, ["site", "check", str(p)])
    assert code == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err
    code, out, err = _run(capsys, ["site", "show", str(tmp_path / "missing.yaml")])
    assert code == 2 and "cannot read site file" in err


def test_site_record_is_immutable_in_shape():
    s = site_from_document(copy.deepcopy(GOOD))
    assert isinstance(s, Site) and isinstance(s.anchors, tuple)
