"""`mifly rehearse --site NAME`: both emulated boards synthesize every anchor of a simulated site (256 samples per
chirp), `run --site`'s path localizes over all of them, and the emulated flight controller scores the site-frame
poses against the site-frame truth; `mifly localize` on the recording rebuilds the same poses."""
import json
import subprocess
import sys

import numpy as np
import pytest

from mifly.field.rehearsal import SITE_SAMPLES_PER_CHIRP, site_flight_for
from tests.test_cli_radar import assert_one_line_error, run


#: the site localizer's settings the rehearsal flies with (more permissive than the defaults, so the flight's
#: figures hold): the run reports them, the recording keeps them, `localize` rebuilds the poses with them
SITE_OPTIONS = ["--site-consistency-p", "0.9999", "--site-confirm-within-s", "1", "--site-evidence-memory-s", "20"]
SITE_SETTINGS = {"consistency_p": 0.9999, "confirm_within_s": 1.0, "evidence_memory_s": 20.0}


@pytest.fixture(scope="module")
def site_run(tmp_path_factory):
    rec = tmp_path_factory.mktemp("site") / "pads.mcap"
    proc = subprocess.run([sys.executable, "-c", "from mifly.cli.main import main; main()", "rehearse", "--site",
                           "docking_pads", "--seconds", "5", "--frame-interval-ms", "200", "--record", str(rec),
                           "--json"] + SITE_OPTIONS, capture_output=True, text=True, timeout=180)
    return proc, rec


def test_a_site_rehearsal_hands_off_between_anchors_in_the_site_frame(site_run):
    proc, rec = site_run
    assert proc.returncode in (0, 12), proc.stderr  # 12: a loaded machine fell behind (printed after the summary)
    out = json.loads(proc.stdout)
    assert out["stale_sent"] == 0 and out["sent"] >= 10
    sets = out["site"]["fixes_by_anchors"]
    anchors = {a for k in sets for a in k.split("+")}
    assert len(anchors) >= 2 and sum(sets.values()) == out["fixes"]  # the flight passed from one pad to the next
    # the flight controller's truth is the site frame's: a pose in another frame would be metres off
    assert out["errors"]["3d"]["p50"] < 0.05
    from mifly.core.site_settings import SiteSettings
    from mifly.flight_recording import FlightRecordingReader

    expected = dict(SiteSettings().to_json(), **SITE_SETTINGS)
    assert out["site"]["settings"] == expected and out["site"]["confirm_within_derived"] is False
    assert FlightRecordingReader(str(rec)).metadata()["site_localizer"] == expected


def test_localize_on_the_site_recording_rebuilds_the_live_poses(site_run, capsys):
    proc, rec = site_run
    code, out, err = run(["localize", str(rec), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    live_fixes = json.loads(proc.stdout)["fixes"]
    # the settings the flight recorded, not the defaults (the poses below are the live ones only so)
    assert d["site"]["settings_from"] == "recording" and d["site"]["overridden"] == []
    assert d["site"]["settings"] == json.loads(proc.stdout)["site"]["settings"]
    from mifly.flight_recording import FlightRecordingReader

    command = FlightRecordingReader(str(rec)).metadata()["command"]  # the command flown, its site options too
    assert command[:2] == ["mifly", "rehearse"] and " ".join(SITE_OPTIONS) in " ".join(command)
    if "live" not in d:  # only when the live run made a different number of fixes
        assert d["fixes"] == live_fixes
        return
    live = d["live"]
    assert live["lost_fixes"] == 0 and live["fixes"] == live_fixes
    assert d["fixes"] == live["fixes"] + live["skipped_fixed"]  # what the live run skipped as late fixes here


def test_the_site_flight_is_deterministic_and_configured_for_the_site():
    a = site_flight_for("docking_pads", 3, 5.0)
    b = site_flight_for("docking_pads", 3, 5.0)
    assert a[0].radar.samples_per_chirp == SITE_SAMPLES_PER_CHIRP
    t = np.linspace(-1.0, 10.0, 23)
    assert np.array_equal(a[2].pose(t)[0], b[2].pose(t)[0])
    assert [x.id for x in a[4].anchors] == [x.id for x in b[4].anchors]
    assert a[2].duration_s >= 10.0  # stretched to the flight plus 5 s where the scenario's own is shorter


@pytest.mark.parametrize("extra, why", [
    (["--method", "ekf"], "--site and --method ekf"),
    (["--unplug-at", "1"], "--site and --unplug-at"),
    (["--site", "hangar"], "Invalid value for '--site'"),
])
def test_site_rehearsal_refusals_are_one_line(capsys, extra, why):
    argv = ["rehearse", "--seconds", "2"] + (["--site", "corridor"] if extra[0] != "--site" else []) + extra
    code, out, err = run(argv, capsys)
    assert_one_line_error(code, out, err, why, expected_code=2)
