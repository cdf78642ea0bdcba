"""The IMU–radar filter in the live loop (``mifly run/rehearse --method ekf``; mifly.core.ekf.live,
mifly.field.live_filter): the step rule and its replay, outages of one and of both radars, the recorded steps and
poses, ``mifly localize --method ekf`` reproducing the live poses bit for bit, the summary's ``ekf`` object.

One short rehearsal (module fixture) serves every end-to-end test; the rest run the core on the seeded synthetic
flight of tests/test_ekf.py. No sleeps: the rehearsal ends by its own length, every read has a timeout.
"""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.core.ekf import ImuRadarFilter
from mifly.core.ekf.live import (LiveFilter, LiveFilterConfig, LiveFilterSettings, observe_frame, pose_record,
                                 replay, step_record)
from mifly.core.fix import NoFix
from test_cli_radar import run
from test_ekf import simulated_world, synthetic_observations

HORIZON_S = 0.03


@pytest.fixture(scope="module")
def world():
    return simulated_world()


def drive(world, drop=None, drop_radar=None, delay_obs_s=0.012, cpu_clock=None):
    """The synthetic flight through a LiveFilter as a live loop would see it (IMU 2 ms, observations
    ``delay_obs_s``, attitude 3 ms after their instants; the horizon at 30 ms), recording every step. Observations of
    ``drop_radar`` (None: both) within ``drop`` (host s) are left out — their frames never come."""
    scenario, traj, inertial, attitude = world
    cal = scenario.true_calibration
    off = cal.imu_time_offset_s
    obs = synthetic_observations(scenario, traj, seed=1)
    if drop is not None:
        obs = [o for o in obs if not (drop[0] <= o.t_s < drop[1] and drop_radar in (None, o.radar))]
    S = inertial.samples
    ev = [(S.t_s[k] - off + 0.002, 1, ("imu", float(S.t_s[k]), S.gyro_rad_s[k], S.accel_m_s2[k]))
          for k in range(len(S))]
    ev += [(o.t_s + delay_obs_s, 0, ("obs", (o.radar, i), o)) for i, o in enumerate(obs)]
    Ra = attitude.rotation_at(attitude.t_s)
    ev += [(attitude.t_s[k] - off + 0.003, 2, ("att", float(attitude.t_s[k]), Ra[k])) for k in range(len(Ra))]
    ev.sort(key=lambda e: (e[0], e[1]))
    live = LiveFilter(ImuRadarFilter(cal), cpu_clock=cpu_clock)
    poses, steps = [], []
    for t_arr, _, e in ev:
        if e[0] == "imu":
            steps.append(step_record("imu", e[1], e[2], e[3]))
            live.imu(e[1], e[2], e[3], drain=False)
        elif e[0] == "obs":
            steps.append(step_record("obs", e[1][0], e[1][1], 0, e[2].t_s))
            live.observation(e[1], e[2], e[2].t_s, drain=False)
        else:
            steps.append(step_record("att", e[1], e[2]))
            live.attitude(e[1], e[2], drain=False)
        steps.append(step_record("drn"))
        poses += live.drain()
        oldest, limit = live.oldest_waiting(), t_arr + off - HORIZON_S
        if oldest is not None and oldest <= limit:
            steps.append(step_record("exp", limit))
            poses += live.expire(limit)
    return poses, steps, obs, live


