"""The calibration file: round trip, and every bad file → one CalibrationFileError naming the field."""
import numpy as np
import pytest
import yaml
from hypothesis import given, settings, strategies as st

from calibration.file import (CalibrationFileError, load_calibration, load_calibration_file, save_calibration)
from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.frames import euler_to_matrix, rot_y


def _cal(seed=0, heading=12.5):
    rng = np.random.default_rng(seed)
    radars = {}
    for n, R0 in (("H", np.eye(3)), ("V", rot_y(-np.pi / 2))):
        radars[n] = RadarCalibration(rx_phase_offset_rad=float(rng.uniform(-3, 3)),
                                     range_bias_m=float(rng.uniform(-0.3, 0.3)),
                                     R_body_from_radar=R0 @ euler_to_matrix(*rng.uniform(-0.2, 0.2, 3)),
                                     lever_arm_m=rng.uniform(-0.05, 0.05, 3), latency_s=float(rng.uniform(0, 0.01)))
    return Calibration(radars=radars, imu_time_offset_s=float(rng.uniform(-0.05, 0.05)), heading_deg=heading)


def _same(a: Calibration, b: Calibration):
    assert a.imu_time_offset_s == b.imu_time_offset_s
    assert a.heading_deg == b.heading_deg
    for n in ("H", "V"):
        ra, rb = a.radars[n], b.radars[n]
        assert ra.rx_phase_offset_rad == rb.rx_phase_offset_rad
        assert ra.range_bias_m == rb.range_bias_m
        assert ra.latency_s == rb.latency_s
        assert np.array_equal(ra.R_body_from_radar, rb.R_body_from_radar)
        assert np.array_equal(ra.lever_arm_m, rb.lever_arm_m)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), heading=st.one_of(st.none(), st.floats(-359.9, 359.9)))
def test_round_trip_is_exact(tmp_path_factory, seed, heading):
    path = tmp_path_factory.mktemp("cal") / "cal.yaml"
    cal = _cal(seed, heading)
    sigma = {"H.rx_phase_offset_rad": 0.01, "V.R_body_from_radar": 0.05, "heading_deg": 0.2}
    save_calibration(path, cal, sigma=sigma, provenance={"recordings": ["a.mcap"], "residuals": {"H.range_rms_m": 0.001}})
    f = load_calibration_file(path)
    _same(f.calibration, cal)
    assert f.sigma == sigma
    assert f.provenance["recordings"] == ["a.mcap"]
    assert f.provenance["tool_version"]
    assert "date" in f.provenance
    _same(load_calibration(path), cal)


def test_file_is_versioned_yaml(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(path, Calibration.identity())
    doc = yaml.safe_load(path.read_text())
    assert doc["version"] == 1
    assert doc["heading_deg"] is None
    assert set(doc["radars"]) == {"H", "V"}


def _write(tmp_path, doc):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(doc) if not isinstance(doc, str) else doc)
    return path


def _good_doc(tmp_path):
    path = tmp_path / "good.yaml"
    save_calibration(path, _cal())
    return yaml.safe_load(path.read_text())


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("version"), "version"),
    (lambda d: d.update(version=2), "version"),
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d["radars"].pop("V"), "radars.V"),
    (lambda d: d["radars"]["H"].update(range_bias_m="12 cm"), "radars.H.range_bias_m"),
    (lambda d: d["radars"]["H"].update(range_bias_m=float("nan")), "radars.H.range_bias_m"),
    (lambda d: d["radars"]["V"].update(rx_phase_offset_rad=4.0), "radars.V.rx_phase_offset_rad"),
    (lambda d: d["radars"]["V"].update(R_body_from_radar=[[1, 0, 0], [0, 1, 0]]), "radars.V.R_body_from_radar"),
    (lambda d: d["radars"]["V"].update(R_body_from_radar=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]),
     "radars.V.R_body_from_radar"),
    (lambda d: d["radars"]["H"].update(lever_arm_m=[0, 0]), "radars.H.lever_arm_m"),
    (lambda d: d["radars"]["H"].pop("lever_arm_m"), "radars.H.lever_arm_m"),
    (lambda d: d["radars"]["H"].update(latency_s=5.0), "radars.H.latency_s"),
    (lambda d: d["radars"]["H"].update(tilt=1), "radars.H.tilt"),
    (lambda d: d.update(imu_time_offset_s=[1]), "imu_time_offset_s"),
    (lambda d: d.pop("imu_time_offset_s"), "imu_time_offset_s"),
    (lambda d: d.update(heading_deg=720.0), "heading_deg"),
    (lambda d: d.update(sigma={"H.bogus": 1.0}), "sigma.H.bogus"),
    (lambda d: d.update(sigma={"heading_deg": -1.0}), "sigma.heading_deg"),
    (lambda d: d.update(provenance={"recordings": "a.mcap"}), "provenance.recordings"),
])
def test_bad_file_names_the_field(tmp_path, mutate, field):
    doc = _good_doc(tmp_path)
    mutate(doc)
    with pytest.raises(CalibrationFileError) as exc:
        load_calibration(_write(tmp_path, doc))
    msg = str(exc.value)
    assert f": {field}:" in msg, msg
    assert "bad.yaml" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("text", ["", "just a string", "[1, 2]", "radars: {H: [", "version: 1\n"])
