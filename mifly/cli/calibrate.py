"""``mifly calibrate``: bench calibration — simulate a session, solve recordings, show and check a calibration file.

The procedure: hw_docs/calibration.md. The solve: calibration.solve. The file: calibration.file.
"""
from __future__ import annotations

import json
import logging
import math
import os
import sys
import time

import click

from mifly.cli.errors import CliError
from mifly.cli.params import FRAME_INTERVAL_MS, SEED, FiniteFloat
from mifly.cli.run import anchor_options

#: ``mifly calibrate check`` exit status when the calibration no longer fits.
EXIT_MOVED = 3
#: ``mifly calibrate solve`` exit status when the recordings do not determine a parameter.
EXIT_REFUSED = 4


@click.group("calibrate")
def calibrate():
    """Bench calibration: RX phase, RX order, range bias, mounting, time offsets, heading (hw_docs/calibration.md)."""


def _parse_rx_order(text: str | None):
    if text is None:
        return None
    out = {}
    for part in text.split(","):
        name, _, val = part.partition("=")
        name, val = name.strip(), val.strip().lower()
        if name not in ("H", "V") or val not in ("normal", "reversed"):
            raise click.BadParameter("expected H=normal|reversed,V=normal|reversed", param_hint="--rx-order")
        out[name] = val == "reversed"
    if set(out) != {"H", "V"}:
        raise click.BadParameter("give both radars, e.g. H=reversed,V=normal", param_hint="--rx-order")
    return out


@calibrate.command("simulate")
@click.option("--seed", type=SEED, required=True, help="Seed of the true calibration and noise.")
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Directory for the station recordings and truth.json (created).")
@click.option("--max-mounting-error-deg", type=FiniteFloat(0, 30, unit="deg"), default=10.0, show_default=True,
              help="True mounting error per axis drawn within ±this.")
@click.option("--max-range-bias-m", type=FiniteFloat(0, 1, unit="m"), default=0.3, show_default=True)
@click.option("--max-imu-time-offset-s", type=FiniteFloat(0, 0.02, unit="s"), default=0.004, show_default=True,
              help="Residual after the TIMESYNC mapping (frames.md §7) drawn in ±this.")
@click.option("--max-latency-s", type=FiniteFloat(0, 0.05, unit="s"), default=0.008, show_default=True,
              help="Per-radar latency drawn in [0, this].")
@click.option("--rx-order", help="Force the RX order, e.g. H=reversed,V=normal (default: random per radar).")
@click.option("--heading-deg", type=FiniteFloat(-360, 360, unit="deg"), help="Anchor heading (default: random).")
@click.option("--overwrite", is_flag=True, help="Replace files of an earlier run in DIR.")
def simulate_cmd(seed, out_dir, max_mounting_error_deg, max_range_bias_m, max_imu_time_offset_s, max_latency_s,
                 rx_order, heading_deg, overwrite):
    """Simulated bench recordings of the documented procedure with a random realistic true calibration."""
    from calibration.bench import PROCEDURE, TrueErrors, simulate_session, truth_parameters
    from calibration.recording_io import write_bench_recording
    from mifly.cli.outputs import check_output, check_output_dir, output_path, write_output

    errors = TrueErrors(max_mounting_error_deg=max_mounting_error_deg, max_range_bias_m=max_range_bias_m,
                        max_imu_time_offset_s=max_imu_time_offset_s, max_latency_s=max_latency_s,
                        rx_order_reversed=_parse_rx_order(rx_order), heading_deg=heading_deg)
    check_output_dir(out_dir, "-o")                      # before the simulation: one clean line, exit 2
    targets = {name: check_output(os.path.join(out_dir, name), "-o", overwrite=overwrite)
               for name in [f"{st.name}.mcap" for st in PROCEDURE] + ["truth.json"]}
    recs, truth = simulate_session(seed, errors)
    for rec in recs:
        path = os.path.join(out_dir, f"{rec.name}.mcap")
        with output_path(targets[f"{rec.name}.mcap"]) as tmp:
            write_bench_recording(tmp, rec)
        click.echo(f"{path}: {len(rec.frames['H'])} H + {len(rec.frames['V'])} V frames, "
                   f"{len(rec.attitude_t_fc_s)} attitude samples, tape {rec.tape_distance_m:.3f} m")
    write_output(targets["truth.json"], json.dumps({"parameters": truth_parameters(truth)}, indent=1))
    click.echo(f"{os.path.join(out_dir, 'truth.json')}: the true calibration")