def test_a_pose_per_radar_frame_and_the_replay_is_identical(world):
    scenario, traj, _, _ = world
    poses, steps, obs, live = drive(world)
    frames = [p for p in poses if p.source in ("H", "V")]
    assert len(frames) == len(obs)                               # one output per radar frame, none invented
    valid = [p for p in poses if p.valid]
    assert len(valid) >= len(obs) - 3                            # all but the frames before the H/V pair
    t = np.array([p.t_s for p in valid])
    assert np.all(np.diff(t) > 0)                                # each a new instant: never one sent twice
    e = np.linalg.norm(np.array([p.position_m for p in valid]) - traj.pose(t)[0], axis=1)
    assert np.percentile(e[t > 1.0], 90) < 0.03
    assert sum(p.reset for p in poses) == 1 and valid[0].reset  # the first pose is the one discontinuity
    h = live.health()
    assert h["rejected"] == 0 and h["initializations"] == 1 and 0 < h["test_ratio"]["p50"] < h["test_ratio"]["p99"]
    # the same steps through a fresh filter: the same poses, bit for bit
    by_key = {(o.radar, i): o for i, o in enumerate(obs)}
    again = replay(LiveFilter(ImuRadarFilter(scenario.true_calibration)), steps,
                   lambda radar, index, fn, t: by_key[(radar, index)])
    assert len(again) == len(poses)
    assert all(json.dumps(pose_record(a)) == json.dumps(pose_record(b)) for a, b in zip(poses, again))


def test_one_radar_out_poses_continue_with_the_covariance_growing(world):
    poses, _, _, _ = drive(world, drop=(2.5, 3.5), drop_radar="H")
    inside = [p for p in poses if 2.55 < p.t_s < 3.5]
    assert inside and all(p.valid and p.source in ("V", "coast") for p in inside)
    assert not any(p.reset for p in poses if p.t_s > 1.0)      # no discontinuity: the filter went on
    before = np.mean([p.position_sigma_m for p in poses if 2.3 < p.t_s < 2.5 and p.valid])
    assert max(p.position_sigma_m for p in inside) > 1.05 * before


def test_both_radars_out_poses_stop_at_the_bound_and_resume_with_a_reset(world):
    poses, _, _, live = drive(world, drop=(2.5, 3.5))
    inside = [p for p in poses if 2.5 < p.t_s < 3.5]
    assert inside and all(p.source == "coast" for p in inside)   # from the IMU alone, every coast_pose_period_s
    sig = [p.position_sigma_m for p in inside]
    assert all(b >= a for a, b in zip(sig, sig[1:]))             # the covariance grows while coasting
    valid = [p for p in inside if p.valid]
    stopped = [p for p in inside if not p.valid]
    assert valid and stopped and max(p.t_s for p in valid) < min(p.t_s for p in stopped)
    bound = LiveFilterConfig().max_coast_sigma_m
    assert all("above the 1 cm bound" in p.reason for p in stopped)
    first = stopped[0]
    assert np.sqrt(first.position_sigma_m ** 2 - valid[0].position_sigma_m ** 2) > 0.9 * bound
    after = [p for p in poses if p.t_s >= 3.5 and p.valid]
    assert after[0].reset and after[0].reason.startswith("resumed after")
    assert not any(p.reset for p in after[1:])
    assert live.health()["above_bound"] == len(stopped)


def test_an_observation_behind_the_filter_time_gets_its_pose_at_the_next_sample(world):
    # every observation 60 ms late: the IMU runs ahead of them (horizon), each is applied behind the filter time
    poses, _, obs, live = drive(world, delay_obs_s=0.06)
    valid = [p for p in poses if p.valid]
    t = np.array([p.t_s for p in valid])
    assert np.all(np.diff(t) > 0) and len([p for p in poses if p.source in ("H", "V")]) == len(obs)
    # one more, behind the filter time: applied, its pose waits for the next sample — and is counted as waiting
    # (the end of a run may come first: its frame then never gets a pose, and the summary says so)
    assert live.health()["frames_waiting"] == 0
    last = obs[-1]
    live.observation((last.radar, len(obs)), last, float(last.t_s), drain=False)
    assert live.expire(float(last.t_s)) == [] and live.health()["frames_waiting"] == 1
    t_end = live.oldest_waiting() + 0.03  # the IMU samples already queued, then one more, all at the horizon
    more = live.imu(t_end, np.zeros(3), np.array([0.0, 0.0, 9.81]), drain=False) + live.expire(t_end)
    assert [p.frame for p in more if p.source in ("H", "V")] == [(last.radar, len(obs))]
    assert live.health()["frames_waiting"] == 0


