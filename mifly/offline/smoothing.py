"""Method "ekf" over a flight recording (``mifly localize --method ekf [--smooth]``): the recording's gyro and
accelerometer samples, its radar observations and attitude through :class:`mifly.core.ekf.ImuRadarFilter`, optionally
the fixed-interval RTS smoother (:mod:`mifly.core.ekf.smoother`), and the poses CSV rows (hw_docs/fusion.md §8).

Inertial samples: the flight controller's HIGHRES_IMU messages in the recording's ``/mavlink/rx`` (body FRD, rad/s
and m/s² specific force, stamped ``time_usec`` on the flight controller's clock), turned into the body frame ``df``
(``x_df = y_frd``, ``y_df = x_frd``, ``z_df = −z_frd``, hw_docs/frames.md §10) and put on the attitude's clock
through the recorded attitude samples' own ``t_fc_s`` → ``t_s`` pairs (the TIMESYNC mapping the live run used).
A recording without them has no inertial data and the method cannot run (:func:`inertial_from_recording` says so).

Every row carries the filter's consistency monitor (``consistency``: consistent / overconfident / underconfident /
unknown, ``nis_window``: the windowed mean NIS per degree of freedom; hw_docs/fusion.md §9). Where it finds the
covariance overconfident, :func:`track_rows` given the recording's single-shot fixes (``fallback``) puts those fixes
in place of the filter's rows (``method`` "single"): the consumer falls back to single-shot fixes.
"""
from __future__ import annotations

import numpy as np

from mifly.core.ekf import CONSISTENCY_STATES, FilterTrack, ImuRadarFilter, InertialSamples
from mifly.core.ekf.consistency import OVERCONFIDENT
from mifly.core.ekf.smoother import smooth_track
from mifly.core.fix import PoseFix, RadarObservation
from mifly.core.frames import RADAR_NAMES
from mifly.core.validate import check_range
from mifly.offline.poses_csv import row_from_fix_record

__all__ = ["NoInertialData", "inertial_from_recording", "inertial_from_mavlink", "ekf_tracks", "track_rows",
           "consistency_summary", "FRD_TO_DF", "replay_live_filter", "live_pose_rows", "compare_live_poses",
           "live_output_rows", "compare_live_outputs"]

#: ``v_df = FRD_TO_DF @ v_frd`` (swap forward and right, flip down to up; a proper rotation).
FRD_TO_DF = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: the poses CSV's covariance columns (position; velocity) and the upper-triangle entries (i, j) each holds
_POS_COV_KEYS = ("cov_xx_m2", "cov_xy_m2", "cov_xz_m2", "cov_yy_m2", "cov_yz_m2", "cov_zz_m2")
_VEL_COV_KEYS = ("cov_vxx_m2_s2", "cov_vxy_m2_s2", "cov_vxz_m2_s2", "cov_vyy_m2_s2", "cov_vyz_m2_s2", "cov_vzz_m2_s2")
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
_IMU_FIELDS = ("time_usec", "xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro")


class NoInertialData(ValueError):
    """The recording holds no gyro/accelerometer samples the filter can use; the message says what is missing."""


