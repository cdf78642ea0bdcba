"""`mifly demo --site NAME`: a flight through a site scenario, availability and error per metre flown and which
anchors contributed, as text and JSON (short flights here; the full corridor is `mifly demo --site corridor`)."""
from __future__ import annotations

import json

import pytest

import mifly.offline.site_demo as site_demo


@pytest.fixture
def short(monkeypatch):
    real = site_demo.run_site_demo

    def run(name, **kw):
        return real(name, **{**kw, "frame_interval_s": 0.25, "duration_s": 6.0})

    monkeypatch.setattr(site_demo, "run_site_demo", run)


def _run(args, capsys):
    from mifly.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(args)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_demo_site_json_bins_availability_error_and_anchors(short, capsys):
    code, out, err = _run(["demo", "--site", "corridor", "--json", "--seed", "1"], capsys)
    assert code == 0, err
    j = json.loads(out)
    assert j["scenario"] == "corridor" and j["anchors"] == ["A0", "A1", "A2", "A3"] and j["pairs"] == 24
    assert j["bins"] and all(b["to_m"] - b["from_m"] == 1.0 for b in j["bins"])
    assert sum(b["pairs"] for b in j["bins"]) == j["pairs"]
    posed = [b for b in j["bins"] if b["p50_m"] is not None]
    assert posed and all(b["availability"] > 0 and sum(b["anchors"].values()) > 0 for b in posed)
    assert j["poses"] == sum(j["by_anchors"].values()) and 0 < j["availability"] <= 1
    assert j["p50_m"] is not None and j["p50_m"] < 0.5  # the first metres: in front of A0, 3 m out


def test_demo_site_text_table(short, capsys):
    code, out, err = _run(["demo", "--site", "docking_pads"], capsys)
    assert code == 0, err
    assert "Availability and 3D error per metre flown" in out and "fused from" in out and "poses by anchor set" in out


def test_demo_site_unknown_scenario(capsys):
    code, _, err = _run(["demo", "--site", "hangar"], capsys)
    assert code == 2 and "hangar" in err and err.count("\n") == 1
