"""The live pipeline's functional core without devices: pairing, attitude windows, the send gate, reason keys,
records and the poses CSV."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core.fix import NoFix
from mifly.field.attitude import AttitudeHistory, AttitudeWindow
from mifly.field.pairing import Pair, PairingCore, Unpaired
from mifly.field.pipeline import PipelineConfig
from mifly.field.records import fix_record, percentile_ms, reason_key
from mifly.field.send_gate import SendGate, StaleCheck
from mifly.offline.poses_csv import POSE_COLUMNS, read_poses_csv, write_poses_csv


# --- pairing ---------------------------------------------------------------------------------------------------
def test_pairs_alternating_streams():
    p = PairingCore(0.05)
    out = []
    for k in range(5):
        out += p.push("H", f"h{k}", 0.02 * k, 0.02 * k + 0.001)
        out += p.push("V", f"v{k}", 0.02 * k + 0.007, 0.02 * k + 0.008)
    assert [(e.h, e.v) for e in out] == [(f"h{k}", f"v{k}") for k in range(5)]
    assert [e.seq for e in out] == list(range(5))
    assert out[0].t_ready_s == 0.008 and out[0].index_h == 0 and out[0].index_v == 0


def test_silent_radar_gives_unpaired_naming_it():
    p = PairingCore(0.05)
    out = []
    for k in range(30):
        out += p.push("V", k, 0.02 * k, 0.02 * k)
    assert [e.item for e in out] == list(range(12))  # dropped once newer V frames are > hold_s = 0.35 s later
    assert all(isinstance(e, Unpaired) and e.radar_missing == "H" and e.reason.startswith("H:") for e in out)


def test_far_apart_frames_are_not_paired():
    p = PairingCore(0.05)
    assert p.push("H", "h0", 0.0, 0.0) == []
    (e,) = p.push("V", "v0", 0.2, 0.2)
    assert isinstance(e, Unpaired) and e.item == "h0" and e.radar_missing == "V"
    assert p.push("H", "h1", 0.21, 0.21) == []  # a later V frame could still be closer to h1 (no V interval yet)
    out = p.push("V", "v1", 0.225, 0.225)
    assert isinstance(out[0], Pair) and (out[0].h, out[0].v) == ("h1", "v0")


def test_bunched_arrivals_pair_by_stamp():
    p = PairingCore(0.05)
    out = []
    for k in range(6):  # H's thread delivered six frames at once, then V's
        out += p.push("H", f"h{k}", 0.02 * k, 0.2)
    for k in range(6):
        out += p.push("V", f"v{k}", 0.02 * k + 0.003, 0.2)
    pairs = [(e.h, e.v) for e in out if isinstance(e, Pair)]
    assert pairs == [(f"h{k}", f"v{k}") for k in range(6)]


def test_the_closer_frame_wins():
    p = PairingCore(0.05)
    out = p.push("H", "h0", 0.000, 0.0) + p.push("H", "h1", 0.020, 0.02) + p.push("V", "v0", 0.018, 0.02)
    out += p.push("V", "v1", 0.040, 0.04)  # v0's successor is farther from h1: h1–v0 is final
    assert isinstance(out[0], Unpaired) and out[0].item == "h0"
    assert isinstance(out[1], Pair) and (out[1].h, out[1].v) == ("h1", "v0")


def test_pairs_without_waiting_when_the_next_frame_cannot_be_closer():
    p = PairingCore(0.05)
    p.push("H", "h0", 0.00, 0.0)
    p.push("V", "v0", 0.003, 0.003)  # no H interval yet: waits
    out = p.push("H", "h1", 0.02, 0.02)
    assert isinstance(out[0], Pair) and out[0].h == "h0"
    out = p.push("V", "v1", 0.023, 0.023)  # next H ≈ 0.04, farther from v1 than h1: pair now
    assert isinstance(out[0], Pair) and (out[0].h, out[0].v) == ("h1", "v1")


def test_reconnect_drops_the_pending_frame():
    p = PairingCore(0.05)
    p.push("H", "h0", 0.0, 0.0, session=0)
    out = p.push("H", "h1", 0.5, 0.5, session=1)
    assert len(out) == 1 and "reconnected" in out[0].reason and out[0].item == "h0"
    p.push("V", "v", 0.51, 0.51)
    (e,) = p.push("H", "h2", 0.53, 0.53, session=1)
    assert e.h == "h1"


@settings(max_examples=80)
@given(st.lists(st.tuples(st.sampled_from("HV"), st.floats(0.0, 0.03)), min_size=1, max_size=60))
def test_frames_used_once_pairs_close_and_mutually_nearest(events):
    p = PairingCore(0.02)
    t = {"H": 0.0, "V": 0.005}
    used, pairs, stamps = [], [], {"H": [], "V": []}
    for i, (radar, dt) in enumerate(events):
        t[radar] += dt + 1e-3
        stamps[radar].append(t[radar])
        for e in p.push(radar, (radar, t[radar]), t[radar], t[radar]):
            if isinstance(e, Pair):
                assert abs(e.t_h_s - e.t_v_s) <= 0.02
                used += [e.h, e.v]
                # pairing is causal (a pair goes out as soon as it can, for latency): judge it against the frames
                # that had arrived when it was made
                pairs.append((e, {k: list(v) for k, v in stamps.items()}))
            else:
                used.append(e.item)
    assert len(used) == len(set(used))
    for e, arrived in pairs:  # no frame of the other radar that had arrived was closer and also left unpaired
        for r, mine, theirs in (("H", e.t_h_s, e.t_v_s), ("V", e.t_v_s, e.t_h_s)):
            nearest = min(arrived[r], key=lambda x: abs(x - theirs))
            assert abs(nearest - theirs) >= abs(mine - theirs) - 1e-12 or (r, nearest) in used


# --- attitude --------------------------------------------------------------------------------------------------
def _history(times, **kw):
    h = AttitudeHistory(**kw)
    for i, t in enumerate(times):
        assert h.add(t, [0.0, 0.0, 0.01 * i], i)
    return h


def test_window_brackets_the_query_and_keeps_history():
    h = _history(np.arange(0, 1.0, 0.01), history_s=0.1)
    w = h.window(0.505)
    assert isinstance(w, AttitudeWindow)
    assert w.imu.t_s[0] <= 0.405 + 1e-9 and w.imu.t_s[-1] >= 0.505 and w.imu.covers([0.505]).all()
    assert w.last - w.first + 1 == len(w.imu.t_s)


def test_window_reaches_future_s_after_the_query_not_the_newest_sample():
    h = _history(np.arange(0, 30.0, 0.01), keep_s=math.inf, history_s=0.1, future_s=0.05)
    w = h.window(10.005)
    assert w.imu.t_s[0] <= 9.905 + 1e-9 and 10.055 - 1e-9 <= w.imu.t_s[-1] <= 10.065 + 1e-9
    np.testing.assert_allclose(w.imu.rpy_rad[:, 2], 0.01 * np.arange(w.first, w.last + 1))  # samples and seqs agree
    g = _history(np.arange(0, 30.0, 0.01), keep_s=math.inf, history_s=0.1)
    assert 29.1 - 1e-9 <= g.window(29.0).imu.t_s[-1] <= 29.11 + 1e-9  # future_s defaults to history_s


def test_window_reasons():
    assert "no attitude" in AttitudeHistory().window(1.0).reason
    h = _history([0.0, 0.01, 0.02])
    assert "none yet" in h.window(0.5).reason
    g = _history([0.0, 0.01, 0.5, 0.51], max_gap_s=0.06)
    assert "gap" in g.window(0.2).reason
    assert isinstance(g.window(0.505), AttitudeWindow)
    w = g.window(0.505)
    assert w.imu.t_s[0] == 0.5  # never across the gap


def test_out_of_order_samples_refused():
    h = _history([0.0, 0.01])
    assert not h.add(0.005, [0, 0, 0], 9) and h.refused == 1


# --- send gate -------------------------------------------------------------------------------------------------
def test_gate_first_fix_is_reset_and_counter_increments_on_discontinuity():
    g = SendGate(reacquire_gap_s=0.25, max_fix_age_s=0.1)
    d = g.decide(0, 1.0, 1.01, 1.012, True)
    assert d.send and d.reset and d.reset_counter == 1
    g.commit(d, 0, 1.0)
    d = g.decide(1, 1.02, 1.03, 1.032, True)
    assert d.send and not d.reset and d.reset_counter == 1
    g.commit(d, 1, 1.02)
    g.discontinuity("radar H reconnected")
    d = g.decide(2, 1.04, 1.05, 1.052, True)
    assert d.reset and d.reset_counter == 2 and d.reason == "radar H reconnected"
    g.commit(d, 2, 1.04)
    d = g.decide(3, 1.5, 1.51, 1.52, True)  # 0.46 s without a pose
    assert d.reset and "re-acquired" in d.reason
    g.commit(d, 3, 1.5)
    assert g.resets == 3


def test_gate_never_sends_stale_old_or_repeated_fixes():
    g = SendGate(max_fix_age_s=0.1)
    d = g.decide(5, 2.0, 2.0, 2.001, True)
    g.commit(d, 5, 2.0)
    assert not g.decide(5, 2.1, 2.1, 2.1, True).send  # same pair
    assert not g.decide(6, 1.9, 2.1, 2.1, True).send  # older fix
    assert not g.decide(7, 2.2, 2.2, 2.35, True).send  # 150 ms old
    assert g.stale_refused == 3


def test_gate_link_down_sends_nothing_and_resumes_with_reset():
    g = SendGate()
    d = g.decide(0, 1.0, 1.0, 1.0, True)
    g.commit(d, 0, 1.0)
    assert not g.decide(1, 1.02, 1.02, 1.02, False).send
    d = g.decide(2, 1.04, 1.04, 1.04, True)
    assert d.send and d.reset and d.reset_counter == 2


def test_stale_check_counts_what_was_written():
    s = StaleCheck(0.1)
    assert not s.written(0, 1.0, 1.0, 1.001)
    assert s.written(0, 1.1, 1.1, 1.101)  # same pair again
    assert s.written(1, 0.9, 1.2, 1.201)  # older fix
    assert s.written(2, 1.3, 1.3, 1.5)  # too late
    assert s.stale_sent == 3


# --- reasons, records, CSV -------------------------------------------------------------------------------------
def test_reason_key_strips_numbers():
    assert reason_key("H: anchor sideband SNR 1.2 dB below threshold 3.0 dB") == "H: anchor sideband SNR"
    assert reason_key(NoFix(0.0, "IMU log [1.0, 2.0] s does not cover", None)) == "IMU log"
    assert reason_key("attitude gap: 0.300 s without a sample") == "attitude gap"
    assert reason_key("no digits here") == "no digits here"


def test_config_validation():
    with pytest.raises(ValueError, match="max_fix_age_s"):
        PipelineConfig(max_fix_age_s=0)


def test_percentile():
    assert percentile_ms([], 50) is None
    assert percentile_ms([0.001, 0.002, 0.003], 50) == 2.0


def test_poses_csv_round_trip(tmp_path):
    from mifly.core.fix import PoseFix

    fix = PoseFix(t_s=1.0 + 1 / 3, position_m=np.array([0.1, -2.0, 1 / 7]), R_df_a=np.eye(3),
                  rpy_rad=np.zeros(3), quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0]), anchor_in_body_m=np.zeros(3),
                  covariance_m2=np.diag([1e-4, 2e-4, 3e-4]), snr_db={"H": 20.0, "V": 18.5})
    recs = [fix_record(fix, sent=True, reset_counter=1),
            fix_record(NoFix(1.5, "H: anchor sideband SNR 1.0 dB, below threshold", "H"))]
    path = tmp_path / "p.csv"
    assert write_poses_csv(path, recs) == 2
    header = path.read_text().splitlines()[0].split(",")
    assert tuple(header[:9]) == POSE_COLUMNS
    rows = read_poses_csv(path)
    assert rows[0]["t_s"] == 1.0 + 1 / 3 and rows[0]["z_m"] == 1 / 7 and rows[0]["ok"]
    assert rows[0]["cov_yy_m2"] == 2e-4 and rows[0]["snr_v_db"] == 18.5 and rows[0]["sent"] == 1
    assert rows[1]["status"] == "nofix:H: anchor sideband SNR 1.0 dB, below threshold"
    assert rows[1]["reason"].startswith("H:") and math.isnan(rows[1]["x_m"])


def test_poses_csv_rejects_bad_header(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("t,x\n1,2\n")
    with pytest.raises(ValueError, match="header"):
        read_poses_csv(p)
    with pytest.raises(ValueError, match="status"):
        write_poses_csv(tmp_path / "y.csv", [{"t_s": 1.0, "status": "maybe"}])


# --- the shell's pure parts: attitude ingestion, status text ----------------------------------------------------
class _Event:
    def __init__(self, t, fields, msg_type="ATTITUDE_QUATERNION", direction="rx"):
        self.direction, self.t_host_s, self.fields, self.msg_type, self.data = direction, t, fields, msg_type, b"\xfd"


class _TimeSync:
    synced = True

    @staticmethod
    def fc_to_host_s(t_fc):
        return t_fc + 100.0


class _Link:
    timesync = _TimeSync()


def _pipeline(heading_deg):
    from mifly.core.localizer import Localizer
    from mifly.field.pipeline import LivePipeline
    from radar_hal.config import ChirpConfig

    loc = Localizer({"H": ChirpConfig(), "V": ChirpConfig()}, {"H": 40e3, "V": 66e3})
    p = LivePipeline({"H": object(), "V": object()}, loc, heading_deg=heading_deg, heading_source="test")
    p.link = _Link()
    return p


def test_attitude_from_the_fc_is_referred_to_the_anchor_frame():
    from mifly.core.frames import euler_to_matrix
    from mifly.field.mavlink.fc_frames import fc_attitude_from_anchor

    p = _pipeline(35.0)
    R = euler_to_matrix(0.1, -0.05, 0.3)
    q = fc_attitude_from_anchor(R, 35.0)
    for k in range(5):
        p.on_mavlink(_Event(100.0 + k * 0.01, {"time_boot_ms": 10 * k, "q1": q[0], "q2": q[1], "q3": q[2],
                                                "q4": q[3]}))
    p.on_mavlink(_Event(100.05, {"time_boot_ms": 30, "q1": 1.0, "q2": 0.0, "q3": 0.0, "q4": 0.0}))  # not newer
    p.on_mavlink(_Event(100.06, {"time_boot_ms": 60, "q1": 2.0, "q2": 0.0, "q3": 0.0, "q4": 0.0}))  # not unit
    w = p.attitude.window(100.02)
    assert isinstance(w, AttitudeWindow) and p.attitude_samples == 5
    assert np.allclose(w.imu.rpy_rad, [0.1, -0.05, 0.3], atol=1e-9)
    assert np.allclose(w.imu.t_s, 100.0 + np.arange(5) * 0.01)


def test_status_lines_and_panel_render():
    import io

    from rich.console import Console

    from mifly.cli.run import StatusDisplay, status_lines

    p = _pipeline(10.0)

    class _Drv:
        stats = None

    p.radars = {"H": _Drv(), "V": _Drv()}
    p.link.state = type("S", (), {"up": False, "reason": "no heartbeat"})()
    p.nofix["H: anchor sideband SNR"] += 3
    s = p.status()
    text = "\n".join(status_lines(s))
    assert "anchor heading 10° (from test)" in text and "MAVLink DOWN (no heartbeat)" in text
    assert "H: anchor sideband SNR ×3" in text
    buf = io.StringIO()
    Console(file=buf, width=120).print(StatusDisplay(io.StringIO())._panel(s))
    assert "radar H" in buf.getvalue() and "MAVLink" in buf.getvalue()


def test_a_failing_disk_ends_the_recording_not_the_pipeline():
    class _Full:
        path = "x.mcap"

        def __getattr__(self, name):
            def fail(*a, **k):
                raise OSError(28, "No space left on device")
            return fail

    p = _pipeline(0.0)
    p.recorder = _Full()
    for k in range(3):
        p.on_mavlink(_Event(100.0 + k * 0.01, {"time_boot_ms": 10 * k, "q1": 1.0, "q2": 0.0, "q3": 0.0, "q4": 0.0}))
    assert p.recorder is None and p.recording_error.errno == 28 and p.attitude_samples == 3


def test_delivery_lag_against_the_board_schedule():
    from mifly.field.send_gate import DeliveryLag

    d = DeliveryLag(0.01)
    assert d.update(65534, 1.000) == 0.0
    assert d.update(65535, 1.0105) == pytest.approx(0.0005)
    assert d.update(0, 1.020) == pytest.approx(0.0)  # the counter wrapped
    assert d.update(3, 1.300) == pytest.approx(0.25)  # frame 3 was due at 1.05
    assert d.update(10, 1.301) == pytest.approx(0.181)  # frames 4–9 dropped; still late
    d.reset()
    assert d.update(0, 5.0) == 0.0