def test_not_a_calibration_file(tmp_path, text):
    with pytest.raises(CalibrationFileError):
        load_calibration(_write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(CalibrationFileError, match="cannot read"):
        load_calibration(tmp_path / "nope.yaml")


def test_mifly_run_reads_the_file(tmp_path):
    """``mifly run``, ``localize`` and ``rehearse`` load calibrations through calibration.file."""
    from mifly.cli.run import load_calibration_file

    path = tmp_path / "cal.yaml"
    cal = _cal(3, 200.0)
    save_calibration(path, cal)
    _same(load_calibration_file(str(path)), cal)
    bad = tmp_path / "bad.yaml"
    bad.write_text("version: 1\nradars: {H: {}, V: {}}\nimu_time_offset_s: 0\n")
    with pytest.raises(CalibrationFileError, match="radars.H"):
        load_calibration_file(str(bad))


@settings(max_examples=30, deadline=None)
@given(x=st.floats(-9.99, 9.99, allow_nan=False), form=st.sampled_from(["{:.3e}", "{:.2E}", "{:e}", "{:.1e}"]))
def test_numbers_written_in_exponent_form_are_numbers(tmp_path_factory, x, form):
    """YAML 1.1 (PyYAML) reads `1.0e9` and `1e-3` as text; a person means a number."""
    path = tmp_path_factory.mktemp("cal") / "cal.yaml"
    save_calibration(path, _cal())
    text = path.read_text()
    written = form.format(x).replace("e+", "e").replace("E+", "E")   # no sign in the exponent: YAML 1.1 text
    doc = yaml.safe_load(text)
    doc["radars"]["H"]["range_bias_m"] = "@@"
    path.write_text(yaml.safe_dump(doc).replace("'@@'", written))
    assert load_calibration(path).radars["H"].range_bias_m == float(written)


def test_an_exponent_out_of_range_says_why(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(path, _cal())
    doc = yaml.safe_load(path.read_text())
    doc["radars"]["H"]["range_bias_m"] = "@@"
    path.write_text(yaml.safe_dump(doc).replace("'@@'", "1.0e9"))
    with pytest.raises(CalibrationFileError, match=r"radars\.H\.range_bias_m: must be <= 10\.0, got 1000000000\.0"):
        load_calibration(path)
    path.write_text(yaml.safe_dump(doc).replace("'@@'", "'1,5'"))
    with pytest.raises(CalibrationFileError, match=r"range_bias_m: must be a number, got the text '1,5'"):
        load_calibration(path)


def test_save_never_renames_over_a_device_or_directory(tmp_path):
    (tmp_path / "d").mkdir()
    with pytest.raises(ValueError, match="not a regular file"):
        save_calibration(tmp_path / "d", _cal())
    with pytest.raises(ValueError, match="not a regular file"):
        save_calibration("/dev/null", _cal())
    assert (tmp_path / "d").is_dir() and not list(tmp_path.glob(".mifly-*"))


def test_check_with_too_few_observations_names_the_station():
    """`calibrate check` on a recording cut short used to end in 'math domain error'."""
    from calibration.data import AttitudeSeries, BenchStep, RadarSeries
    from calibration.solve import check_calibration

    one = RadarSeries(np.zeros(1), np.ones(1), np.zeros(1), np.full(1, 1e-6), np.full(1, 1e-4), 1.0)
    att = AttitudeSeries(t_s=np.arange(3) * 0.01, t_host_s=np.arange(3) * 0.01,
                         R_body_enu=np.repeat(np.eye(3)[None], 3, axis=0))
    step = BenchStep(name="trunc.mcap", radars={"H": one, "V": one}, attitude=att, tape_distance_m=2.0, on_axis=True)
    with pytest.raises(ValueError, match=r"trunc\.mcap: radar H saw the anchor in only 1 frames .*cut short"):
        check_calibration(Calibration.identity(), [step])


def test_a_cut_station_recording_is_named_with_a_warning(tmp_path, capsys):
    from mifly.cli.calibrate import _warn_damage
    from test_recording_cli import write_flight

    rec = write_flight(tmp_path / "station.mcap", n=4)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[:rec.stat().st_size // 2])
    _warn_damage(rec)
    assert capsys.readouterr().err == ""
    _warn_damage(cut)
    err = capsys.readouterr().err
    assert err.startswith(f"mifly: warning: {cut}: not closed: cut at byte ") and "intact frames are used" in err
