"""`mifly eval` and `mifly eval simulate`: JSON shape, text output, HTML report, one-line errors."""
import base64
import io
import json
import re

import numpy as np
import pytest

from mifly.cli.main import main

ERROR_AXES = {"x", "y", "z", "3d", "roll", "pitch", "yaw"}


def run(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


def assert_one_line_error(err, prefix="mifly: error: "):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix) and "Traceback" not in err
    return lines[0]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    with pytest.raises(SystemExit) as info:
        main(["eval", "simulate", "-o", str(d), "--seed", "2", "--seconds", "20", "--flights", "2", "--tum",
              "--rate", "120", "--json"])
    assert info.value.code == 0
    return d


def test_simulate_writes_the_files(simulated, capsys):
    names = sorted(p.name for p in simulated.iterdir())
    assert names == ["anchor_pose.yaml", "body_offset.yaml", "flight1_mocap.csv", "flight1_mocap.tum",
                     "flight1_poses.csv",
                     "flight2_mocap.csv", "flight2_mocap.tum", "flight2_poses.csv", "truth.json"]
    head = (simulated / "flight1_mocap.csv").read_text().splitlines()
    assert head[0].startswith("Format Version,1.23,") and "Rotation Type,Quaternion" in head[0]
    assert head[6].startswith("Frame,Time (Seconds),X,Y,Z,W,X,Y,Z")
    assert (simulated / "flight1_poses.csv").read_text().startswith("t_s,x_m,y_m,z_m,qw,qx,qy,qz,status\n")


def _eval_args(d, flights=(1, 2), mocap_ext="csv"):
    truth = json.loads((d / "truth.json").read_text())
    lever = [f"{v:.6f}" for v in truth["body_in_rigid"]["position_m"]]
    args = ["eval"] + [str(d / f"flight{k}_poses.csv") for k in flights]
    for k in flights:
        args += ["--mocap", str(d / f"flight{k}_mocap.{mocap_ext}")]
    return args + ["--lever-arm", *lever], truth


def test_json_shape_and_truth(simulated, capsys, tmp_path):
    args, truth = _eval_args(simulated)
    report = tmp_path / "out.html"
    code, out, err = run(args + ["--rigid-body", "drone", "--json", "--report", str(report)], capsys)
    assert code == 0, err
    d = json.loads(out)  # stdout holds only the JSON
    assert {"units", "pairs", "availability", "time_offset_s", "alignment", "errors"} <= set(d)
    assert d["units"] == {"position": "m", "rotation": "deg"}
    assert isinstance(d["pairs"], int) and 0 < d["availability"] <= 1
    assert set(d["errors"]) == ERROR_AXES
    assert all(set(v) == {"p10", "p50", "p90"} and v["p10"] <= v["p50"] <= v["p90"] for v in d["errors"].values())
    al = d["alignment"]
    assert np.array(al["R"]).shape == (3, 3) and len(al["t_m"]) == 3 and al["rms_m"] > 0
    assert np.allclose(al["t_m"], truth["anchor_in_mocap"]["position_m"], atol=2e-3)
    assert len(d["flights"]) == 2 and d["pairs"] == sum(f["pairs"] for f in d["flights"])
    for f, t in zip(d["flights"], truth["flights"]):
        assert abs(f["time_offset_s"] - t["time_offset_s"]) < 2e-3
    assert d["time_offset_s"] == d["flights"][0]["time_offset_s"]
    assert 0.004 < d["errors"]["3d"]["p50"] < 0.03  # injected σ = (10, 4, 8) mm → 3D median ≈ 1.2 cm
    _check_report(report.read_text())


def _check_report(text):
    assert text.startswith("<!DOCTYPE html>") and text.rstrip().endswith("</html>")
    assert "<script" not in text and "http" not in text  # self-contained
    pngs = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", text)
    assert len(pngs) == 5
    from matplotlib import image

    for b64 in pngs:
        raw = base64.b64decode(b64)
        assert raw[:8] == b"\x89PNG\r\n\x1a\n"
        img = image.imread(io.BytesIO(raw), format="png")
        assert img.shape[0] > 200 and img.shape[1] > 300
        gray = img[..., :3].mean(axis=2)
        assert gray.std() > 0.05 and (gray < 0.5).mean() > 0.002  # drawn on, not blank
    for title in ("Error CDFs", "Error against time", "Error against range", "Error against angle off boresight",
                  "Top view"):
        assert title in text


