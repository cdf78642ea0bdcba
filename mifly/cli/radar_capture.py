"""``mifly radar capture`` and ``replay``: record boards' raw frames into a recording file, and summarise one.

``capture`` takes PORT or one ``--radar NAME=PORT`` per board, refuses an unwritable output before touching a board,
shows a live progress line on stderr and stops early on Ctrl-C/SIGTERM with the file closed (the summary is printed,
then ``mifly: interrupted``, exit 130); ``replay`` reads the
file back (hw_docs/recording-format.md), recovering every intact frame of a cut or damaged one.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time

import click

from mifly.cli.errors import EXIT_INTERRUPTED, CliError
from mifly.cli.outputs import check_output
from mifly.cli.params import FRAME_INTERVAL_MS, SECONDS, BoundedInt, FiniteFloat
from mifly.cli.radar_session import (EXIT_RECORDING, _emit_json, _first_line, _main_thread, _notices, _open_radar,
                                     _validate_port, device_errors, jsonable, read_device_config)


class _Progress:
    """A live progress line on stderr: rewritten in place on a terminal, one line per second otherwise."""

    def __init__(self, seconds: float, *, stream=None, clock=time.monotonic):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.seconds, self.clock = seconds, clock
        self.t0 = clock()
        self.last = -math.inf
        self.period = 0.2 if self.tty else 1.0

    def update(self, frames: dict, dropped: dict, *, lost: dict | None = None, force: bool = False) -> None:
        """``frames``/``dropped``: radar → count; ``lost``: radar → seconds it has been lost (None = connected)."""
        now = self.clock()
        if not force and now - self.last < self.period:
            return
        self.last = now
        elapsed = now - self.t0
        parts = []
        for name in frames:
            rate = frames[name] / elapsed if elapsed > 0 else 0.0
            gone = (lost or {}).get(name)
            state = f"  BOARD LOST {gone:.1f} s, reconnecting" if gone is not None else ""
            label = f"{name}: " if len(frames) > 1 else ""
            parts.append(f"{label}{frames[name]} frames {rate:6.1f} frames/s {dropped[name]} dropped{state}")
        text = f"capturing: {'  |  '.join(parts)}  {elapsed:5.1f}/{self.seconds:g} s"
        if self.tty:
            self.stream.write("\r" + text + "\x1b[K")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def finish(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _parse_radars(port, radars, name) -> dict[str, str]:
    if port and radars:
        raise click.UsageError("give either PORT or --radar NAME=PORT, not both")
    if not port and not radars:
        raise click.UsageError("give PORT (one board) or --radar NAME=PORT (one per board, e.g. H=… V=…)")
    if port:
        return {name: _validate_port(port)}
    out = {}
    for item in radars:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not value.strip():
            raise click.BadParameter(f"must be NAME=PORT, got {item!r}", param_hint="--radar")
        if key in out:
            raise click.BadParameter(f"radar {key!r} given twice", param_hint="--radar")
        out[key] = _validate_port(value.strip())
    ports = list(out.values())
    dup = next((p for p in ports if ports.count(p) > 1), None)
    if dup:
        raise click.BadParameter(f"port {dup} given for two radars", param_hint="--radar")
    return out


def _load_chirp_file(path: str) -> dict:
    import yaml

    from radar_hal.config import ChirpConfig

    try:
        with open(path, encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
    except OSError as exc:
        raise CliError(f"--chirp-config {path}: {exc.strerror or exc}", 2) from None
    except yaml.YAMLError as exc:
        raise CliError(f"--chirp-config {path} is not YAML: {_first_line(exc)}", 2) from None
    if not isinstance(doc, dict) or not isinstance(doc.get("chirp_config"), dict):
        raise CliError(f"--chirp-config {path} has no chirp_config mapping (write one with "
                       "`mifly radar configure PORT --save FILE`)", 2)
    try:
        cfg = ChirpConfig(**doc["chirp_config"])
    except (TypeError, ValueError) as exc:
        raise CliError(f"--chirp-config {path}: {_first_line(exc)}", 2) from None
    extra = {k: doc[k] for k in ("pga_level", "tx_power") if doc.get(k) is not None}
    return {"config": cfg, **extra}


@click.command("capture")
@click.argument("port", required=False)
@click.option("--radar", "radars", multiple=True, metavar="NAME=PORT",
              help="A board to record under NAME (repeat for both: --radar H=PORT --radar V=PORT), instead of PORT.")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Recording file to write (.mcap, hw_docs/recording-format.md).")
@click.option("--seconds", required=True, type=SECONDS,
              help="How long to capture.")
@click.option("--json", "as_json", is_flag=True,
              help='Print only {"frames", "dropped", "seconds", "file", "interrupted"} as JSON on stdout '
                   "(frames and dropped per radar name with --radar).")
@click.option("--frame-interval-ms", type=FRAME_INTERVAL_MS, default=None,
              help="Automatic-trigger interval (default: the board's minimum frame interval).")
@click.option("--name", default="H", show_default=True, help="Radar name in the recording (with PORT).")
@click.option("--chirp-config", "chirp_file", type=click.Path(dir_okay=False), default=None,
              help="Configure every board from this file (`mifly radar configure --save`) before recording.")
@click.option("--overwrite", is_flag=True, help="Replace FILE if it exists.")
@click.option("--timeout-s", default=2.0, show_default=True, type=FiniteFloat(0.05, 60, unit="s"),
              help="Read timeout per request.")
@click.option("--deaf-timeout-s", default=10.5, show_default=True, type=FiniteFloat(0, 60, lo_open=True, unit="s"),
              help="Silence kept before retrying a board that stopped answering (it ignores input for 10 s).")
@click.option("--pipeline-depth", type=BoundedInt(0, 32), default=None,
              help="Get-frame requests kept queued at the board (default: automatic; 0 = strictly one at a time, "
                   "the fallback if a board misbehaves with queued requests — hw_docs/position2go.md §2).")
def capture_cmd(port, radars, output, seconds, as_json, frame_interval_ms, name, chirp_file, overwrite, timeout_s,
                deaf_timeout_s, pipeline_depth):
    """Record raw frames from PORT (or every --radar NAME=PORT) for N seconds into FILE, with a live progress
    line on stderr. Ctrl-C or SIGTERM stops early, closes the file, prints the summary and exits 130.

    PORT is a device path (or pyserial URL), `auto` for the only connected board, or `sn:SERIAL`.
    """
    from radar_hal.recording import RecordingWriteError, RecordingWriter, record

    ports = _parse_radars(port, radars, name)
    target = check_output(output, "-o", overwrite=overwrite, stream=True)   # before any board is touched
    chirp = _load_chirp_file(chirp_file) if chirp_file else None
    interrupted = threading.Event()
    boards: dict = {}
    progress = _Progress(seconds)
    writer = result = None
    previous = {}
    if _main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *a: interrupted.set())
    try:
        with _notices(progress.finish):
            configs = {}
            for rname, rport in ports.items():
                with device_errors(rport):
                    p = boards[rname] = _open_radar(rport, timeout_s, deaf_timeout_s, pipeline_depth)
                    if chirp is not None:
                        p.stop_trigger()
                        p.configure(chirp["config"], pga_level=chirp.get("pga_level"),
                                    tx_power=chirp.get("tx_power"))
                    cfg = read_device_config(p)
                    if chirp is not None:  # what the board cannot report (RX spacing) comes from the file
                        cfg["chirp_config"]["rx_spacing_m"] = chirp["config"].rx_spacing_m
                    interval_s = frame_interval_ms / 1000.0 if frame_interval_ms else cfg["min_frame_interval_s"]
                    if interval_s < cfg["min_frame_interval_s"]:
                        who = "the board" if len(ports) == 1 else rname
                        raise CliError(f"--frame-interval-ms {frame_interval_ms:g} is below {who}'s minimum "
                                       f"{cfg['min_frame_interval_s'] * 1000:g} ms", 2)
                    configs[rname] = {"port": rport, **cfg, "frame_interval_s": interval_s}
            metadata = {"command": " ".join(["mifly", "radar", "capture"] + sys.argv[3:]) if sys.argv[1:3] ==
                        ["radar", "capture"] else f"mifly radar capture -o {output}", "host": os.uname().nodename}
            try:
                writer = RecordingWriter(target.real, radars=configs, metadata=metadata)
            except OSError as exc:
                raise CliError(f"-o {output} cannot be written: {exc.strerror or exc}", 2) from None
            intervals = {n: c["frame_interval_s"] for n, c in configs.items()}

            def show(fr, st, force=False):
                progress.update(fr, {n: s.dropped for n, s in st.items()},
                                lost={n: b.lost_for_s for n, b in boards.items()}, force=force)
            try:
                key = next(iter(ports))
                with device_errors(ports[key] if len(ports) == 1 else ", ".join(ports.values())):
                    result = record(writer, boards, seconds=seconds, frame_interval_s=intervals, stop=interrupted,
                                    on_progress=show)
            finally:
                stats = {n: b.stats for n, b in boards.items()}
                try:
                    writer.close(stats={n: jsonable(st) for n, st in stats.items()})
                except OSError as exc:
                    raise RecordingWriteError(output, exc, sum(writer.frames_written.values())) from None
                finally:
                    show(dict(writer.frames_written), stats, force=True)
                    progress.finish()
    except RecordingWriteError as exc:
        raise CliError(f"cannot write {output}: {exc.reason}; {exc.frames} frame(s) recorded before it failed "
                       "are in the file (`mifly radar replay` reads them)", 1) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for b in boards.values():
            b.close()
    elapsed = result.seconds
    if len(ports) == 1:
        frames, dropped = result.frames[key], int(stats[key].dropped)
    else:
        frames = dict(result.frames)
        dropped = {n: int(st.dropped) for n, st in stats.items()}
    summary = {"frames": frames, "dropped": dropped, "seconds": round(elapsed, 3), "file": os.path.abspath(output),
               "interrupted": interrupted.is_set()}
    if as_json:
        _emit_json(summary)
    else:
        note = " (interrupted)" if interrupted.is_set() else ""
        total = sum(result.frames.values())
        per = "" if len(ports) == 1 else " (" + ", ".join(f"{n} {c}" for n, c in result.frames.items()) + ")"
        drop = dropped if len(ports) == 1 else sum(dropped.values())
        click.echo(f"captured {total} frames{per} in {summary['seconds']:.3f} s "
                   f"({total / max(elapsed, 1e-9):.1f} frames/s), {drop} dropped{note} → {summary['file']}")
    if interrupted.is_set():  # the file is closed and the summary printed (hw_docs/cli.md §1)
        click.echo("mifly: interrupted", err=True)
        raise click.exceptions.Exit(EXIT_INTERRUPTED)


@click.command("replay")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
@click.option("--decode/--no-decode", default=False, help="Also decode every frame with the codec (checks payloads).")
def replay_cmd(file, as_json, decode):
    """Summarise a recording: radars, frames, time span, rate, and whether it was closed, cut or damaged.

    A recording damaged in the middle (a CRC failure, an unreadable record) is summarised with every intact frame
    before and after the damage, then reported as corrupt on stderr with a nonzero exit.
    """
    from radar_hal.recording import RecordingError, RecordingReader

    try:
        reader = RecordingReader(file)
        summary = reader.summary()
        decoded = 0
        if decode:
            for f in reader.frames():
                f.frame  # noqa: B018 - decoding is the check
                decoded += 1
    except RecordingError as exc:
        hint = (" (a flight recording: `mifly recording info FILE` reads it)" if "format version 2" in str(exc)
                else "")
        raise CliError(f"cannot read recording: {exc}{hint}", EXIT_RECORDING) from None
    except Exception as exc:  # a payload the codec rejects
        raise CliError(f"{file}: frame does not decode: {_first_line(exc)}", EXIT_RECORDING) from None
    out = {"file": os.path.abspath(file), "radars": {}, "complete": summary.complete, "truncated": summary.truncated,
           "corrupt": summary.corrupt, "damaged": [d.to_json() for d in summary.damaged],
           "frames_lost": dict(summary.frames_lost)}
    for name in reader.radars:
        n = summary.frames.get(name, 0)
        span = (summary.last_arrival_s[name] - summary.first_arrival_s[name]) if n else 0.0
        out["radars"][name] = {"frames": n, "span_s": round(span, 6),
                               "rate_hz": round((n - 1) / span, 3) if n > 1 and span > 0 else None,
                               "dropped": (summary.end or {}).get("stats", {}).get(name, {}).get("dropped")}
    if decode:
        out["decoded"] = decoded
    if as_json:
        _emit_json(out)
    else:
        state = "closed" if summary.complete else "cut short (every complete frame recovered)"
        if summary.corrupt:
            state = ("damaged (every intact frame before and after the damage recovered)" if summary.complete
                     else "damaged and cut short (every intact frame recovered)")
        click.echo(f"{out['file']}: {state}")
        for name, r in out["radars"].items():
            rate = f"{r['rate_hz']:.1f} frames/s" if r["rate_hz"] else "-"
            dropped = "" if r["dropped"] is None else f", {r['dropped']} dropped"
            lost = summary.frames_lost.get(name)
            lost = f", {lost} unreadable" if lost else ""
            click.echo(f"  {name}: {r['frames']} frames over {r['span_s']:.3f} s ({rate}{dropped}{lost})")
    if summary.corrupt:
        lost = sum(summary.frames_lost.values())
        where = ", ".join(f"bytes {d.offset}–{d.offset + d.length - 1} ({d.reason})" for d in summary.damaged[:3])
        more = f" and {len(summary.damaged) - 3} more" if len(summary.damaged) > 3 else ""
        raise CliError(f"{file}: corrupt recording: {lost} frame(s) lost in {len(summary.damaged)} damaged "
                       f"region(s): {where}{more}", EXIT_RECORDING)