def test_bad_input_names_the_parameter(world):
    scenario = world[0]
    live = LiveFilter(ImuRadarFilter(scenario.true_calibration))
    with pytest.raises(ValueError, match="frame"):
        live.observation(("X", 0), NoFix(0.0, "none", "H"), 0.0)
    with pytest.raises(ValueError, match="t_s"):
        live.imu(float("nan"), [0, 0, 0], [0, 0, 9.81])
    with pytest.raises(ValueError, match="max_coast_sigma_m"):
        LiveFilterConfig(max_coast_sigma_m=0.0)
    with pytest.raises(ValueError, match="horizon_s"):
        LiveFilterSettings(horizon_s=-1.0)
    with pytest.raises(ValueError, match="filt"):
        LiveFilter("not a filter")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.none(), st.integers(), st.text(max_size=3),
                          st.lists(st.one_of(st.sampled_from(["imu", "att", "obs", "exp", "drn", "x"]), st.floats(),
                                             st.integers(), st.text(max_size=2)), max_size=12)), max_size=6))
def test_malformed_recorded_steps_are_refused_naming_the_step(steps):
    live = LiveFilter(ImuRadarFilter())
    try:
        replay(live, steps, lambda radar, index, fn, t: NoFix(0.0, "no frame", "H"))
    except ValueError as exc:
        assert "steps[" in str(exc) or "must be" in str(exc)


def test_settings_round_trip_through_json():
    s = LiveFilterSettings(horizon_s=0.05, live=LiveFilterConfig(max_coast_sigma_m=0.02))
    back = LiveFilterSettings.from_json(json.loads(json.dumps(s.to_json())))
    assert back == s
    with pytest.raises(ValueError, match="ekf settings"):
        LiveFilterSettings.from_json({"filter": {"no_such_field": 1}})


def test_a_refused_frame_is_a_nofix_saying_so():
    class Refusing:
        def observe(self, radar, frame):
            raise ValueError("frame has 3 chirps, expected 16")

    class Frame:
        timestamp_s = 12.5

    out = observe_frame(Refusing(), "V", Frame())
    assert isinstance(out, NoFix) and out.t_s == 12.5 and "localizer refused the frame" in out.reason


# ---------------------------------------------------------------------------------------------- end to end
#: what the live view's filter hook was given in ``live_run``: (t_s, position_m, R_df_a, sent) per pose
VIEW_FILTER_POSES: list = []


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """One short rehearsal with --method ekf (HIGHRES_IMU implied at 200 Hz) and a 1 s pull of the H radar,
    recorded: (its JSON, the recording's path)."""
    from unittest import mock

    import mifly.field.live_view as lv

    rec = tmp_path_factory.mktemp("live_ekf") / "flight.mcap"
    out = io.StringIO()
    seen = []

    class Counted(lv.FoxgloveView):  # the live view's filter hook, as the pipeline calls it
        def on_filter_pose(self, t_s, position_m, R_df_a, sent):
            seen.append((t_s, np.array(position_m), np.array(R_df_a), sent))
            super().on_filter_pose(t_s, position_m, R_df_a, sent)

    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc, \
            mock.patch.object(lv, "FoxgloveView", Counted):
        from mifly.cli.main import main
        main(["rehearse", "--seconds", "4", "--seed", "2", "--method", "ekf", "--unplug-at", "1.5", "--outage-s", "1",
              "--record", str(rec), "--foxglove", "0", "--filter-param", "reinit_after_rejections=12", "--json"])
    assert exc.value.code in (0, 12)  # 12: a loaded host fell behind (counted)
    VIEW_FILTER_POSES[:] = seen
    return json.loads(out.getvalue()), str(rec)