def test_text_output_and_tum_input(simulated, capsys):
    args, _ = _eval_args(simulated, flights=(1,), mocap_ext="tum")
    code, out, err = run(args + ["--mocap-up", "y"], capsys)
    assert code == 0, err
    assert "3D (cm)" in out and "paper, Table I" in out and "time offset" in out and "availability" in out
    assert err == ""


def test_given_time_offset_and_anchor_pose(simulated, capsys):
    args, truth = _eval_args(simulated, flights=(1,))
    tau = truth["flights"][0]["time_offset_s"]
    code, out, err = run(args + ["--rigid-body", "drone", "--time-offset", str(tau), "--anchor-pose",
                                 str(simulated / "anchor_pose.yaml"), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["time_offset_s"] == tau and d["time_offset_sigma_s"] == 0
    assert d["alignment"]["given"] is True
    assert np.allclose(d["alignment"]["t_m"], truth["anchor_in_mocap"]["position_m"])


def test_body_offset_file_full_or_lever_arm_only(simulated, capsys, tmp_path):
    args, truth = _eval_args(simulated, flights=(1,))
    base = args[:args.index("--lever-arm")] + ["--rigid-body", "drone", "--json"]
    code, out, err = run(base + ["--body-offset", str(simulated / "body_offset.yaml")], capsys)
    assert code == 0, err
    body = json.loads(out)["alignment"]["body"]
    assert body["rotation_given"] and body["lever_arm_given"]
    assert np.allclose(body["lever_arm_m"], truth["body_in_rigid"]["position_m"])
    lever_only = tmp_path / "lever.yaml"
    lever_only.write_text(f"lever_arm_m: {truth['body_in_rigid']['position_m']}\n")
    code, out, err = run(base + ["--body-offset", str(lever_only)], capsys)
    assert code == 0, err
    body = json.loads(out)["alignment"]["body"]
    assert not body["rotation_given"] and body["lever_arm_given"]
    assert np.allclose(body["quat_wxyz"], truth["body_in_rigid"]["quaternion_wxyz"], atol=2e-3)
    code, _, err = run(base + ["--body-offset", str(lever_only), "--lever-arm", "0", "0", "0"], capsys)
    assert code == 2 and "already gives the lever arm" in assert_one_line_error(err, "mifly: usage error: ")


def test_errors_are_one_line(simulated, capsys, tmp_path):
    args, _ = _eval_args(simulated)
    code, _, err = run(args, capsys)  # two rigid bodies in the export, none chosen
    assert code == 2 and "--rigid-body NAME" in assert_one_line_error(err)
    code, _, err = run(["eval", str(simulated / "flight1_poses.csv")], capsys)
    assert code == 2 and "--mocap" in assert_one_line_error(err, "mifly: usage error: ")
    code, _, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(simulated / "flight1_mocap.csv"),
                        "--mocap", str(simulated / "flight2_mocap.csv")], capsys)
    assert code == 2 and "one --mocap per POSES" in assert_one_line_error(err, "mifly: usage error: ")
    broken = tmp_path / "broken.csv"
    text = (simulated / "flight1_mocap.csv").read_text().splitlines()
    text[20] = text[20].replace(",", ",x", 3)
    broken.write_text("\n".join(text) + "\n")
    code, _, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(broken), "--rigid-body", "drone"],
                       capsys)
    line = assert_one_line_error(err)
    assert code == 2 and "line 21" in line and "broken.csv" in line
    code, _, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(simulated / "flight1_mocap.csv"),
                        "--rigid-body", "drone", "--time-offset", "1e6"], capsys)
    assert code == 2 and "--time-offset" in assert_one_line_error(err)
    code, _, err = run(["eval", "simulate", "-o", str(tmp_path / "x"), "--seconds", "1"], capsys)
    assert code == 2 and "--seconds" in assert_one_line_error(err, "mifly: usage error: ")
    code, _, err = run(["eval", "simulate", "-o", str(simulated)], capsys)  # files of the earlier run
    assert code == 2 and "--overwrite" in assert_one_line_error(err)
    existing = tmp_path / "old.html"
    existing.write_text("keep me")
    code, _, err = run(args + ["--rigid-body", "drone", "--report", str(existing)], capsys)
    assert code == 2 and "--overwrite" in assert_one_line_error(err) and existing.read_text() == "keep me"


