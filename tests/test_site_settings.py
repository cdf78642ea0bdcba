"""The site localizer's settings (mifly.core.site_settings): one record with the localizer's own checks, the
``--site-*`` options of run / rehearse / localize (validated, one line on refusal), the recording keeps them and
``mifly localize`` rebuilds the localizer with them, the options overriding; old recordings (none recorded) get the
defaults they flew with."""
from __future__ import annotations

import json

import pytest

from mifly.core.site import site_document
from mifly.core.site_localizer import SiteLocalizer
from mifly.core.site_settings import SiteSettings
from mifly.sim.site_flight import corridor_site
from radar_hal.config import ChirpConfig
from tests.test_cli_radar import assert_one_line_error, run

R256 = ChirpConfig().with_(samples_per_chirp=256)


def test_settings_round_trip_and_the_localizer_keeps_what_it_was_given():
    s = SiteSettings(consistency_p=0.9999, fuse_min_margin=3.0, confirm_within_s=0.8, bias_allowance_m=0.1,
                     evidence_memory_s=60.0, track_speed_m_s=3.0)
    assert SiteSettings.from_json(json.loads(json.dumps(s.to_json()))) == s
    assert SiteSettings.from_json(None) == SiteSettings()
    # a later version's field is ignored, a missing one is its default (the value such a flight flew with)
    assert SiteSettings.from_json({"fuse_min_margin": 3.0, "future_knob": 1}) == SiteSettings(fuse_min_margin=3.0)
    assert SiteSettings.from_json({"evidence_min_pairs": 7.0}).evidence_min_pairs == 7
    loc = SiteLocalizer.with_settings({"H": R256, "V": R256}, corridor_site(3, 3.0), settings=s)
    assert loc.settings == s and loc.fuse_min_margin == 3.0 and loc.confirm_within_s == 0.8
    assert loc.consistency_p == 0.9999 and loc.track_speed_m_s == 3.0 and loc.bias_allowance_m == 0.1
    assert SiteLocalizer({"H": R256, "V": R256}, corridor_site(3, 3.0)).settings == SiteSettings()
    # the derived take-over window: the closest two anchors over the top speed, at most the track's memory
    assert SiteSettings().confirm_within_for(corridor_site(3, 3.0)) == 1.5
    assert SiteSettings(track_speed_m_s=4.0).confirm_within_for(corridor_site(2, 5.0)) == 1.25
    assert SiteSettings().confirm_within_for(corridor_site(1)) == 5.0


@pytest.mark.parametrize("field, value", [("consistency_p", 0.95), ("fuse_min_margin", 0.5),
                                          ("confirm_within_s", -1.0), ("bias_allowance_m", 2.0),
                                          ("evidence_memory_s", float("nan")), ("track_speed_m_s", 0.0),
                                          ("evidence_min_pairs", 2.5), ("memory_s", 10.0)])
def test_a_bad_setting_is_refused_by_name(field, value):
    with pytest.raises(ValueError, match="confirm_within_s must be at most memory_s"):
        SiteSettings(memory_s=1.0, confirm_within_s=1.5).validate()
    with pytest.raises(ValueError, match=field):
        SiteSettings(**{field: value}).validate()
    with pytest.raises(ValueError, match=f"rec: {field}"):
        SiteSettings.from_json({field: value}, "rec")
    with pytest.raises(ValueError, match=field):
        SiteLocalizer({"H": R256, "V": R256}, corridor_site(2, 3.0), **{field: value})


def _site_recording(path, site_localizer="absent", site=True):
    """A flight recording's settings without frames (what `localize` reads to build its localizer)."""
    from mifly.flight_recording import FlightRecordingWriter
    from mifly.flight_recording.writer import radar_config_from_chirp

    settings = {"calibration": None, "localizer": {}, "command": ["test"]}
    if site:
        settings.update(f_mod_hz=None, site=site_document(corridor_site(3, 3.0)))
    else:
        settings.update(f_mod_hz={"H": 40000.0, "V": 65000.0})
    if site_localizer != "absent":
        settings["site_localizer"] = site_localizer
    with FlightRecordingWriter(str(path), radars={n: dict(radar_config_from_chirp(R256), frame_interval_s=0.1)
                                                  for n in "HV"}, settings=settings, fsync_interval_s=None):
        pass
    return str(path)