def _parse_overrides(tapes, axes, arms, recordings) -> tuple[dict, set, dict]:
    names = {os.path.basename(p): p for p in recordings}
    tape = {}
    for t in tapes:
        name, _, val = t.rpartition("=")
        if name not in names:
            raise click.BadParameter(f"{name!r} is not one of the recordings given", param_hint="--tape")
        try:
            tape[name] = float(val)
        except ValueError:
            raise click.BadParameter(f"{val!r} is not a distance in metres", param_hint="--tape") from None
    for a in axes:
        if a not in names:
            raise click.BadParameter(f"{a!r} is not one of the recordings given", param_hint="--on-axis")
    return tape, set(axes), _lever_arm_values(arms)


def _lever_arm_values(arms, bound_m: float | None = None) -> dict:
    """``--lever-arm RADAR=X,Y,Z`` values → ``{radar: (x, y, z)}`` (m); with ``bound_m`` every coordinate must also
    be finite and below it in magnitude."""
    lever = {}
    for a in arms:
        radar, _, val = a.partition("=")
        try:
            xyz = tuple(float(v) for v in val.split(","))
        except ValueError:
            xyz = ()
        if radar not in ("H", "V") or len(xyz) != 3 or (
                bound_m is not None and not all(math.isfinite(v) and abs(v) < bound_m for v in xyz)):
            bound = "" if bound_m is None else f" (|v| < {bound_m:g})"
            raise click.BadParameter(f"expected H=x,y,z or V=x,y,z in metres{bound}, got {a!r}",
                                     param_hint="--lever-arm")
        lever[radar] = xyz
    return lever


def _warn_damage(path) -> None:
    """A warning line for a station recording that is damaged or was cut short (its intact frames are used)."""
    from mifly.flight_recording.inspect import inspect_recording

    try:
        rep = inspect_recording(path)
    except ValueError:   # read_bench_recording already accepted it; a version-1 file with a sidecar, say
        return
    for problem in (rep.damage_text(), rep.cut_text()):
        if problem:
            click.echo(f"mifly: warning: {path}: {problem}; its intact frames are used", err=True)


def _load_steps(recordings, iq_sign: int, tapes=(), axes=(), arms=()):
    from dataclasses import replace

    from calibration.observe import bench_step
    from calibration.recording_io import read_bench_recording

    tape, on_axis, lever_over = _parse_overrides(tapes, axes, arms, recordings)
    recs = []
    for p in recordings:
        r = read_bench_recording(p)
        _warn_damage(p)
        base = os.path.basename(p)
        r = replace(r, tape_distance_m=tape.get(base, r.tape_distance_m), on_axis=r.on_axis or base in on_axis,
                    lever_arm_m={n: lever_over.get(n, r.lever_arm_m[n]) for n in ("H", "V")})
        recs.append(r)
    lever = recs[0].lever_arm_m
    for p, r in zip(recordings, recs):
        if any(tuple(r.lever_arm_m[n]) != tuple(lever[n]) for n in ("H", "V")):
            raise CliError(f"{p}: lever arms differ from {recordings[0]}'s (one drone per solve)")
    steps = []
    for p, r in zip(recordings, recs):
        click.echo(f"{p}: observing {len(r.frames['H'])} H + {len(r.frames['V'])} V frames", err=True)
        step = bench_step(r, iq_sign)
        steps.append(type(step)(name=os.path.basename(p), radars=step.radars, attitude=step.attitude,
                                tape_distance_m=step.tape_distance_m, on_axis=step.on_axis))
    return steps, lever


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "tolist"):
        return _jsonable(v.tolist())
    return v


def _sigma_map(parameters: dict) -> dict:
    return {k: float(v["sigma"]) for k, v in parameters.items() if math.isfinite(v["sigma"])}


@calibrate.command("solve")
@click.argument("recordings", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("-o", "--output", "out_path", type=click.Path(dir_okay=False), required=True,
              help="Calibration file to write (YAML).")
@click.option("--overwrite", is_flag=True, help="Replace the -o file if it exists.")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False), help="Write PNGs of residuals and fits here.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object to stdout and nothing else there.")
@click.option("--iq-sign", type=click.Choice(["1", "-1"]), default="1", show_default=True,
              help="The boards' I/Q convention (hw_docs/frames.md §6).")
@click.option("--tape", "tapes", multiple=True, metavar="RECORDING=METRES",
              help="Tape reading of a station (overrides the recording's own); repeat per recording.")
@click.option("--on-axis", "axes", multiple=True, metavar="RECORDING",
              help="This station was on the anchor's axis (if the recording does not say so); repeatable.")
@click.option("--lever-arm", "arms", multiple=True, metavar="RADAR=X,Y,Z",
              help="Radar lever arm in the body frame, m (overrides the recording's); e.g. H=0.03,0.04,0.01.")