def test_a_flight_recording_directly(tmp_path, capsys):
    from mifly.offline.eval.mocap import format_motive_csv
    from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
    from mifly.offline.eval.mocap_sim import simulate_session
    from radar_hal.config import ChirpConfig

    s = simulate_session(9, 12.0, mocap_kw={"rate_hz": 120.0})
    rec = tmp_path / "flight.mcap"
    cfg = radar_config_from_chirp(ChirpConfig())
    with FlightRecordingWriter(rec, radars={"H": cfg, "V": cfg}, settings={}, fsync_interval_s=None) as w:
        for k in range(len(s.poses)):
            if s.poses.fix[k]:
                w.write_fix({"t_s": float(s.poses.t_s[k]), "status": "fix", "reason": None,
                             "position_m": s.poses.position_m[k].tolist(), "quat_wxyz": s.poses.quat_wxyz[k].tolist()})
            else:
                w.write_fix({"t_s": float(s.poses.t_s[k]), "status": "nofix", "reason": s.poses.reasons[k],
                             "position_m": None, "quat_wxyz": None})
    take = tmp_path / "take.csv"
    take.write_text(format_motive_csv(s.take))
    lever = [f"{v:.6f}" for v in s.setup.body_in_rigid.t_m]
    code, out, err = run(["eval", str(rec), "--mocap", str(take), "--rigid-body", "drone", "--lever-arm", *lever,
                          "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["pairs"] == len(s.poses) and d["availability"] == pytest.approx(s.poses.availability)
    assert abs(d["time_offset_s"] - s.setup.clock_offset_s) < 2e-3


def _scaled_poses(src, dst, factor):
    lines = src.read_text().splitlines()
    out = [lines[0]]
    for ln in lines[1:]:
        f = ln.split(",")
        f[1:4] = [repr(float(v) * factor) if v else v for v in f[1:4]]
        out.append(",".join(f))
    dst.write_text("\n".join(out) + "\n")
    return dst


def test_wrong_units_are_named_before_the_alignment(simulated, capsys, tmp_path):
    """Poses ×1000 used to end in "no time offset within ±60 s … widen --max-time-offset"."""
    mm = _scaled_poses(simulated / "flight1_poses.csv", tmp_path / "mm.csv", 1000.0)
    code, out, err = run(["eval", str(mm), "--mocap", str(simulated / "flight1_mocap.csv"), "--rigid-body", "drone"],
                         capsys)
    line = assert_one_line_error(err)
    assert code == 2 and "from the anchor (median)" in line and "are they in millimetres?" in line
    code, out, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(simulated / "flight1_mocap.csv"),
                          "--lever-arm", "1e6", "0", "0"], capsys)
    line = assert_one_line_error(err, "mifly: usage error: ")
    assert code == 2 and "--lever-arm" in line and "<= 2 (m)" in line


def test_nan_time_offset_is_refused_up_front(simulated, capsys):
    code, out, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(simulated / "flight1_mocap.csv"),
                          "--time-offset", "nan"], capsys)
    line = assert_one_line_error(err, "mifly: usage error: ")
    assert code == 2 and "--time-offset" in line and "'nan'" in line


def test_empty_mocap_file_says_it_is_empty(simulated, capsys, tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    code, out, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(empty), "--rigid-body", "drone"],
                         capsys)
    assert code == 2 and assert_one_line_error(err) == f"mifly: error: {empty}: the file is empty (expected a Motive " \
                                                       "CSV export or a TUM trajectory)"


def test_simulate_checks_its_directory_first_and_follows_the_overwrite_rule(simulated, capsys, tmp_path):
    code, out, err = run(["eval", "simulate", "-o", "/proc/mifly-nope", "--seconds", "5"], capsys)
    assert code == 2 and assert_one_line_error(err).startswith("mifly: error: -o /proc/mifly-nope cannot be created:")
    code, out, err = run(["eval", "simulate", "-o", str(simulated), "--seconds", "5"], capsys)
    assert code == 2 and "exists: choose another file or pass --overwrite" in assert_one_line_error(err)
    report = tmp_path / "r"
    report.mkdir()
    code, out, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap", str(simulated / "flight1_mocap.csv"),
                          "--report", str(report)], capsys)
    assert code == 2 and "is a directory" in assert_one_line_error(err, "mifly: usage error: ")
    sock = tmp_path / "sock"
    import socket

    with socket.socket(socket.AF_UNIX) as s:
        s.bind(str(sock))
        code, out, err = run(["eval", str(simulated / "flight1_poses.csv"), "--mocap",
                              str(simulated / "flight1_mocap.csv"), "--report", str(sock)], capsys)
    assert code == 2 and assert_one_line_error(err) == f"mifly: error: --report {sock} is a socket: it is never " \
                                                       "written over; choose a file"