def test_localize_builds_the_recorded_settings_and_the_options_override_them(tmp_path, capsys):
    from mifly.cli.localize import open_recording

    recorded = SiteSettings(fuse_min_margin=3.0, confirm_within_s=0.8).to_json()
    rec = _site_recording(tmp_path / "site.mcap", recorded)
    assert open_recording(rec)[3].settings == SiteSettings(fuse_min_margin=3.0, confirm_within_s=0.8)
    over = open_recording(rec, None, {"fuse_min_margin": 2.5, "bias_allowance_m": None})[3].settings
    assert over == SiteSettings(fuse_min_margin=2.5, confirm_within_s=0.8)
    code, out, err = run(["localize", rec, "--json", "--site-bias-allowance-m", "0.08"], capsys)
    assert code == 0, err
    site = json.loads(out)["site"]
    assert site["settings_from"] == "recording" and site["overridden"] == ["--site-bias-allowance-m"]
    assert site["settings"] == dict(recorded, bias_allowance_m=0.08) and not site["confirm_within_derived"]
    assert site["fixes_by_anchors"] == {}
    # the three settings with options of their own since: set over the recorded ones, an integer kept an integer
    code, out, err = run(["localize", rec, "--json", "--site-memory-s", "3", "--site-scatter-window-s", "0",
                          "--site-evidence-min-pairs", "9"], capsys)
    assert code == 0, err
    site = json.loads(out)["site"]
    assert site["overridden"] == ["--site-memory-s", "--site-scatter-window-s", "--site-evidence-min-pairs"]
    assert site["settings"] == dict(recorded, memory_s=3.0, scatter_window_s=0.0, evidence_min_pairs=9)
    # the recorded take-over window (0.8 s) above a shorter track memory: refused, naming both options
    code, out, err = run(["localize", rec, "--site-memory-s", "0.5"], capsys)
    assert_one_line_error(code, out, err, "Invalid value for '--site-confirm-within-s': 0.8 s is above the track's "
                                          "memory (0.5 s, --site-memory-s)", expected_code=2)
    # a recording made before the settings were recorded flew with the defaults
    old = _site_recording(tmp_path / "old.mcap")
    code, out, err = run(["localize", old, "--json"], capsys)
    assert code == 0, err
    site = json.loads(out)["site"]
    assert site["settings_from"] == "defaults" and site["confirm_within_derived"]
    assert site["settings"] == dict(SiteSettings().to_json(), confirm_within_s=1.5)


def test_localize_refuses_site_options_that_cannot_apply(tmp_path, capsys):
    single = _site_recording(tmp_path / "one.mcap", site=False)
    code, out, err = run(["localize", single, "--site-fuse-margin", "3"], capsys)
    assert_one_line_error(code, out, err, "--site-fuse-margin: ", expected_code=2)
    assert "flown with one anchor" in err
    bad = _site_recording(tmp_path / "bad.mcap", {"fuse_min_margin": "lots"})
    code, out, err = run(["localize", bad], capsys)
    assert_one_line_error(code, out, err, "the site localizer's recorded settings: fuse_min_margin", expected_code=9)
    code, out, err = run(["localize", bad, "--method", "ekf", "--site-consistency-p", "0.99"], capsys)
    assert_one_line_error(code, out, err, "--site-consistency-p sets the site localizer", expected_code=2)


@pytest.mark.parametrize("argv, why", [
    (["--site-fuse-margin", "0.5"], "Invalid value for '--site-fuse-margin'"),
    (["--site-consistency-p", "0.95"], "Invalid value for '--site-consistency-p'"),
    (["--site-confirm-within-s", "6"], "Invalid value for '--site-confirm-within-s'"),
    (["--site-bias-allowance-m", "nan"], "Invalid value for '--site-bias-allowance-m'"),
    (["--site-evidence-memory-s", "0.5"], "Invalid value for '--site-evidence-memory-s'"),
    (["--site-max-speed-m-s", "0"], "Invalid value for '--site-max-speed-m-s'"),
    (["--site-memory-s", "10"], "Invalid value for '--site-memory-s'"),
    (["--site-scatter-window-s", "-1"], "Invalid value for '--site-scatter-window-s'"),
    (["--site-evidence-min-pairs", "0"], "Invalid value for '--site-evidence-min-pairs'"),
    (["--site-evidence-min-pairs", "2.5"], "Invalid value for '--site-evidence-min-pairs'"),
    (["--site-memory-s", "2", "--site-confirm-within-s", "3"],
     "Invalid value for '--site-confirm-within-s': 3 s is above the track's memory (2 s, --site-memory-s)"),
])
def test_run_and_rehearse_refuse_a_bad_site_setting_in_one_line(tmp_path, capsys, argv, why):
    import yaml

    site_file = tmp_path / "site.yaml"
    site_file.write_text(yaml.safe_dump(site_document(corridor_site(2, 3.0))))
    base = ["run", "--radar-h", str(tmp_path / "h"), "--radar-v", str(tmp_path / "v"), "--mavlink",
            "udpin:127.0.0.1:0", "--site", str(site_file)]
    for cmd in (base, ["rehearse", "--site", "corridor", "--seconds", "2"]):
        code, out, err = run(cmd + argv, capsys)
        assert_one_line_error(code, out, err, why, expected_code=2)


def test_a_site_setting_without_a_site_is_refused(tmp_path, capsys):
    code, out, err = run(["run", "--radar-h", str(tmp_path / "h"), "--radar-v", str(tmp_path / "v"), "--mavlink",
                          "udpin:127.0.0.1:0", "--anchor-h-hz", "40000", "--anchor-v-hz", "65000",
                          "--anchor-heading-deg", "0", "--site-fuse-margin", "3"], capsys)
    assert_one_line_error(code, out, err, "--site-fuse-margin sets the site localizer: it needs --site",
                          expected_code=2)
    code, out, err = run(["rehearse", "--seconds", "2", "--site-max-speed-m-s", "3"], capsys)
    assert_one_line_error(code, out, err, "--site-max-speed-m-s sets the site localizer: it needs --site NAME",
                          expected_code=2)
