"""Motion-capture files: Motive CSV 1.2x and TUM — parsing, write→parse round trips, malformed input."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.offline.eval.mocap import (MocapFormatError, MotiveTake, format_motive_csv, format_tum, parse_motive_csv,
                              parse_tum, read_mocap, sniff_format)
from mifly.offline.eval.poses import PosesFormatError, load_poses, write_poses
from mifly.core.frames import euler_to_matrix, matrix_to_quat

# A Motive 2.x export written by hand the way Motive lays it out (two rigid bodies, Mean Marker Error columns, a
# rigid-body marker and a loose marker, one frame with the drone lost, millimetres).
MOTIVE_SAMPLE = """\
Format Version,1.23,Take Name,Take 2026-12-15 09.58.01 AM,Capture Frame Rate,120.000000,Export Frame Rate,120.000000,\
Capture Start Time,2026-12-15 09.58.01.311 AM,Total Frames in Take,4,Total Exported Frames,4,Rotation Type,Quaternion,\
Length Units,Millimeters,Coordinate Space,Global

,Type,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body Marker,\
Rigid Body Marker,Rigid Body Marker,Rigid Body Marker,Rigid Body,Rigid Body,Rigid Body,Rigid Body,Rigid Body,\
Rigid Body,Rigid Body,Rigid Body,Marker,Marker,Marker
,Name,drone,drone,drone,drone,drone,drone,drone,drone,drone:Marker1,drone:Marker1,drone:Marker1,drone:Marker1,\
wand,wand,wand,wand,wand,wand,wand,wand,Unlabeled 1000,Unlabeled 1000,Unlabeled 1000
,ID,1,1,1,1,1,1,1,1,1:1,1:1,1:1,1:1,2,2,2,2,2,2,2,2,1000,1000,1000
,,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,Position,Position,Position,\
Marker Quality,Rotation,Rotation,Rotation,Rotation,Position,Position,Position,Mean Marker Error,Position,Position,\
Position
Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,X,Y,Z,,X,Y,Z,W,X,Y,Z,,X,Y,Z
0,0.000000,0.000000,0.000000,0.000000,1.000000,100.000000,1500.000000,-2000.000000,0.120000,101.0,1510.0,-2000.0,1.0,\
0,0,0,1,5,6,7,0.1,1,2,3
1,0.008333,0.000000,0.707107,0.000000,0.707107,101.000000,1501.000000,-2001.000000,0.110000,101.0,1510.0,-2000.0,1.0,\
0,0,0,1,5,6,7,0.1,,,
2,0.016667,,,,,,,,,,,,,0,0,0,1,5,6,7,0.1,1,2,3
3,0.025000,0.000000,0.000000,0.000000,1.000000,103.000000,1503.000000,-2003.000000,0.130000,101.0,1510.0,-2000.0,1.0,\
0,0,0,1,5,6,7,0.1,1,2,3
"""


def test_motive_sample_parses_the_chosen_rigid_body():
    tr = parse_motive_csv(MOTIVE_SAMPLE, "drone")
    assert tr.name == "drone" and tr.frame_rate_hz == 120.0
    np.testing.assert_allclose(tr.t_s, [0.0, 0.008333, 0.025])  # frame 2 lost: skipped, not zeros
    assert tr.missing == 1
    np.testing.assert_allclose(tr.position_m[0], [0.1, 1.5, -2.0])  # millimetres → metres
    np.testing.assert_allclose(tr.quat_wxyz[1], [np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0], atol=1e-6)  # XYZW → wxyz
    wand = parse_motive_csv(MOTIVE_SAMPLE, "wand")
    assert len(wand) == 4 and np.allclose(wand.position_m, [0.005, 0.006, 0.007])


def test_motive_several_bodies_need_a_name():
    with pytest.raises(MocapFormatError, match="2 rigid bodies .*drone, wand.*--rigid-body"):
        parse_motive_csv(MOTIVE_SAMPLE)
    with pytest.raises(MocapFormatError, match="no rigid body named 'uav'.*drone, wand"):
        parse_motive_csv(MOTIVE_SAMPLE, "uav")


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace("Rotation Type,Quaternion", "Rotation Type,XYZ"), "line 1: Rotation Type is 'XYZ'"),
    (lambda s: s.replace("Length Units,Millimeters", "Length Units,Furlongs"), "line 1: Length Units 'Furlongs'"),
    (lambda s: s.replace(",Length Units,Millimeters", ""), "no 'Length Units'"),
    (lambda s: s.replace("Format Version,1.23", "Format Version,2.5"), "Format Version 2.5 is not supported"),
    (lambda s: s.replace("Coordinate Space,Global", "Coordinate Space,Local"), "Global"),
    (lambda s: s.replace("101.000000,1501.000000", "101.000000,15o1.000000"),
     r"line 9: Position Y of 'drone': '15o1.000000' is not a number"),
    (lambda s: s.replace("3,0.025000", "3,0.001000"), "line 11: Time .* does not increase"),
    (lambda s: s.replace("0.707107,0.000000,0.707107", "0.5,0.000000,0.5"), "line 9: rotation quaternion .* norm"),
    (lambda s: s.replace("Frame,Time (Seconds)", "Frame,Zeit"), "line 7: the second column must be 'Time"),
    (lambda s: s.replace(",Type,", ",Kind,"), "no 'Type' header row"),
    (lambda s: s.replace("2,0.016667", "2,abc"), r"line 10: Time \(Seconds\): 'abc'"),
])
def test_motive_malformed_names_line_and_field(edit, match):
    with pytest.raises(MocapFormatError, match=match):
        parse_motive_csv(edit(MOTIVE_SAMPLE), "drone", source="take.csv")


def test_motive_no_rigid_body_and_not_motive():
    no_rb = MOTIVE_SAMPLE.replace("Rigid Body", "Skeleton")
    with pytest.raises(MocapFormatError, match="no Rigid Body columns"):
        parse_motive_csv(no_rb)
    with pytest.raises(MocapFormatError, match="first line must start with 'Format Version'"):
        parse_motive_csv("Frame,Time\n1,2\n")


def _random_take(draw_seed: int, m: int, dropouts: float, bodies: int):
    rng = np.random.default_rng(draw_seed)
    t = np.arange(m) / 120.0
    out = {}
    for b in range(bodies):
        R = euler_to_matrix(rng.uniform(-3, 3, m), rng.uniform(-1.5, 1.5, m), rng.uniform(-3, 3, m))
        pos = rng.uniform(-5, 5, (m, 3))
        pos[rng.uniform(size=m) < dropouts] = np.nan
        out[f"rb{b}"] = (pos, matrix_to_quat(R))
    return MotiveTake(frame_rate_hz=120.0, t_s=t, bodies=out, markers={"M1": rng.uniform(-1, 1, (m, 3))})


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31), m=st.integers(1, 40), dropouts=st.sampled_from([0.0, 0.3]),
       bodies=st.integers(1, 3), units=st.sampled_from(["Meters", "Centimeters", "Millimeters"]))
def test_motive_write_parse_round_trip(seed, m, dropouts, bodies, units):
    take = _random_take(seed, m, dropouts, bodies)
    text = format_motive_csv(take, units)
    for name, (pos, quat) in take.bodies.items():
        keep = np.all(np.isfinite(pos), axis=1)
        if not keep.any():
            with pytest.raises(MocapFormatError, match="no tracked sample"):
                parse_motive_csv(text, name)
            continue
        tr = parse_motive_csv(text, name)
        assert tr.missing == int((~keep).sum())
        np.testing.assert_allclose(tr.t_s, take.t_s[keep], atol=1e-6)
        np.testing.assert_allclose(tr.position_m, pos[keep], atol=1e-6)  # 6 decimals of the unit
        # the same rotation (q and −q are one), to the 6 decimals Motive writes
        dots = np.abs(np.sum(tr.quat_wxyz * quat[keep], axis=1))
        assert np.all(dots > 1 - 1e-9)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31), m=st.integers(1, 40), t0=st.floats(0, 2e9))
def test_tum_write_parse_round_trip(seed, m, t0):
    rng = np.random.default_rng(seed)
    t = t0 + np.cumsum(rng.uniform(0.001, 0.1, m))
    if np.any(np.diff(t) <= 0):
        return  # float spacing at 2e9 s can collapse tiny steps; not a file anyone writes
    p = rng.uniform(-10, 10, (m, 3))
    q = matrix_to_quat(euler_to_matrix(rng.uniform(-3, 3, m), rng.uniform(-1.5, 1.5, m), rng.uniform(-3, 3, m)))
    tr = parse_tum(format_tum(t, p, q))
    np.testing.assert_allclose(tr.t_s, t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(tr.position_m, p, atol=1e-8)
    assert np.all(np.abs(np.sum(tr.quat_wxyz * q, axis=1)) > 1 - 1e-12)


def test_tum_comments_nan_and_errors():
    text = "# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n\n2.0 nan 0 0 0 0 0 1\n3.0 1 2 3 0 0 0 1\n"
    tr = parse_tum(text)
    assert len(tr) == 2 and tr.missing == 1 and np.allclose(tr.position_m[1], [1, 2, 3])
    assert np.allclose(tr.quat_wxyz[1], [1, 0, 0, 0])
    with pytest.raises(MocapFormatError, match="line 2: expected 8 fields"):
        parse_tum("# c\n1 2 3\n")
    with pytest.raises(MocapFormatError, match="line 1: field qz: 'x' is not a number"):
        parse_tum("1 0 0 0 0 0 x 1\n")
    with pytest.raises(MocapFormatError, match="line 2: timestamp 1.0 does not increase"):
        parse_tum("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n")
    with pytest.raises(MocapFormatError, match="quaternion norm"):
        parse_tum("1 0 0 0 0 0 0 2\n")


def test_sniff_and_read_mocap(tmp_path):
    assert sniff_format(MOTIVE_SAMPLE) == "motive" and sniff_format("1 0 0 0 0 0 0 1\n") == "tum"
    f = tmp_path / "take.csv"
    f.write_text(MOTIVE_SAMPLE)
    assert read_mocap(f, "drone").up_axis == "y"
    g = tmp_path / "t.txt"
    g.write_text("1 0 0 0 0 0 0 1\n")
    assert read_mocap(g).up_axis == "z"
    with pytest.raises(MocapFormatError, match="--rigid-body applies to Motive"):
        read_mocap(g, "drone")


HEADER = "t_s,x_m,y_m,z_m,qw,qx,qy,qz,status\n"


def _poses_file(tmp_path, text, name="poses.csv"):
    f = tmp_path / name
    f.write_text(text)
    return f


def test_poses_csv_load_and_errors(tmp_path):
    text = ("t_s,x_m,y_m,z_m,qw,qx,qy,qz,status,snr_h_db\n"
            "1.0,0.1,-2.0,0.3,1,0,0,0,fix,20\n"
            "1.02,,,,,,,,nofix:H: anchor not found,\n"
            "1.04,0.1,-2.0,0.3,0,0,0,1,fix,21\n"
            "1.03,,,,,,,,nofix:V: no V frame,\n")  # a no-fix stamped at one frame's time: earlier, accepted
    tr = load_poses(_poses_file(tmp_path, text))
    assert list(tr.fix) == [True, False, True, False] and tr.reasons[1] == "H: anchor not found"
    assert np.isnan(tr.position_m[1]).all() and tr.availability == pytest.approx(2 / 4)
    write_poses(tmp_path / "back.csv", tr)
    back = load_poses(tmp_path / "back.csv")
    np.testing.assert_allclose(back.position_m[tr.fix], tr.position_m[tr.fix])
    for body, match in [
            ("t,x,y,z,qw,qx,qy,qz,status\n", "header must start with t_s,x_m"),
            (HEADER + "1,0,a,0,1,0,0,0,fix\n", "line 2: .*'a'"),
            (HEADER + "1,,0,0,1,0,0,0,fix\n", "data row 1: a fix with an empty"),
            (HEADER + "1,0,0,0,1,0,0,0,ok\n", "line 2: status must be 'fix' or 'nofix:<reason>'"),
            (HEADER + "1,0,0,0,1,0,0,0,fix\n0.5,0,0,0,1,0,0,0,fix\n", "data row 2: field t_s: 0.5 is not after"),
            (HEADER + "1,0,0,0,2,0,0,0,fix\n", "norm")]:
        with pytest.raises(PosesFormatError, match=match):
            load_poses(_poses_file(tmp_path, body, "bad.csv"))


def test_poses_from_a_flight_recording(tmp_path):
    from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
    from radar_hal.config import ChirpConfig

    path = tmp_path / "flight.mcap"
    cfg = radar_config_from_chirp(ChirpConfig())
    with FlightRecordingWriter(path, radars={"H": cfg, "V": cfg}, settings={}, fsync_interval_s=None) as w:
        w.write_fix({"t_s": 10.0, "status": "fix", "position_m": [0.1, -2.0, 0.2], "quat_wxyz": [1.0, 0, 0, 0],
                     "reason": None})
        w.write_fix({"t_s": 10.02, "status": "nofix", "reason": "V: anchor not found", "position_m": None,
                     "quat_wxyz": None})
    tr = load_poses(path)
    assert list(tr.fix) == [True, False] and tr.reasons[1] == "V: anchor not found"
    np.testing.assert_allclose(tr.position_m[0], [0.1, -2.0, 0.2])
    empty = tmp_path / "empty.mcap"
    with FlightRecordingWriter(empty, radars={"H": cfg}, settings={}, fsync_interval_s=None):
        pass
    with pytest.raises(PosesFormatError, match="no fix records .*mifly localize"):
        load_poses(empty)


def test_track_from_recording_records_and_fix_objects():
    from mifly.offline.eval.poses import track_from_records
    from mifly.core.fix import NoFix

    recs = [{"t_s": 1.0, "status": "fix", "position_m": [0.1, -2.0, 0.2], "quat_wxyz": [1, 0, 0, 0], "reason": None},
            {"t_s": 1.02, "status": "nofix", "reason": "V: anchor not found", "position_m": None, "quat_wxyz": None},
            NoFix(t_s=1.04, reason="pairing: no V frame", radar=None)]
    tr = track_from_records(recs, "flight.mcap")
    assert list(tr.fix) == [True, False, False] and tr.reasons[1:] == ("V: anchor not found", "pairing: no V frame")
    with pytest.raises(PosesFormatError, match="flight.mcap: record 2: a fix with an empty"):
        track_from_records([recs[0], {"t_s": 2.0, "status": "fix", "position_m": [float("nan")] * 3,
                                      "quat_wxyz": [1, 0, 0, 0]}], "flight.mcap")
    with pytest.raises(PosesFormatError, match="data row 2: field status"):
        track_from_records([recs[0], {"t_s": 2.0, "status": "maybe"}], "p.csv", what="data row")


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31), n=st.integers(1, 30), nofix=st.floats(0.0, 1.0))
def test_poses_csv_write_load_round_trip(tmp_path_factory, seed, n, nofix):
    from mifly.offline.eval.poses import PoseTrack

    rng = np.random.default_rng(seed)
    fix = rng.uniform(size=n) >= nofix
    pos = rng.uniform(-5, 5, (n, 3))
    quat = matrix_to_quat(euler_to_matrix(rng.uniform(-3, 3, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-3, 3, n)))
    pos[~fix], quat[~fix] = np.nan, np.nan
    reasons = tuple("" if f else rng.choice(["H: weak", "V: no V frame, late", "imu: gap"]) for f in fix)
    track = PoseTrack(t_s=100.0 + np.cumsum(rng.uniform(0.005, 0.05, n)), fix=fix, position_m=pos, quat_wxyz=quat,
                      reasons=reasons)
    f = tmp_path_factory.mktemp("poses") / "p.csv"
    write_poses(f, track)
    back = load_poses(f)
    assert np.array_equal(back.fix, fix) and back.reasons == reasons
    np.testing.assert_array_equal(back.t_s, track.t_s)  # shortest round-trip repr: the same float64
    np.testing.assert_array_equal(back.position_m[fix], pos[fix])
    np.testing.assert_allclose(back.quat_wxyz[fix], quat[fix], atol=1e-15)