def inertial_from_mavlink(messages, attitude_samples: list[dict]) -> InertialSamples:
    """Inertial samples (body frame ``df``, the attitude's clock) from HIGHRES_IMU messages.

    Args:
        messages: recorded MAVLink messages (``.decoded``: pymavlink ``to_dict()`` with ``mavpackettype``).
        attitude_samples: the recording's ``/imu/attitude`` samples (``t_fc_s``, ``t_s``), the clock mapping.
    Raises NoInertialData naming what is missing.
    """
    rows = []
    for m in messages:
        d = getattr(m, "decoded", None)
        if not d or d.get("mavpackettype") != "HIGHRES_IMU":
            continue
        if any(not isinstance(d.get(k), (int, float)) for k in _IMU_FIELDS):
            continue
        rows.append([float(d[k]) for k in _IMU_FIELDS])
    if len(rows) < 2:
        raise NoInertialData("no gyro/accelerometer samples (HIGHRES_IMU messages) in the recording's MAVLink "
                             f"traffic ({len(rows)} found)")
    pairs = [(float(s["t_fc_s"]), float(s["t_s"])) for s in attitude_samples
             if isinstance(s.get("t_fc_s"), (int, float)) and isinstance(s.get("t_s"), (int, float))]
    if len(pairs) < 2:
        raise NoInertialData("no attitude samples with flight-controller stamps (t_fc_s) to put the HIGHRES_IMU "
                             "samples on the recording's clock")
    a = np.array(rows)
    t_fc = a[:, 0] * 1e-6
    fc, host = np.array(pairs).T
    order = np.argsort(fc, kind="stable")
    fc, host = fc[order], host[order]
    keep = np.concatenate([[True], np.diff(fc) > 0])
    fc, host = fc[keep], host[keep]
    slope, icpt = np.polyfit(fc, host, 1) if len(fc) >= 2 else (1.0, host[0] - fc[0])
    t = np.where((t_fc >= fc[0]) & (t_fc <= fc[-1]), np.interp(t_fc, fc, host), slope * t_fc + icpt)
    order = np.argsort(t, kind="stable")
    t, a = t[order], a[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, a = t[keep], a[keep]
    if len(t) < 2:
        raise NoInertialData("fewer than 2 HIGHRES_IMU samples with distinct times")
    accel = a[:, 1:4] @ FRD_TO_DF.T
    gyro = a[:, 4:7] @ FRD_TO_DF.T
    return InertialSamples(t, gyro, accel)


def inertial_from_recording(reader) -> InertialSamples:
    """:func:`inertial_from_mavlink` over a ``FlightRecordingReader``'s received MAVLink and attitude samples."""
    return inertial_from_mavlink(reader.mavlink("rx"), reader.imu_samples())


def ekf_tracks(observations: list, inertial: InertialSamples, attitude, calibration, config, chirp_configs: dict,
               smooth: bool) -> tuple[FilterTrack, FilterTrack | None]:
    """``(filtered, smoothed or None)``: the filter over the observations (both radars, any order), the inertial
    samples and the attitude log, each observation's Doppler row at its own variance (``chirp_configs``)."""
    filt = ImuRadarFilter(calibration, config, {n: chirp_configs[n] for n in RADAR_NAMES})
    track = filt.run([o for o in observations if isinstance(o, RadarObservation)], inertial, attitude,
                     keep_smoother_data=smooth)
    return track, (smooth_track(track) if smooth else None)


def track_rows(track: FilterTrack, imu_time_offset_s: float, rate_hz: float, method: str, *,
               fallback=None) -> list[dict]:
    """Poses CSV rows (``mifly.offline.poses_csv``) from a track, one every ``round(imu rate / rate_hz)`` IMU
    samples: ``t_s`` on the recording's host clock (``t_imu − imu_time_offset_s``), position, quaternion, status
    (``fix``, or ``nofix:`` why the filter had no valid output), the position covariance (``cov_*_m2``), the
    velocity ``vx_m_s, vy_m_s, vz_m_s`` and its covariance ``cov_vxx_m2_s2 … cov_vzz_m2_s2`` (anchor frame),
    ``method`` (``ekf`` or ``ekf-smoothed``), and the consistency monitor's ``consistency`` and ``nis_window`` at
    that row (when the track has them).

    ``fallback``: the recording's single-shot fixes — a list of ``PoseFix`` or fix records (``status`` "fix",
    ``t_s``, ``position_m``, ``quat_wxyz``, ``covariance_m2``; NoFix records are skipped), or a callable returning
    one, called only if needed — for the rows where the monitor finds the filter's covariance overconfident: each
    run of such rows is replaced by the fixes stamped within it (``method`` "single", their own ``t_s``, position,
    attitude and covariance, ``consistency`` still "overconfident"), or, with none there, by ``nofix:`` rows saying
    so. Without ``fallback`` those rows stay the filter's, and their ``consistency`` says not to trust them.
    """
    n = len(track.t_s)
    if n == 0:
        return []
    check_range(rate_hz, "rate_hz", 0.0, None, lo_open=True)
    dt = float(np.median(np.diff(track.t_s))) if n > 1 else 1.0
    step = max(1, int(round(1.0 / (rate_hz * dt))))
    rows = []
    untrusted = []
    for k in range(0, n, step):
        row = {"t_s": float(track.t_s[k] - imu_time_offset_s)}
        if track.valid[k]:
            row.update(zip(("x_m", "y_m", "z_m"), map(float, track.position_m[k])))
            row.update(zip(("qw", "qx", "qy", "qz"), map(float, track.quat_wxyz[k])))
            row["status"] = "fix"
            P = track.covariance[k]
            row.update({key: float(P[i, j]) for key, (i, j) in zip(_POS_COV_KEYS, _UPPER)})
            row.update(zip(("vx_m_s", "vy_m_s", "vz_m_s"), map(float, track.velocity_m_s[k])))
            row.update({key: float(P[3 + i, 3 + j]) for key, (i, j) in zip(_VEL_COV_KEYS, _UPPER)})
        elif np.isnan(track.position_m[k, 0]):
            row["status"] = "nofix:filter not initialized (waiting for an H/V pair and the attitude)"
        else:
            row["status"] = "nofix:filter coasting beyond max_coast_s (no radar update)"
        row["method"] = method
        if track.consistency is not None:
            row["consistency"] = CONSISTENCY_STATES[int(track.consistency[k])]
            row["nis_window"] = float(track.nis_window[k])
        untrusted.append(bool(track.valid[k] and track.consistency is not None
                              and track.consistency[k] == OVERCONFIDENT))
        rows.append(row)
    if fallback is None or not any(untrusted):
        return rows
    fixes = _fallback_fixes(fallback() if callable(fallback) else fallback)
    t_fix = np.array([f["t_s"] for f in fixes], dtype=float)
    out = []
    i = 0
    while i < len(rows):
        if not untrusted[i]:
            out.append(rows[i])
            i += 1
            continue
        j = i
        while j < len(rows) and untrusted[j]:
            j += 1
        t0 = rows[i]["t_s"]
        t1 = rows[j]["t_s"] if j < len(rows) else rows[-1]["t_s"] + step * dt
        inside = np.nonzero((t_fix >= t0) & (t_fix < t1))[0]
        extra = {"consistency": rows[i]["consistency"]}
        if inside.size:
            out.extend({**fixes[m], "method": "single", **extra, "nis_window": rows[i]["nis_window"]}
                       for m in inside)
        else:
            out.extend({"t_s": r["t_s"], "status": "nofix:filter covariance overconfident (consistency monitor) and no "
                        "single-shot fix to fall back to", "method": method, **extra, "nis_window": r["nis_window"]}
                       for r in rows[i:j])
        i = j
    return out


def _fallback_fixes(fixes) -> list[dict]:
    """Poses CSV rows of the single-shot fixes (PoseFix or fix records), NoFix skipped, in time order."""
    if not isinstance(fixes, (list, tuple)):
        raise ValueError(f"fallback must be a list of single-shot fixes (or a callable giving one), got "
                         f"{type(fixes).__name__}")
    out = []
    for i, f in enumerate(fixes):
        if isinstance(f, PoseFix):
            cov = np.asarray(f.covariance_m2, dtype=float)
            row = {"t_s": float(f.t_s), "status": "fix"}
            row.update(zip(("x_m", "y_m", "z_m"), map(float, f.position_m)))
            row.update(zip(("qw", "qx", "qy", "qz"), map(float, f.quat_wxyz)))
            row.update({k: float(cov[i_, j_]) for k, (i_, j_) in zip(_POS_COV_KEYS, _UPPER)})
        elif isinstance(f, dict) and "status" in f and "t_s" in f:
            if f["status"] != "fix":
                continue
            row = row_from_fix_record(f)
            row.pop("sent", None)
            row.pop("reset_counter", None)
        elif hasattr(f, "reason") and hasattr(f, "t_s"):  # a NoFix
            continue
        else:
            raise ValueError(f"fallback[{i}] must be a PoseFix or a fix record, got {type(f).__name__}")
        out.append(row)
    out.sort(key=lambda r: r["t_s"])
    return out


def consistency_summary(track: FilterTrack) -> dict:
    """The consistency monitor over a run, for a summary: ``{"rows": {state: count of valid rows}, "untrusted":
    valid rows found overconfident, "worst": the verdict with the largest windowed NIS in words ("" if none)}``."""
    if not isinstance(track, FilterTrack):
        raise ValueError(f"track must be a FilterTrack, got {type(track).__name__}")
    if track.consistency is None:
        return {"rows": {}, "untrusted": 0, "worst": ""}
    codes = track.consistency[track.valid]
    counts = {name: int(np.sum(codes == i)) for i, name in enumerate(CONSISTENCY_STATES)}
    worst = max((v for v in track.verdicts or [] if v.state != "unknown"), key=lambda v: v.mean_per_dof, default=None)
    return {"rows": counts, "untrusted": counts["overconfident"], "worst": "" if worst is None else worst.reason}


# --- the live filter's recorded steps (mifly run --method ekf) ----------------------------------------------------
def replay_live_filter(reader, localizer, chirp_configs: dict, settings, calibration=None, *, fix=None):
    """``(outputs, live_filter, rule)``: the live IMU–radar filter's recorded steps (``reader.ekf_steps()``) through
    :func:`mifly.core.ekf.live.replay_outputs` with ``settings`` (a :class:`~mifly.core.ekf.live.LiveFilterSettings`,
    the recorded one unless the caller changed it) and its fallback rule, each ``obs`` step's observation recomputed
    from the recorded frame by ``localizer`` as live (:func:`~mifly.core.ekf.live.observe_frame`), each ``fix``
    step's single-shot fix by ``fix(FixStep, obs_h, obs_v)`` (None: the fallback's fixes are not replayed). The
    same steps, settings, calibration and frames give the live outputs bit for bit — the filter's poses and the
    fallback's fixes, each with the rule's choice. ValueError when a step names a frame the recording does not
    hold."""
    from mifly.core.ekf.fallback import FallbackRule
    from mifly.core.ekf.live import LiveFilter, observe_frame, replay_outputs

    frames = {n: list(reader.recorded_frames(n)) for n in RADAR_NAMES}
    cal = calibration if calibration is not None else localizer.calibration

    def observe(radar, index, frame_number, t_frame_s):
        got = frames.get(radar) or []
        if not 0 <= index < len(got) or got[index].frame_number != frame_number:
            raise ValueError(f"the live filter's step names radar {radar}'s frame {index} (number {frame_number}), "
                             "which the recording does not hold")
        return observe_frame(localizer, radar, got[index].frame)

    live = LiveFilter(ImuRadarFilter(cal, settings.filter, {n: chirp_configs[n] for n in RADAR_NAMES}),
                      settings.live)
    rule = FallbackRule(settings.fallback)
    return replay_outputs(live, reader.ekf_steps(), observe, rule=rule, fix=fix), live, rule


def live_output_rows(outputs, velocities: dict | None = None) -> list[dict]:
    """Poses CSV rows of a replay's outputs in order (:func:`replay_live_filter`): each filter pose as
    :func:`live_pose_rows` makes it, and each single-shot fix of the fallback (``method`` "single", ``source``
    "single"), with ``output``: ``filter`` / ``single`` when the fallback rule passed it on to the send gate,
    ``held`` for a valid filter pose held in the fallback, empty otherwise — the rows whose ``output`` is set are
    the stream the live run sent (less what the send gate refused: the recording's ``sent``). ``velocities``:
    ``{output index: (v, cov)}`` of the fallback fixes, as the live run sent them."""
    rows = []
    for k, o in enumerate(outputs):
        if o.source == "filter":
            row = live_pose_rows([o.pose])[0]
            if o.choice is not None:
                row["output"] = "filter" if o.choice.out else ("held" if o.pose.valid else "")
            rows.append(row)
            continue
        f = o.pose
        row = {"t_s": float(f.t_s)}
        if isinstance(f, PoseFix):
            cov = np.asarray(f.covariance_m2, dtype=float)
            row.update(zip(("x_m", "y_m", "z_m"), map(float, f.position_m)))
            row.update(zip(("qw", "qx", "qy", "qz"), map(float, f.quat_wxyz)))
            row["status"] = "fix"
            row.update({key: float(cov[i, j]) for key, (i, j) in zip(_POS_COV_KEYS, _UPPER)})
            vel = (velocities or {}).get(k)
            if vel is not None:
                row.update(zip(("vx_m_s", "vy_m_s", "vz_m_s"), map(float, vel[0])))
                row.update({key: float(vel[1][i, j]) for key, (i, j) in zip(_VEL_COV_KEYS, _UPPER)})
        else:
            row["status"] = f"nofix:{f.reason}"
        row.update({"method": "single", "source": "single", "output": "single" if o.choice.out else ""})
        rows.append(row)
    return rows


def live_pose_rows(poses) -> list[dict]:
    """Poses CSV rows of the live filter's poses (one per radar frame, and the coast poses): position, quaternion,
    status (``fix`` or ``nofix:`` why not valid), the position and velocity covariances, velocity, ``method``
    ``ekf``, ``source`` (H, V or coast), ``reset`` (1 on the first pose after a discontinuity), ``consistency`` and
    ``nis_window``."""
    rows = []
    for p in poses:
        row = {"t_s": float(p.t_s)}
        if p.valid:
            from mifly.core.frames import matrix_to_quat

            row.update(zip(("x_m", "y_m", "z_m"), map(float, p.position_m)))
            row.update(zip(("qw", "qx", "qy", "qz"), map(float, matrix_to_quat(p.R_df_a))))
            row["status"] = "fix"
            P = p.covariance
            row.update({key: float(P[i, j]) for key, (i, j) in zip(_POS_COV_KEYS, _UPPER)})
            row.update(zip(("vx_m_s", "vy_m_s", "vz_m_s"), map(float, p.velocity_m_s)))
            row.update({key: float(P[3 + i, 3 + j]) for key, (i, j) in zip(_VEL_COV_KEYS, _UPPER)})
        else:
            row["status"] = f"nofix:{p.reason}"
        row.update({"method": "ekf", "source": p.source, "reset": int(p.reset), "consistency": p.consistency,
                    "nis_window": float(p.nis_window)})
        rows.append(row)
    return rows


def compare_live_poses(poses, recorded: list[dict]) -> dict:
    """How replayed poses compare with the live run's recorded ones (``/ekf/pose``): ``{"poses", "recorded",
    "identical", "differing"}`` — identical: the same instant, validity, position, velocity and 6 × 6 covariance,
    bit for bit (the recording's JSON holds every float exactly)."""
    return compare_live_outputs([_Bare(p) for p in poses], recorded, [])


class _Bare:
    """A filter pose without the fallback rule's choice (:func:`compare_live_poses`)."""

    source, choice = "filter", None

    def __init__(self, pose):
        self.pose = pose


def compare_live_outputs(outputs, recorded: list[dict], recorded_fixes: list[dict],
                         velocities: dict | None = None) -> dict:
    """How a replay's outputs (:func:`replay_live_filter`) compare with the live run's records: the filter's poses
    with ``/ekf/pose`` (instant, validity, position, velocity, covariance, attitude and, where recorded, what the
    fallback rule made of it: ``output``) and the fallback's single-shot fixes with the ``/localizer/fix`` records marked
    ``fallback`` (instant, status, position, attitude, covariance, ``output`` and the velocity sent, given
    ``velocities``), each in order, bit for bit. ``{"poses", "recorded", "identical", "differing", "fallback":
    {"fixes", "recorded", "identical", "differing"}, "sent_stream": {"sent", "filter", "single", "identical"}}`` —
    ``sent_stream``: the poses the live run sent (``sent``) and how many of them, by source, the replay reproduced."""
    from mifly.core.ekf.live import pose_record

    filt = [o for o in outputs if o.source == "filter"]
    singles = [(k, o) for k, o in enumerate(outputs) if o.source == "single"]
    same = 0
    sent_same = {"filter": 0, "single": 0}
    keys = ("t_s", "valid", "source", "position_m", "velocity_m_s", "covariance", "quat_wxyz")
    for o, r in zip(filt, recorded):
        mine = pose_record(o.pose)
        ok = all(_plain_eq(mine[k], r.get(k)) for k in keys)
        if ok and o.choice is not None and "output" in r:
            ok = r["output"] == ("filter" if o.choice.out else None)
        same += ok
        sent_same["filter"] += bool(ok and r.get("sent"))
    fsame = 0
    for (k, o), r in zip(singles, recorded_fixes):
        f = o.pose
        ok = _plain_eq(float(f.t_s), r.get("t_s")) and r.get("output") == ("single" if o.choice.out else None)
        if isinstance(f, PoseFix):
            ok = ok and r.get("status") == "fix" and _plain_eq([float(v) for v in f.position_m], r.get("position_m")) \
                and _plain_eq([float(v) for v in f.quat_wxyz], r.get("quat_wxyz")) \
                and _plain_eq([float(v) for v in np.asarray(f.covariance_m2).reshape(-1)], r.get("covariance_m2"))
            vel = (velocities or {}).get(k)
            if velocities is not None and ok:
                ok = (vel is None) == ("velocity_m_s" not in r) and (
                    vel is None or _plain_eq([float(v) for v in vel[0]], r["velocity_m_s"]))
        else:
            ok = ok and r.get("status") == "nofix" and r.get("reason") == f.reason
        fsame += ok
        sent_same["single"] += bool(ok and r.get("sent"))
    sent = {"filter": sum(1 for r in recorded if r.get("sent")),
            "single": sum(1 for r in recorded_fixes if r.get("sent"))}
    return {"poses": len(filt), "recorded": len(recorded), "identical": same,
            "differing": max(len(filt), len(recorded)) - same,
            "fallback": {"fixes": len(singles), "recorded": len(recorded_fixes), "identical": fsame,
                         "differing": max(len(singles), len(recorded_fixes)) - fsame},
            "sent_stream": {"sent": sent["filter"] + sent["single"], "filter": sent["filter"], "single": sent["single"],
                            "identical": sent_same["filter"] + sent_same["single"]}}


def _plain_eq(a, b) -> bool:
    """Equal as the recording stores them (NaN as null)."""
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(_plain_eq(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and a != a:
        return b is None
    return a == b
