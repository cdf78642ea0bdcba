"""``mifly sitl``'s loop end to end against a stand-in autopilot (tests/sitl_fake_px4.py) that flies a point mass on
the ODOMETRY it receives: both emulated radars in their own processes synthesize frames from its true state, the
real ``run`` path localizes, the loop arms, climbs, hovers or flies a square and lands. (Real PX4: the test in
tests/test_sitl_px4.py, skipped where no PX4 build is given.)"""
import socket

import numpy as np
import pytest

from calibration.file import save_calibration
from mifly.field.sitl.loop import SitlSettings, sitl, sitl_calibration
from tests.sitl_fake_px4 import FakePx4


#: The radars' frame interval in these flights. The loop is real time: both emulators synthesize every frame from the
#: stand-in's truth as it is due. At the loop's 30 ms default a machine busy with other work (load 3 on 2 cores,
#: measured) delivered a quarter of the frames late, the stand-in's 0.3 s fusion timeout lapsed and the fusion share
#: fell to 0.40–0.77; at 50 ms the same load left it at 0.86, so the test checks the loop, not the machine's load.
FRAME_INTERVAL_S = 0.05


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _fly(pattern: str, seconds: float, heading_deg: float, tmp_path, **kw):
    cal = tmp_path / "drone.yaml"
    save_calibration(cal, sitl_calibration(0, heading_deg))
    gcs, truth = _free_udp_port(), _free_udp_port()
    fake = FakePx4(gcs_port=gcs, truth_port=truth, heading_deg=heading_deg).start()
    try:
        settings = SitlSettings(px4_build=None, seconds=seconds, pattern=pattern, anchor_heading_deg=heading_deg,
                                gcs_url=f"udpin:127.0.0.1:{gcs}", truth_url=f"udpin:127.0.0.1:{truth}",
                                companion_url=fake.companion_url, yaw_settle_s=0.3, settle_s=1.0,
                                yaw_settle_window_s=1.0,
                                calibration_file=str(cal), **{"frame_interval_s": FRAME_INTERVAL_S, **kw})
        lines = []
        result = sitl(settings, log=lines.append)
        return result, fake, lines
    finally:
        fake.stop()


def test_square_closed_on_our_poses_goes_the_right_way(tmp_path):
    result, fake, lines = _fly("square", 10.0, 200.0, tmp_path)
    r = result.report
    assert r["placement"]["heading_true_deg"] == pytest.approx(0.0, abs=0.5)  # the fake's anchor faces north
    assert np.allclose(r["placement"]["anchor_ned_m"], [2.0, 0.0, -1.0], atol=0.02)
    # the fake's heading holds: settled once a window of it is seen (not at the first look, not at the limit)
    ys = r["placement"]["yaw_settle"]
    assert ys["settled"] and 1.0 <= ys["seconds"] < 10.0 and abs(ys["moved_deg"]) < 0.2
    assert r["ev"]["first_fusion_s"] is not None and r["ev"]["first_fusion_s"] < 5.0
    assert r["ev"]["share"] > 0.8
    assert r["legs"]["legs"] >= 4 and r["legs"]["wrong_way"] == 0
    assert r["hold_error_m"]["3d"]["p90"] < 0.25  # the stand-in's own tracking lag on the legs, not PX4's
    assert r["pose_error_m"]["3d"]["p50"] < 0.03
    assert r["poses"]["scored"] > 50
    assert r["field_of_view"]["left"] is False
    assert 400 in fake.commands and 21 in fake.commands and not fake.armed  # armed, landed, disarmed
    assert r["run"]["stale_sent"] == 0
    assert any("anchor placed" in line for line in lines)


def test_hover_through_a_radar_outage(tmp_path):
    result, _, _ = _fly("hover", 7.0, 30.0, tmp_path, unplug_at_s=2.0)
    u = result.report["unplug"]
    assert u["stale_poses"] == 0
    assert u["reset_counter"]["after"] == u["reset_counter"]["before"] + 1
    assert u["recovery_s"] is not None and u["recovery_s"] < 3.0