def test_a_damaged_flight_recording_as_poses_is_reported(simulated, capsys, tmp_path):
    from test_recording_cli import flip_bits, write_flight

    rec = flip_bits(write_flight(tmp_path / "f.mcap"))
    code, out, err = run(["eval", str(rec), "--mocap", str(simulated / "flight1_mocap.csv")], capsys)
    first = err.splitlines()[0]
    assert first.startswith(f"mifly: warning: {rec}: corrupt recording: 3 message(s) lost") and \
        first.endswith("; its intact fixes are evaluated")


def test_pose_times_in_milliseconds_are_named(simulated, capsys, tmp_path):
    lines = (simulated / "flight1_poses.csv").read_text().splitlines()
    ms = tmp_path / "ms.csv"
    ms.write_text("\n".join([lines[0]] + [",".join([repr(float(ln.split(",")[0]) * 1000.0)] + ln.split(",")[1:])
                                          for ln in lines[1:]]) + "\n")
    code, out, err = run(["eval", str(ms), "--mocap", str(simulated / "flight1_mocap.csv"), "--rigid-body", "drone"],
                         capsys)
    line = assert_one_line_error(err)
    assert code == 2 and "s apart (median)" in line and "are their times in milliseconds?" in line


def _noisier_poses(src, dst, sigma_m, seed=0):
    """A copy of the poses CSV ``src`` with Gaussian noise of ``sigma_m`` per axis added to every fix."""
    from dataclasses import replace

    from mifly.offline.eval.poses import load_poses, write_poses

    t = load_poses(src)
    noise = np.random.default_rng(seed).normal(0.0, sigma_m, t.position_m.shape)
    write_poses(dst, replace(t, position_m=t.position_m + np.where(t.fix[:, None], noise, 0.0)))


def test_compare_aligns_once_and_shows_the_sets_side_by_side(simulated, capsys, tmp_path):
    args, truth = _eval_args(simulated, flights=(1,))
    ref = simulated / "flight1_poses.csv"
    noisier = tmp_path / "noisier.csv"
    _noisier_poses(ref, noisier, 0.02)
    code, out, err = run(args + ["--rigid-body", "drone", "--json"], capsys)
    assert code == 0, err
    alone = json.loads(out)
    cmp_args = args[:2] + [str(noisier)] + args[2:]
    code, out, err = run(cmp_args + ["--rigid-body", "drone", "--compare", "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert set(d) == {"units", "reference", "time_offset_s", "time_offset_sigma_s", "alignment", "compared"}
    assert d["reference"] == str(ref) and [c["poses"] for c in d["compared"]] == [str(ref), str(noisier)]
    assert [c["name"] for c in d["compared"]] == ["flight1_poses", "noisier"]
    # the reference is evaluated exactly as on its own; the other set with the reference's alignment
    assert d["time_offset_s"] == alone["time_offset_s"] and d["alignment"] == alone["alignment"]
    assert d["compared"][0]["errors"] == alone["errors"]
    a, b = (c["errors"]["3d"]["p50"] for c in d["compared"])
    assert b > 2.0 * a  # 2 cm per axis added to ~1 cm: the side-by-side shows it
    assert d["compared"][1]["errors"]["yaw"] == alone["errors"]["yaw"]  # same attitudes, same alignment
    code, out, err = run(cmp_args + ["--rigid-body", "drone", "--compare"], capsys)
    assert code == 0, err
    assert "flight1_poses" in out and "noisier" in out and "alignment from flight1_poses, used for every set" in out


@pytest.mark.parametrize("extra, why", [
    ([], "two or more POSES"),
    (["--report", "r.html"], "writes no --report"),
    (["--time-offset", "1", "--time-offset", "2"], "at most once"),
])
def test_compare_refuses_what_it_cannot_do_in_one_line(simulated, capsys, tmp_path, extra, why):
    args, _ = _eval_args(simulated, flights=(1,))
    if why != "two or more POSES":
        args = args[:2] + [args[1]] + args[2:]
    code, out, err = run(args + ["--compare"] + [e if e != "r.html" else str(tmp_path / e) for e in extra], capsys)
    assert code == 2 and out == ""
    assert why in assert_one_line_error(err, prefix="mifly: usage error: ")