def test_rehearse_ekf_sends_a_pose_per_radar_frame_with_its_health(live_run):
    s, rec = live_run
    assert set(s) == {"seconds", "pairs", "fixes", "sent", "stale_sent", "resets", "errors", "latency_ms", "record",
                      "stages_ms", "attitude", "behind", "nofix", "mavlink", "velocity", "output", "priority",
                      "imu", "ekf", "gc", "cpus", "live_view"}  # live_view: the run streams to a Foxglove view
    assert s["imu"]["requested_hz"] == 200.0 and s["imu"]["received"] > 0
    e = s["ekf"]
    assert {"test_ratio", "accepted", "rejected", "initializations", "filter_resets", "consistency", "frames",
            "cpu_us", "imu_samples", "valid", "poses"} <= set(e)
    assert e["consistency"]["state"] in ("consistent", "underconfident", "overconfident", "unknown")
    assert e["frames"] == s["pairs"] and e["imu_samples"] > 100
    # a pose per radar frame: every valid one sent; the rest counted by reason (a loaded host delivers frames late:
    # "stale: frame …", then the covariance bound — never a stale pose sent)
    assert s["stale_sent"] == 0 and s["sent"] == e["valid"] == s["fixes"] and s["sent"] >= 0.5 * s["pairs"]
    # (a run may stop with its last frames still waiting for an IMU sample past them: they get no pose)
    assert e["poses"] >= e["frames"] - e["frames_waiting"] and sum(s["nofix"].values()) == e["poses"] - e["valid"]
    assert s["velocity"]["sent"] == s["sent"]                      # each with the filter's velocity
    assert s["errors"]["3d"]["p50"] < 0.03
    assert e["cpu_us"]["per_imu_sample"]["n"] == e["imu_samples"]


def test_filter_params_are_flown_recorded_and_overridable_offline(live_run, capsys):
    from mifly.flight_recording import FlightRecordingReader

    _, rec = live_run
    md = FlightRecordingReader(rec).metadata()
    assert md["ekf"]["filter"]["reinit_after_rejections"] == 12  # rehearse --filter-param, as flown
    assert md["ekf"]["imu_noise_source"] == "calibration"  # no IMU noise field among them
    code, out, err = run(["localize", rec, "--filter-param", "gyro_noise_density=0.002", "--json"], capsys)
    assert code in (None, 0), err
    s = json.loads(out)
    assert s["method"] == "ekf" and s["filter_overrides"] == {"gyro_noise_density": 0.002}
    assert s["imu_noise"]["source"] == "filter-param" and s["imu_noise"]["gyro_noise_density"] == 0.002
    assert s["live_filter"]["differing"] > 0  # a what-if replay: not the live poses any more


def test_filter_params_are_parsed_by_the_field_s_type_and_checked():
    import click

    from mifly.cli.run import parse_filter_params

    assert parse_filter_params(["measurement_variance_scale=2", "attitude_sigma_rad=0.005,0.005,0.01",
                                "use_radial_velocity=false", "consistency_window=50", "attitude_axes=yaw",
                                "measurement_variance_scale=3"]) == {
        "measurement_variance_scale": 3.0, "attitude_sigma_rad": (0.005, 0.005, 0.01), "use_radial_velocity": False,
        "consistency_window": 50, "attitude_axes": "yaw"}
    for bad, needle in (("nope=1", "NAME must be one of"), ("x", "NAME=VALUE"),
                        ("measurement_variance_scale=abc", "takes a number"),
                        ("use_radial_velocity=2", "true or false"),
                        ("attitude_sigma_rad=1,2", "attitude_sigma_rad"),
                        ("measurement_variance_scale=-1", "measurement_variance_scale")):
        with pytest.raises(click.BadParameter, match=needle):
            parse_filter_params([bad])


def test_filter_params_without_the_filter_are_a_usage_error(capsys):
    for argv in (["rehearse", "--seconds", "2", "--filter-param", "measurement_variance_scale=2"],
                 ["localize", "/nonexistent.mcap", "--method", "single", "--filter-param",
                  "measurement_variance_scale=2"]):
        code, out, err = run(argv, capsys)
        assert code == 2 and err.count("\n") == 1 and "--filter-param sets the IMU-radar filter" in err