def solve_cmd(recordings, out_path, overwrite, plot_dir, as_json, iq_sign, tapes, axes, arms):
    """Joint calibration from bench recordings (one per station); writes the calibration file."""
    from calibration.solve import CalibrationRefused, solve
    from mifly.cli.outputs import check_output, check_output_dir, refuse_inputs

    target = check_output(out_path, "-o", overwrite=overwrite)      # before the solve: one clean line, exit 2
    refuse_inputs(target, recordings, "one of the recordings")
    if plot_dir:
        check_output_dir(plot_dir, "--plot")
    steps, lever = _load_steps(recordings, int(iq_sign), tapes, axes, arms)
    try:
        result = solve(steps, lever)
    except CalibrationRefused as exc:
        raise CliError(f"calibration refused: {exc}", EXIT_REFUSED) from None
    residuals = _save_result(target, result, recordings)
    if plot_dir:
        from calibration.plots import plot_fit

        written = plot_fit(result.fit, plot_dir)
    if as_json:
        click.echo(json.dumps({"parameters": _jsonable(result.parameters), "residuals": residuals,
                               "file": out_path}))
        return
    click.echo(_parameters_text(result.parameters, result.rx_order_reversed))
    r = result.residuals
    for n in ("H", "V"):
        rr = r["radars"][n]
        click.echo(f"{n} residuals: range rms {rr['range_rms_m'] * 1000:.1f} mm, phase rms "
                   f"{rr['phase_rms_rad']:.4f} rad ({rr['frames_used']} frames, "
                   f"{rr['frames_dropped_as_outliers']} outliers dropped)")
    click.echo(f"χ² per degree of freedom {r['chi2_per_dof']:.2f}; H–V baseline angle "
               f"{r['H_V_baseline_angle_deg']:.2f}°")
    if plot_dir:
        click.echo(f"plots: {', '.join(written)}")
    click.echo(f"calibration written to {out_path}")


def _parameters_text(parameters: dict, flipped: dict | None = None) -> str:
    lines = []
    for name, pv in parameters.items():
        v, s = pv["value"], pv["sigma"]
        if name.endswith("R_body_from_radar"):
            import numpy as np

            R = np.asarray(v)
            extra = ""
            if flipped is not None:
                extra = f", RX order {'REVERSED' if flipped[name[0]] else 'normal'}"
            lines.append(f"{name:24s} baseline {np.array2string(R[:, 0], precision=4)} ± {s:.3f}°{extra}")
        elif name.endswith("_deg"):
            lines.append(f"{name:24s} {v:10.3f} ± {s:.3f} °")
        elif name.endswith("_s"):
            lines.append(f"{name:24s} {v * 1000:10.3f} ± {s * 1000:.3f} ms")
        elif name.endswith("_m"):
            lines.append(f"{name:24s} {v * 100:10.2f} ± {s * 100:.2f} cm")
        else:
            lines.append(f"{name:24s} {v:10.4f} ± {s:.4f} rad")
    return "\n".join(lines)


@calibrate.command("show")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the file's content as one JSON object.")
def show_cmd(file, as_json):
    """Print a calibration file: values, σ, provenance."""
    from calibration.file import load_calibration_file

    f = load_calibration_file(file)
    cal = f.calibration
    if as_json:
        click.echo(json.dumps({"calibration": cal.to_dict(), "sigma": f.sigma,
                               "provenance": _jsonable(f.provenance)}))
        return
    for n in ("H", "V"):
        r = cal.radars[n]
        click.echo(f"{n}: rx_phase_offset {r.rx_phase_offset_rad:+.4f} rad"
                   f"{_pm(f.sigma, n + '.rx_phase_offset_rad', '{:.4f}')}, range_bias "
                   f"{r.range_bias_m * 100:+.2f} cm{_pm(f.sigma, n + '.range_bias_m', '{:.2f}', 100)}, latency "
                   f"{r.latency_s * 1000:.2f} ms{_pm(f.sigma, n + '.latency_s', '{:.2f}', 1000)}")
        click.echo(f"   R_body_from_radar {r.R_body_from_radar.round(4).tolist()}"
                   f"{_pm(f.sigma, n + '.R_body_from_radar', '{:.3f}°')}; lever arm {r.lever_arm_m.tolist()} m")
    click.echo(f"imu_time_offset {cal.imu_time_offset_s * 1000:+.2f} ms"
               f"{_pm(f.sigma, 'imu_time_offset_s', '{:.2f}', 1000)}; heading "
               + ("not calibrated" if cal.heading_deg is None else
                  f"{cal.heading_deg:.2f}°{_pm(f.sigma, 'heading_deg', '{:.2f}')}"))
    if cal.imu_noise is not None:
        from mifly.core.ekf.config import IMU_NOISE_FIELDS

        src = (f.provenance.get("imu_noise") or {})
        click.echo("imu_noise " + ", ".join(f"{k} {v:.3e} {IMU_NOISE_FIELDS[k][0]}" for k, v in cal.imu_noise.items())
                   + (f" (from {src.get('recording', '?')}, {src.get('date', '?')})" if src else ""))
    else:
        click.echo("imu_noise not identified (`mifly calibrate imu`)")
    p = f.provenance
    if p:
        click.echo(f"made {p.get('date', '?')} by mifly {p.get('tool_version', '?')} from "
                   f"{len(p.get('recordings', []))} recording(s)")
        res = p.get("residuals") or {}
        for n in ("H", "V"):
            rr = (res.get("radars") or {}).get(n)
            if rr:
                click.echo(f"   {n} residuals: range rms {rr['range_rms_m'] * 1000:.1f} mm, phase rms "
                           f"{rr['phase_rms_rad']:.4f} rad")


