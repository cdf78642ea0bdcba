"""A slow, Euler-only attitude stream (20 Hz ATTITUDE, as an ArduPilot link or a busy radio gives) through the real
`run` path: the loop does not wait, the fixes past the newest sample are propagated, and `mifly localize` on the
recording rebuilds every live fix — propagated windows and their covariance included — bit for bit."""
from __future__ import annotations

from mifly.cli.localize import localize_file
from mifly.cli.run import cli_board_access, late_pairs
from mifly.field.rehearsal import rehearse
from mifly.flight_recording import FlightRecordingReader


def test_twenty_hertz_euler_attitude_is_propagated_and_replays_identically(tmp_path):
    rec = tmp_path / "slow.mcap"
    r = rehearse(6.0, seed=3, frame_interval_s=0.03, attitude_rate_hz=20.0, attitude_message="euler",
                 record=str(rec), board_access=cli_board_access())
    s = r.to_json()
    assert s["stale_sent"] == 0, s
    assert 15.0 <= s["attitude"]["rate_hz"] <= 22.0, s["attitude"]
    assert s["attitude"]["propagated_fixes"] >= 10, s["attitude"]
    assert not any(k.startswith("attitude: none yet") for k in s["nofix"]), s["nofix"]
    # every pair gives a fix unless the machine was too busy for it — then it is counted as lost to lateness
    # (a shared machine may be; what this test checks does not depend on it)
    late = late_pairs(s)
    assert s["fixes"] + late >= 0.8 * s["pairs"] and s["fixes"] >= 50 and s["errors"]["3d"]["p50"] < 0.1, s
    reader = FlightRecordingReader(rec)
    live = {(f["frames"]["H"]["index"], f["frames"]["V"]["index"]): f for f in reader.fixes()
            if f["status"] == "fix"}
    propagated = [k for k, f in live.items() if f["imu"].get("propagated_s")]
    assert len(propagated) == s["attitude"]["propagated_fixes"]
    for k in propagated:
        assert live[k]["imu"]["attitude_sigma_rad"] > 0
    records, _ = localize_file(str(rec))
    offline = {(f["frames"]["H"]["index"], f["frames"]["V"]["index"]): f for f in records
               if f["frames"].get("H") and f["frames"].get("V")}
    for k, a in live.items():
        b = offline[k]
        assert (a["t_s"], a["position_m"], a["quat_wxyz"], a["covariance_m2"], a["imu"]) == \
               (b["t_s"], b["position_m"], b["quat_wxyz"], b["covariance_m2"], b["imu"]), k