def test_the_live_view_gets_every_filter_pose_sent(live_run):
    s, _ = live_run
    seen = VIEW_FILTER_POSES
    assert sum(1 for *_, sent in seen if sent) == s["ekf"]["fallback"]["sent"]["filter"] > 0
    t = np.array([x[0] for x in seen])
    assert np.all(np.diff(t) >= 0)
    for _, p, R, _sent in seen:
        assert p.shape == (3,) and -5.0 < p[1] < 0.0 and np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_the_other_radar_carries_the_poses_through_a_pull(live_run):
    from mifly.flight_recording import FlightRecordingReader

    s, rec = live_run
    r = FlightRecordingReader(rec)
    ev = {e["kind"]: e["t_s"] for e in r.events()}
    a, b = ev["radar-silent"], ev["radar-resumed"]
    poses = r.ekf_poses()
    inside = [p for p in poses if a < p["t_s"] < b - 0.05]
    assert all(p["source"] != "H" for p in inside)
    sent = [p for p in inside if p["sent"]]
    assert len(sent) > 10 and all(p["valid"] for p in sent)    # the V radar and the IMU carried on
    # the pull is no discontinuity for the filter: no reset_counter change is the pulled radar's silence or
    # reconnect (the send gate's reasons "radar H silent" / "radar H reconnected"). A reset because dead reckoning
    # outgrew its bound ("… since the last radar update") is another cause: on a loaded machine the V frames can
    # come too late to use, and the filter then says so rather than send a drifting pose.
    import re
    assert not [ev for ev in r.events() if ev["kind"] == "reset" and re.search(r"radar [HV] (silent|reconnected)",
                                                                                ev["detail"])]
    before = [p["position_sigma_m"] for p in poses if a - 0.4 < p["t_s"] < a - 0.25 and p["valid"]]
    assert max(p["position_sigma_m"] for p in sent) > 1.05 * np.mean(before)


def test_localize_replays_the_live_filter_bit_for_bit(live_run, capsys, tmp_path):
    from mifly.flight_recording import FlightRecordingReader
    from mifly.offline.poses_csv import read_poses_csv

    s, rec = live_run
    code, out, err = run(["localize", rec, "--method", "ekf", "-o", str(tmp_path / "p.csv"), "--json"], capsys)
    assert code == 0, err
    j = json.loads(out)
    lf = j["live_filter"]
    recorded = FlightRecordingReader(rec).ekf_poses()
    assert lf["replayed"] and lf["poses"] == lf["recorded"] == lf["identical"] == len(recorded) and lf["differing"] == 0
    rows = read_poses_csv(tmp_path / "p.csv")
    assert len(rows) == len(recorded)
    for row, p in zip(rows, recorded):
        assert row["t_s"] == p["t_s"]
        if p["valid"]:
            assert [row["x_m"], row["y_m"], row["z_m"]] == p["position_m"]
            assert [row["vx_m_s"], row["vy_m_s"], row["vz_m_s"]] == p["velocity_m_s"]
    assert j["valid"] == sum(p["valid"] for p in recorded)
    # the sent poses are the ones the flight controller received (the same count)
    assert sum(p["sent"] for p in recorded) == s["sent"]


def test_method_is_refused_with_a_site_and_when_unknown(capsys):
    code, out, err = run(["rehearse", "--method", "kalman"], capsys)
    assert code == 2 and "--method" in err and "Traceback" not in err
    code, out, err = run(["run", "--radar-h", "/dev/null-h", "--radar-v", "/dev/null-v", "--mavlink",
                          "udpin:127.0.0.1:9", "--site", "site.yaml", "--method", "ekf"], capsys)
    assert code == 2 and "--method ekf" in err and "--site" in err and len(err.strip().splitlines()) == 1


def test_a_stalled_imu_stream_is_never_extrapolated(world):
    # the IMU samples stop for 0.5 s while the frames go on: those frames' poses are invalid, saying why
    import types

    from mifly.core.ekf import InertialSamples

    scenario, traj, inertial, attitude = world
    S = inertial.samples
    off = scenario.true_calibration.imu_time_offset_s
    keep = ~((S.t_s - off >= 2.0) & (S.t_s - off < 2.5))
    samples = InertialSamples(S.t_s[keep], S.gyro_rad_s[keep], S.accel_m_s2[keep])
    poses, _, _, live = drive((scenario, traj, types.SimpleNamespace(samples=samples), attitude))
    inside = [p for p in poses if 2.1 < p.t_s < 2.45 and p.source in ("H", "V")]
    assert inside and not any(p.valid for p in inside)
    assert all("IMU stream stalled" in p.reason for p in inside)
    assert live.health()["imu_stalled"] >= len(inside)
    after = [p for p in poses if p.t_s > 2.5 and p.valid]
    assert after and after[0].reset and not any(p.reset for p in after[1:])