def _pm(sigma: dict, name: str, fmt: str, scale: float = 1.0) -> str:
    return f" ± {fmt.format(sigma[name] * scale)}" if name in sigma else ""


@calibrate.command("check")
@click.argument("file", type=click.Path(dir_okay=False))
@click.argument("recordings", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object to stdout and nothing else there.")
@click.option("--iq-sign", type=click.Choice(["1", "-1"]), default="1", show_default=True)
def check_cmd(file, recordings, as_json, iq_sign):
    """Does the calibration still fit new recordings? A moved parameter (a bumped radar) is named; exit 3."""
    from calibration.file import load_calibration_file
    from calibration.solve import check_calibration

    f = load_calibration_file(file)
    steps, lever = _load_steps(recordings, int(iq_sign))
    out = check_calibration(f.calibration, steps, f.sigma, lever)
    res = _jsonable(out["residuals"])
    if as_json:
        click.echo(json.dumps({"fits": out["fits"], "moved": _jsonable(out["moved"]), "residuals": res}))
    else:
        for n in ("H", "V"):
            rr = res["radars"][n]
            click.echo(f"{n} residuals: range rms {rr['range_rms_m'] * 1000:.1f} mm, phase rms "
                       f"{rr['phase_rms_rad']:.4f} rad")
        for m in out["moved"]:
            shown = f"{m['change']:+.3f} {m['unit']}" if m["unit"] != "m" else f"{m['change'] * 100:+.2f} cm"
            click.echo(f"MOVED: {m['parameter']} changed by {shown} ({m['n_sigma']:.0f}σ, Δχ² {m['delta_chi2']:.0f})")
        click.echo("calibration fits" if out["fits"] else "calibration no longer fits: re-calibrate")
    if not out["fits"]:
        sys.exit(EXIT_MOVED)


def _parse_lever_arms(arms) -> dict:
    lever = _lever_arm_values(arms, bound_m=1.0)
    if set(lever) != {"H", "V"}:
        raise click.BadParameter("give both radars' lever arms, e.g. --lever-arm H=0.03,0.04,0.01 --lever-arm "
                                 "V=-0.03,0.04,-0.01 (measured on the airframe, body frame, m)",
                                 param_hint="--lever-arm")
    return lever


def _port(ctx, param, value):
    from mifly.cli.radar_session import _validate_port

    return _validate_port(value)


def guide_session(*, ports: dict, mavlink_url: str, f_mod_hz: dict, lever_arm_m: dict, out_path: str,
                  record_dir: str, prompt, confirm, echo, stations=None, iq_sign: int = 1,
                  frame_interval_s: dict | None = None, radar_kwargs: dict | None = None,
                  link_kwargs: dict | None = None, wait_link_s: float = 5.0, on_recording=None,
                  status_period_s: float = 1.0, command: list | None = None, signing_key: bytes | None = None,
                  target: tuple | None = None, link_report: dict | None = None):
    """Open both radars (as ``mifly run`` does) and the flight-controller link, run
    :func:`calibration.guide.run_guide`, close everything; write ``out_path`` when the solve succeeds.
    ``signing_key`` / ``target``: the link's security, as for ``mifly run`` (the recordings note whether signing was
    on and the link id, never the key); ``link_report`` is filled with the link's trust status at the end.
    Returns the :class:`calibration.guide.GuideOutcome`."""
    from calibration.bench import PROCEDURE
    from calibration.guide import StationRecorder, run_guide
    from mifly.cli.radar_session import device_errors
    from mifly.cli.run import cli_board_access, command_line
    from mifly.field.mavlink.link import FlightControllerLink, LinkError
    from mifly.field.session import open_radars, signing_note
    from mifly.field.worker import call_with_timeout

    radars = {}
    link = None
    log = logging.getLogger("mifly.calibrate")
    try:
        configs = open_radars(ports, cli_board_access(), radars, radar_kwargs=radar_kwargs or {},
                              frame_interval_s=frame_interval_s)
        recorder = StationRecorder(radars, configs, f_mod_hz, lever_arm_m,
                                   frame_interval_s={n: configs[n]["frame_interval_s"] for n in radars},
                                   settings={"command": command or command_line(), "mavlink": mavlink_url,
                                             "mavlink_signing": signing_note(signing_key, 0),
                                             "mavlink_target": None if target is None else list(target)})
        try:
            link = FlightControllerLink(mavlink_url, heading_deg=0.0, on_message=recorder.on_mavlink,
                                        signing_key=signing_key, target=target, **(link_kwargs or {}))
        except LinkError as exc:
            from mifly.cli.run import EXIT_MAVLINK

            raise CliError(str(exc), EXIT_MAVLINK) from None
        link.start()
        t_wait = time.monotonic()
        if not link.wait_heartbeat(wait_link_s):
            from mifly.cli.run import EXIT_MAVLINK

            refused = link.trust_status()["refused_text"]
            raise CliError(f"no heartbeat from the flight controller at {mavlink_url} within {wait_link_s:g} s: "
                           "check the connection (the guide records its attitude)"
                           + (f"; refused: {refused}" if refused else ""), EXIT_MAVLINK)
        link.wait_synced(max(0.0, wait_link_s - (time.monotonic() - t_wait)))
        with device_errors(f"{ports['H']} / {ports['V']}"):
            outcome = run_guide(recorder, record_dir, prompt=prompt, confirm=confirm, echo=echo,
                                stations=stations or PROCEDURE, iq_sign=iq_sign, on_recording=on_recording,
                                status_period_s=status_period_s)
    finally:
        if link is not None:
            link.stop()
            if link_report is not None:
                link_report.update(link.trust_status())
        call_with_timeout([p.close for p in radars.values()], 5.0, log, "close a radar")
    if outcome.result is not None:
        _save_result(out_path, outcome.result, outcome.recordings, imu_clock=outcome.imu_clock)
    return outcome


#: What ``imu_time_offset_s`` is relative to, per provenance ``imu_clock`` (written by ``calibrate guide``).
IMU_CLOCK_MEANING = {"fc": "FC time_boot_ms − host clock",
                     "timesync": "FC time_boot_ms mapped to the host clock by TIMESYNC − host clock (the residual "
                                 "after TIMESYNC, as mifly run applies it)"}


def _save_result(out_path, result, recordings, imu_clock: str | None = None) -> dict:
    """Write the solve's calibration file through the one output rule (``out_path``: a path, replaced if it
    exists, or an already checked :class:`mifly.cli.outputs.Output`); returns the residuals recorded with it."""
    from dataclasses import replace

    from calibration.file import calibration_text
    from mifly.cli.outputs import Output, check_output, write_output

    residuals = _jsonable(result.residuals)
    residuals["rx_order_reversed"] = result.rx_order_reversed
    provenance = {"recordings": [os.path.abspath(p) for p in recordings], "residuals": residuals}
    if imu_clock is not None:
        provenance["imu_clock"] = imu_clock
        provenance["imu_time_offset_meaning"] = IMU_CLOCK_MEANING[imu_clock]
    target = out_path if isinstance(out_path, Output) else check_output(out_path, "-o", overwrite=True)
    cal = result.calibration
    kept = _kept_imu_noise(target)
    if kept is not None:   # the IMU's noise belongs to the IMU, not to the radars' calibration: it stays
        cal = replace(cal, imu_noise=kept.calibration.imu_noise)
        if "imu_noise" in kept.provenance:
            provenance["imu_noise"] = kept.provenance["imu_noise"]
        click.echo(f"mifly: {target.path}: its imu_noise block (`calibrate imu`) is kept", err=True)
    write_output(target, calibration_text(cal, sigma=_sigma_map(result.parameters), provenance=provenance))
    return residuals


def _kept_imu_noise(target):
    """The calibration file a solve is about to replace, when it holds an imu_noise block (else None)."""
    from calibration.file import CalibrationFileError, load_calibration_file

    if target.kind != "replace":
        return None
    try:
        f = load_calibration_file(target.real)
    except CalibrationFileError:
        return None
    return f if f.calibration.imu_noise is not None else None


from mifly.cli.mavlink import link_security_options  # noqa: E402  (the guide's link-security options)


@calibrate.command("guide")
@click.option("--radar-h", "radar_h", required=True, callback=_port, metavar="PORT",
              help="The H radar: device path, pyserial URL, `auto` or `sn:SERIAL` (as `mifly run`).")
@click.option("--radar-v", "radar_v", required=True, callback=_port, metavar="PORT", help="The V radar (as --radar-h).")
@click.option("--mavlink", "mavlink_url", required=True, metavar="URL",
              help="pymavlink connection string of the flight controller (as `mifly run`).")
@click.option("-o", "--output", "out_path", type=click.Path(dir_okay=False), required=True,
              help="Calibration file to write (YAML).")
@click.option("--record-dir", type=click.Path(file_okay=False), default=None,
              help="Where the station recordings go (default: beside the output, `<output>-stations/`).")
@click.option("--lever-arm", "arms", multiple=True, metavar="RADAR=X,Y,Z", required=True,
              help="Radar lever arm in the body frame, m, measured on the airframe; give H= and V=.")
@anchor_options
@click.option("--iq-sign", type=click.Choice(["1", "-1"]), default="1", show_default=True,
              help="The boards' I/Q convention (hw_docs/frames.md §6).")
@click.option("--frame-interval-ms", type=FRAME_INTERVAL_MS, default=None,
              help="Both radars' automatic-trigger interval (default: each board's minimum).")
@click.option("--station", "only", multiple=True, type=click.IntRange(1, 3), metavar="N",
              help="Record only station N of the procedure (repeatable; default: all three).")
@click.option("--overwrite", is_flag=True, help="Replace the -o file if it exists.")
@link_security_options
def guide_cmd(radar_h, radar_v, mavlink_url, out_path, record_dir, arms, anchor_h_hz, anchor_v_hz, anchor_file,
              iq_sign, frame_interval_ms, only, overwrite, mavlink_key, target_system, target_component):
    """Interactive bench calibration: tells each step of hw_docs/calibration.md, records it, shows whether the
    motion was enough, solves over all stations and writes the calibration file (exit 4 when refused)."""
    from mifly.cli.mavlink import link_security, trust_lines
    from mifly.cli.run import anchor_f_mod, configure_logging, refuse_one_port_twice

    from calibration.bench import PROCEDURE

    from mifly.cli.outputs import check_output

    refuse_one_port_twice(radar_h, radar_v)
    check_output(out_path, "-o", overwrite=overwrite)  # the one output rule, before the bench session
    configure_logging(0)  # link events stay off the technician's console (the trust line ends the session)
    signing_key, target = link_security(mavlink_key, target_system, target_component)
    lever = _parse_lever_arms(arms)
    stations = tuple(st for i, st in enumerate(PROCEDURE) if not only or i + 1 in only)
    f_mod, _, _ = anchor_f_mod(anchor_h_hz, anchor_v_hz, anchor_file)
    record_dir = record_dir or (os.path.splitext(out_path)[0] + "-stations")
    interval = None if frame_interval_ms is None else {"H": frame_interval_ms / 1e3, "V": frame_interval_ms / 1e3}

    def prompt(text, type_):
        if type_ is float:
            type_ = click.FloatRange(0.1, 50.0)
        return click.prompt(text, type=type_, default="" if type_ is str else None, show_default=False)

    def confirm(text, default):
        return click.confirm(text, default=default)

    trust: dict = {}

    try:
        outcome = guide_session(ports={"H": radar_h, "V": radar_v}, mavlink_url=mavlink_url, f_mod_hz=f_mod,
                                lever_arm_m=lever, out_path=out_path, record_dir=record_dir, prompt=prompt,
                                confirm=confirm, echo=click.echo, iq_sign=int(iq_sign), frame_interval_s=interval,
                                stations=stations, signing_key=signing_key, target=target, link_report=trust)
    except click.Abort:
        raise CliError(f"calibration guide stopped (station recordings so far in {record_dir})", 1) from None
    except ValueError as exc:  # the solve on unusable data (e.g. an FC clock the calibration record cannot hold)
        raise CliError(f"calibration failed: {exc} (recordings kept in {record_dir})", 2) from None
    finally:
        for line in trust_lines(trust):
            click.echo(line, err=True)
    if outcome.result is None:
        raise CliError(f"calibration refused: {outcome.refusal} (recordings kept in {record_dir}; add the "
                       f"motion and run `mifly calibrate solve`)", EXIT_REFUSED)
    click.echo(_parameters_text(outcome.result.parameters, outcome.result.rx_order_reversed))
    click.echo(f"calibration written to {out_path} (recordings in {record_dir})")


#: ``mifly calibrate imu``: the still recording cannot be read / holds no IMU samples.
EXIT_UNREADABLE_RECORDING = 9
EXIT_NO_IMU_SAMPLES = 15

_IMU_JSON_HELP = ('Print one JSON object on stdout and nothing else there: {"recording", "kind" (csv | '
                  'flight-recording), "axes_meaning", "samples", "duration_s", "sample_interval_s", "imu_noise": '
                  '{gyro_noise_density, accel_noise_density, gyro_bias_walk, accel_bias_walk} (what the filter '
                  'gets: the largest axis), "axes": {gyro|accel: {x|y|z: {noise_density, noise_density_sigma, '
                  'noise_density_resolved, bias_walk, bias_walk_sigma, bias_walk_resolved, bias_walk_fit, '
                  'bias_instability, bias_instability_tau_s, bias_instability_resolved, fit_chi2_per_dof, fit_ok, '
                  'fit_tau_range_s}}}, "units": {gyro|accel: {...}}, "allan": {gyro|accel: {tau_s, clusters, x, y, '
                  'z}}, "notes", "warnings", "file" (the calibration file written, or null), "plot" (or null)}; '
                  'σ are 1-σ, null where only an upper bound is known.')


def _fmt_sigma(v: float, s) -> str:
    return f"± {s / v * 100:4.1f} %" if s is not None and v > 0 else "(bound) "


def _imu_text(result, rec, path: str) -> list[str]:
    """The per-axis table and the Allan curve summary of ``calibrate imu``."""
    import numpy as np

    from calibration.imu_noise import AXES, SENSORS, UNITS

    lines = [f"{path}: {result.samples} samples over {result.duration_s:.1f} s at "
             f"{1.0 / result.sample_interval_s:.1f} Hz (axes: {rec.axes})"]
    for sensor in SENSORS:
        u = UNITS[sensor]
        lines.append(f"{sensor:5s}  noise density, −½ at 1 s ({u['noise_density']})   bias walk, +½ at 3 s "
                     f"({u['bias_walk']})   bias instability ({u['bias_instability']})   fit χ²/dof")
        for ax in AXES:
            a = result.axes[sensor][ax]
            nd = f"{a.noise_density:9.3e} {_fmt_sigma(a.noise_density, a.noise_density_sigma)}"
            bw = (f"{a.bias_walk:9.3e} {_fmt_sigma(a.bias_walk, a.bias_walk_sigma)}" if a.bias_walk_resolved else
                  f"≤ {a.bias_walk:9.3e} (+½ not seen)")
            bi = f"{'≤ ' if not a.bias_instability_resolved else ''}{a.bias_instability:9.3e} at {a.bias_instability_tau_s:.3g} s"
            lines.append(f"  {ax}    {nd:<36s}  {bw:<34s}  {bi:<28s}  {a.fit_chi2_per_dof:.2f}"
                         + ("" if a.fit_ok else "  POOR FIT"))
    for sensor in SENSORS:
        c = result.curves[sensor]
        reliable = c.clusters >= 9
        decades = [t for t in (0.01, 0.1, 1.0, 10.0, 100.0, 1000.0, 10000.0)
                   if c.tau_s[0] <= t <= c.tau_s[reliable][-1]]
        cells = []
        for t in decades:
            i = int(np.argmin(np.abs(np.log(c.tau_s / t))))
            cells.append(f"{t:g} s: " + "/".join(f"{c.adev[i, k]:.2e}" for k in range(3)))
        lines.append(f"Allan deviation {sensor} x/y/z ({UNITS[sensor]['sample']}; τ {c.tau_s[0]:.3g}–"
                     f"{c.tau_s[reliable][-1]:.3g} s reliable, to {c.tau_s[-1]:.3g} s): " + ", ".join(cells))
    v = result.filter_values()
    lines.append("filter (the largest axis): " + ", ".join(
        f"{k} {v[k]:.3e}" for k in ("gyro_noise_density", "accel_noise_density", "gyro_bias_walk",
                                    "accel_bias_walk")))
    return lines


def _imu_provenance(result, rec, path: str) -> dict:
    import datetime as dt

    from calibration.file import tool_version

    return {"recording": os.path.abspath(path), "kind": rec.kind, "axes": rec.axes,
            "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "tool_version": tool_version(),
            "samples": result.samples, "duration_s": round(result.duration_s, 6),
            "sample_rate_hz": round(1.0 / result.sample_interval_s, 6),
            "method": "overlapping Allan deviation; N: the −½ line at τ = 1 s, K: the +½ line at τ = 3 s, the "
                      "largest axis of each sensor (hw_docs/fusion.md §3.2)",
            "per_axis": {s: {ax: a.to_json() for ax, a in d.items()} for s, d in result.axes.items()},
            "notes": list(result.notes)}


@calibrate.command("imu")
@click.argument("recording", type=click.Path(dir_okay=False))
@click.option("-o", "--output", "out_path", type=click.Path(dir_okay=False), default=None,
              help="Calibration file (from `calibrate solve`) to put the IMU noise in (its imu_noise block; the rest "
                   "is kept). Without it the values are only printed.")
@click.option("--overwrite", is_flag=True,
              help="Replace an imu_noise block the -o file already holds (and a --plot file that exists).")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), default=None,
              help="Write a PNG of the Allan deviations with the fitted −½ and +½ lines here.")
@click.option("--json", "as_json", is_flag=True, help=_IMU_JSON_HELP)
def imu_cmd(recording, out_path, overwrite, plot_path, as_json):
    """Identify the IMU's noise from a still recording by Allan deviation (hw_docs/fusion.md §3.2).

    RECORDING: a flight recording with HIGHRES_IMU messages (`mifly run --record`, the drone standing still) or a
    CSV with the header t_s,gx_rad_s,gy_rad_s,gz_rad_s,ax_m_s2,ay_m_s2,az_m_s2. Prints per axis the white-noise
    density (the −½ slope read at τ = 1 s), the bias random walk (the +½ slope read at τ = 3 s) and the bias
    instability, and the Allan curve; with -o keeps the four numbers the filter takes (the largest axis of each) in
    the calibration file, where `mifly localize --method ekf` finds them. A slope the recording is too short to
    show is reported as an upper bound and that bound is used. Record at least 30 min (hours for a real MEMS part).
    """
    from dataclasses import replace

    from calibration.file import CalibrationFileError, calibration_text, load_calibration_file
    from calibration.imu_noise import identify_imu_noise
    from calibration.imu_still import NoImuSamples, UnreadableRecording, read_still_recording
    from mifly.cli.outputs import check_output, output_path, refuse_inputs, write_output

    calib = target = plot_target = None
    if out_path is not None:          # before the work: the file must be a calibration file this tool reads
        if not os.path.isfile(out_path):
            raise CliError(f"-o {out_path}: no such calibration file: `calibrate imu` adds the IMU noise to the "
                           "calibration file of `mifly calibrate solve` (without -o it only prints)", 2)
        try:
            calib = load_calibration_file(out_path)
        except CalibrationFileError as exc:
            raise CliError(str(exc), 2) from None
        if calib.calibration.imu_noise is not None and not overwrite:
            made = (calib.provenance.get("imu_noise") or {}).get("date", "an earlier run")
            raise CliError(f"-o {out_path} already holds an imu_noise block ({made}): pass --overwrite to "
                           "replace it", 2)
        target = check_output(out_path, "-o", overwrite=True)
        refuse_inputs(target, [recording], "the recording")
    if plot_path is not None:
        plot_target = check_output(plot_path, "--plot", overwrite=overwrite)
        refuse_inputs(plot_target, [recording, out_path], "the recording or the calibration file")
    if not os.path.isfile(recording):
        raise CliError(f"{recording}: no such file", 2)
    try:
        rec = read_still_recording(recording)
    except UnreadableRecording as exc:
        raise CliError(str(exc), EXIT_UNREADABLE_RECORDING) from None
    except NoImuSamples as exc:
        raise CliError(str(exc), EXIT_NO_IMU_SAMPLES) from None
    except ValueError as exc:
        raise CliError(str(exc), 2) from None
    for w in rec.warnings:
        click.echo(f"mifly: warning: {w}", err=True)
    try:
        result = identify_imu_noise(rec.t_s, rec.gyro_rad_s, rec.accel_m_s2, t_name=rec.t_name,
                                    gyro_name=rec.gyro_name, accel_name=rec.accel_name)
    except ValueError as exc:
        raise CliError(str(exc), 2) from None
    values = result.filter_values()
    if target is not None:
        prov = dict(calib.provenance)
        prov["imu_noise"] = _imu_provenance(result, rec, recording)
        text = calibration_text(replace(calib.calibration, imu_noise=values), sigma=calib.sigma, provenance=prov)
        write_output(target, text)
    if plot_target is not None:
        from calibration.plots import plot_allan

        with output_path(plot_target) as tmp:
            plot_allan(result, tmp, title=f"{os.path.basename(recording)}: {result.duration_s:.0f} s at "
                                          f"{1.0 / result.sample_interval_s:.0f} Hz")
    if as_json:
        out = {"recording": recording, "kind": rec.kind, "axes_meaning": rec.axes, **result.to_json(),
               "warnings": list(rec.warnings), "file": out_path, "plot": plot_path}
        click.echo(json.dumps(_jsonable(out)))
        return
    for line in _imu_text(result, rec, recording):
        click.echo(line)
    for note in result.notes:
        click.echo(f"note: {note}")
    if plot_path:
        click.echo(f"plot: {plot_path}")
    if out_path:
        click.echo(f"IMU noise written to {out_path} (imu_noise; `mifly localize --method ekf` uses it)")