def test_the_status_shows_the_filter_health_and_an_untrusted_covariance():
    from mifly.cli.run import ekf_line, status_lines

    e = {"valid": 3, "poses": 4, "imu_samples": 10, "frames": 4, "test_ratio": {"p50": 0.1, "p99": 0.5},
         "accepted": 3, "rejected": 1, "initializations": 1, "filter_resets": 0,
         "consistency": {"state": "overconfident", "trusted": False}}
    s = {"radars": {}, "fixes": 3, "pairs": 4, "sent": 3, "resets": 1, "reset_counter": 1, "last_pose": None,
         "link": {"up": True, "reason": "ok"}, "latency_ms": {"p50": 1.0, "p99": 2.0}, "nofix": {}, "ekf": e}
    line = [x for x in status_lines(s) if x.startswith("ekf:")]
    assert line and "test ratio p50 0.10 p99 0.50" in line[0] and "1 rejected" in line[0]
    assert "COVARIANCE NOT TRUSTED" in line[0]
    assert "consistency overconfident" in ekf_line(e)
    assert not [x for x in status_lines({**s, "ekf": None}) if x.startswith("ekf:")]  # single: as before


def test_localize_refuses_live_steps_naming_a_frame_the_recording_lacks(tmp_path, capsys):
    import numpy as np_

    from mifly.core.calibration_record import Calibration
    from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
    from radar_hal.config import ChirpConfig
    from radar_hal.protocol import encode_frame_message

    cfg = ChirpConfig()
    path = tmp_path / "bad.mcap"
    w = FlightRecordingWriter(path, radars={"H": radar_config_from_chirp(cfg), "V": radar_config_from_chirp(cfg)},
                              settings={"calibration": Calibration.identity().to_dict(), "method": "ekf",
                                        "ekf": LiveFilterSettings().to_json(),
                                        "f_mod_hz": {"H": 40000.0, "V": 66000.0}, "heading_deg": 0.0},
                              fsync_interval_s=None, ekf=True)
    codes = np_.random.default_rng(1).integers(0, 4096, (cfg.chirps_per_frame, 2, 2, cfg.samples_per_chirp),
                                               dtype=np_.uint16)
    w.write_frame("H", encode_frame_message(0, codes), 100.004, 0, timestamp_s=100.0)
    w.write_ekf_steps(100.01, [step_record("imu", 100.0, [0, 0, 0], [0, 0, 9.81]),
                               step_record("obs", "V", 7, 7, 100.0)])
    w.close()
    code, out, err = run(["localize", str(path), "--method", "ekf"], capsys)
    assert code == 9 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "radar V's frame 7" in err


def test_status_and_summary_lines_say_when_single_shot_fixes_are_sent():
    from mifly.cli.run import ekf_line, ekf_status

    e = {"valid": 10, "poses": 12, "imu_samples": 400, "test_ratio": {"p50": 0.5, "p99": 2.0},
         "consistency": {"state": "overconfident", "trusted": False},
         "fallback": {"state": "single", "sent": {"filter": 3, "single": 9}, "seconds": 1.25, "switches": 1,
                      "switch_resets": 0}}
    for line in (ekf_status(e), ekf_line(e)):
        assert "sending SINGLE-SHOT FIXES (fallback); sent 3 filter / 9 single-shot, 1.2 s in fallback" in line
    back = dict(e, fallback=dict(e["fallback"], state="filter"))
    assert "sending filter;" in ekf_status(back)
    assert "sending" not in ekf_status({k: v for k, v in e.items() if k != "fallback"})
