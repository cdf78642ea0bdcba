"""``mifly radar``: find, inspect, record, emulate and replay Position2Go radars.

Exit codes: 0 ok · 2 bad arguments · 3 no such port / no board · 4 port busy or no permission · 5 not a Position2Go
(no or odd reply) · 6 unexpected firmware answer · 7 board lost during the run · 8 USB reset impossible ·
9 unreadable recording.
"""
from __future__ import annotations

import dataclasses
import enum
import errno
import gc
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from contextlib import contextmanager

import click

from mifly.cli.errors import CliError, refuse_existing
from mifly.cli.params import FiniteFloat

EXIT_NO_PORT = 3
EXIT_BUSY = 4
EXIT_NOT_P2G = 5
EXIT_FIRMWARE = 6
EXIT_LOST = 7
EXIT_USB = 8
EXIT_RECORDING = 9


# --- helpers --------------------------------------------------------------------------------------------------------
def jsonable(obj):
    """Driver reply objects (dataclasses, named tuples, enums, bytes, numpy scalars) → plain JSON values."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, enum.Enum):
        return obj.name
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if hasattr(obj, "_asdict"):
        return {k: jsonable(v) for k, v in obj._asdict().items()}
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy array or scalar
        return jsonable(obj.tolist())
    return str(obj)


def _hex_id(ctx, param, value):
    if value is None:
        return None
    try:
        v = int(str(value), 0)
    except ValueError:
        raise click.BadParameter(f"must be a USB id such as 0x058B, got {value!r}") from None
    if not 0 <= v <= 0xFFFF:
        raise click.BadParameter(f"must be within 0x0000…0xFFFF, got {value!r}")
    return v


def _emit_json(obj) -> None:
    click.echo(json.dumps(obj, indent=None, separators=(", ", ": ")))


def _err(text: str) -> None:
    click.echo(text, err=True)


@contextmanager
def device_errors(port: str):
    """Turn what opening/talking to a board can raise into one actionable :class:`CliError`."""
    import serial

    from radar_hal import errors as hal

    try:
        yield
    except CliError:
        raise
    except hal.NotAPosition2Go as exc:
        raise CliError(f"{port} is not a Position2Go ({_first_line(exc, port)}): check the port with "
                       "`mifly radar list`", EXIT_NOT_P2G) from None
    except hal.ReadTimeout as exc:
        raise CliError(f"{port} did not answer in time ({_first_line(exc, port)}): is it a Position2Go? "
                       "Re-plug it (a confused board ignores input for 10 s)", EXIT_NOT_P2G) from None
    except hal.DeviceGone as exc:
        raise CliError(f"lost {port} ({_first_line(exc, port)}): check the cable and `mifly radar list`",
                       EXIT_LOST) from None
    except (hal.DeviceStatusError, hal.ProtocolError, hal.VerificationError) as exc:
        raise CliError(f"unexpected firmware answer from {port}: {_first_line(exc, port)} "
                       "(expected Position2Go firmware 1.x; see hw_docs/radar-setup.md)", EXIT_FIRMWARE) from None
    except (serial.SerialException, OSError) as exc:
        raise _port_error(port, exc) from None


def _first_line(exc: BaseException, port: str | None = None) -> str:
    text = str(exc).strip()
    text = text.splitlines()[0] if text else type(exc).__name__
    if port:  # the driver prefixes its messages with the port, which the CLI line already names
        for prefix in (f"{port} does not answer like a Position2Go: ", f"{port}: "):
            text = text.replace(prefix, "")
    return text


def _port_error(port: str, exc: BaseException) -> CliError:
    code = getattr(exc, "errno", None)
    text = _first_line(exc)
    low = text.lower()
    if code == errno.ENOENT or "no such file" in low or "could not open port" in low and "errno 2]" in low:
        return CliError(f"no such port: {port} (connected boards: `mifly radar list`)", EXIT_NO_PORT)
    if code in (errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK) or "exclusively lock" in low or "busy" in low:
        return CliError(f"port {port} is busy: another program has it open (close it, e.g. another mifly or a "
                        "serial terminal; `fuser` shows who)", EXIT_BUSY)
    if code in (errno.EACCES, errno.EPERM) or "permission denied" in low:
        return CliError(f"no permission to open {port}: install hw_docs/udev/90-position2go.rules or join the "
                        "dialout group (hw_docs/radar-setup.md)", EXIT_BUSY)
    if code in (errno.ENOTTY, errno.EISDIR) or "inappropriate ioctl" in low or "is a directory" in low:
        return CliError(f"{port} is not a serial port: pass a board's port (`mifly radar list`)", EXIT_NOT_P2G)
    if code in (errno.ENXIO, errno.ENODEV, errno.EIO):
        return CliError(f"{port} is gone or not working ({text}): re-plug the board", EXIT_LOST)
    return CliError(f"cannot use {port}: {text}", EXIT_NO_PORT)


def _open_radar(port: str, timeout_s: float, deaf_timeout_s: float | None = None, pipeline_depth: int | None = None):
    from radar_hal.driver import Position2Go

    kwargs = {"timeout_s": timeout_s, "pipeline_depth": pipeline_depth}
    if deaf_timeout_s is not None:
        kwargs["deaf_timeout_s"] = deaf_timeout_s
    p = Position2Go(port, **kwargs)
    p.open()
    return p


def read_device_config(p) -> dict:
    """Everything ``info`` shows and a recording stores, as plain JSON (stops the automatic trigger first)."""
    p.stop_trigger()
    cfg = {
        "endpoints": jsonable(p.endpoints),
        "firmware_info": jsonable(p.firmware_info()),
        "device_info": jsonable(p.device_info()),
        "frame_format": jsonable(p.frame_format()),
        "fmcw_config": jsonable(p.fmcw_config()),
        "adc_config": jsonable(p.adc_config()),
        "pga_level": jsonable(p.pga_level()),
        "chirp_duration_s": float(p.chirp_duration_s()),
        "min_frame_interval_s": float(p.min_frame_interval_s()),
        "chirp_config": jsonable(p.chirp_config()),
    }
    return cfg


def _format_value(v) -> str:
    if isinstance(v, dict):
        return ", ".join(f"{k}={_format_value(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "[" + ", ".join(_format_value(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _validate_port(port: str) -> str:
    """PORT as given, or resolved: ``auto`` = the only connected board, ``sn:<serial>`` = the board with it."""
    if not port or not port.strip():
        raise click.BadParameter("PORT must not be empty")
    if port != "auto" and not port.startswith("sn:"):
        return port
    from radar_hal import discovery

    try:
        if port == "auto":
            return discovery.select_port(discovery.list_boards())
        return discovery.select_port(discovery.list_boards(), serial_number=port[3:])
    except discovery.DiscoveryError as exc:
        raise CliError(str(exc), EXIT_NO_PORT) from None


# --- the group ------------------------------------------------------------------------------------------------------
def configure_logging(verbose: int, name: str = "radar_hal") -> None:
    """Events of logger ``name`` (default the drivers': resyncs, reconnects) go to stderr only when asked: errors
    already end as one line."""
    logger = logging.getLogger(name)
    for h in list(logger.handlers):
        if getattr(h, "_mifly_cli", False):
            logger.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr) if verbose else logging.NullHandler()
    handler._mifly_cli = True
    handler.setFormatter(logging.Formatter("mifly: %(levelname)s %(name)s: %(message)s"))
    logger.addHandler(handler)
    # quiet: NOTSET (inherit) plus a NullHandler, which keeps logging's last-resort stderr printer away
    logger.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO if verbose else logging.NOTSET)


@click.group()
@click.option("-v", "--verbose", count=True, help="Log driver events (resyncs, reconnects) on stderr; -vv: debug.")
def radar(verbose):
    """Position2Go radars: list, info, capture, emulate, replay, usb-reset.

    Exit codes: 3 no such port/board, 4 busy or no permission, 5 not a Position2Go, 6 unexpected firmware answer,
    7 board lost, 8 USB reset impossible, 9 unreadable recording.
    """
    configure_logging(verbose)


@radar.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON array of boards on stdout.")
@click.option("--vid", default="0x058B", callback=_hex_id, show_default=True, help="USB vendor id to match.")
@click.option("--pid", default="0x0058", callback=_hex_id, show_default=True, help="USB product id to match.")
def list_cmd(as_json, vid, pid):
    """Show connected boards (port, serial number, USB location and descriptors)."""
    from radar_hal.discovery import list_boards

    boards = list_boards(vid=vid, pid=pid)
    if as_json:
        _emit_json([b.to_json() for b in boards])
        return
    if not boards:
        _err(f"no Position2Go boards found (USB {vid:04x}:{pid:04x}); plug one in or see hw_docs/radar-setup.md")
        return
    for b in boards:
        click.echo(f"{b.port}  serial={b.serial_number or '?'}  usb={b.vid:04x}:{b.pid:04x}  "
                   f"location={b.location or '?'}  {b.description or ''}".rstrip())
        if b.usb is not None:
            u = b.usb
            click.echo(f"    bus {u.bus} address {u.address} ports {'.'.join(map(str, u.port_numbers or ()))}  "
                       f"USB {u.usb_version} {u.speed or ''}  device {u.device_version}  "
                       f"{u.manufacturer or ''} {u.product or ''}".rstrip())
        if b.usb_note:
            click.echo(f"    note: {b.usb_note}")


@radar.command("info")
@click.argument("port", callback=lambda c, p, v: _validate_port(v))
@click.option("--json", "as_json", is_flag=True, help="Print the configuration as one JSON object on stdout.")
@click.option("--timeout-s", default=2.0, show_default=True, type=FiniteFloat(0.05, 60, unit="s"),
              help="Read timeout per request.")
@click.option("--deaf-timeout-s", default=10.5, show_default=True, type=FiniteFloat(0, 60, lo_open=True, unit="s"),
              help="Silence kept before retrying a board that stopped answering (it ignores input for 10 s).")
def info_cmd(port, as_json, timeout_s, deaf_timeout_s):
    """Firmware, device info, frame format, FMCW, ADC and timing of the board on PORT.

    PORT is a device path (or pyserial URL), `auto` for the only connected board, or `sn:SERIAL`.
    """
    with _notices(), device_errors(port):
        p = _open_radar(port, timeout_s, deaf_timeout_s)
        try:
            cfg = read_device_config(p)
        finally:
            p.close()
    cfg = {"port": port, **cfg}
    if as_json:
        _emit_json(cfg)
        return
    labels = [("firmware_info", "firmware"), ("device_info", "device"), ("frame_format", "frame format"),
              ("fmcw_config", "FMCW"), ("adc_config", "ADC"), ("pga_level", "PGA level"),
              ("chirp_duration_s", "chirp duration s"), ("min_frame_interval_s", "min frame interval s"),
              ("endpoints", "endpoints"), ("chirp_config", "chirp config")]
    click.echo(f"port: {port}")
    for key, label in labels:
        click.echo(f"{label}: {_format_value(cfg[key])}")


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


class _Notices(logging.Handler):
    """Driver events a person must see even without -v (a long wait, a lost board): one stderr line each."""

    def __init__(self, before=None):
        super().__init__(logging.WARNING)
        self.before = before  # called first (e.g. to end a progress line)

    def emit(self, record):
        if getattr(record, "notice", False):
            if self.before:
                self.before()
            sys.stderr.write(f"mifly: note: {record.getMessage()}\n")
            sys.stderr.flush()


@contextmanager
def _notices(before=None):
    logger = logging.getLogger("radar_hal")
    if any(getattr(h, "_mifly_cli", False) and isinstance(h, logging.StreamHandler) for h in logger.handlers):
        yield  # -v already prints every driver event
        return
    handler = _Notices(before)
    logger.addHandler(handler)
    old = logger.level
    if logger.level == logging.NOTSET or logger.level > logging.WARNING:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old)


def _probe_output(path: str, option: str = "-o") -> None:
    """Refuse an output file that cannot be created before any board is touched (exit 2)."""
    existed = os.path.exists(path)
    try:
        if existed:
            with open(path, "r+b"):
                pass
        else:
            with open(path, "xb"):
                pass
            os.unlink(path)
    except OSError as exc:
        raise CliError(f"{option} {path} cannot be written: {exc.strerror or exc}", 2) from None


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


@radar.command("capture")
@click.argument("port", required=False)
@click.option("--radar", "radars", multiple=True, metavar="NAME=PORT",
              help="A board to record under NAME (repeat for both: --radar H=PORT --radar V=PORT), instead of PORT.")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False),
              help="Recording file to write (.mcap, hw_docs/recording-format.md).")
@click.option("--seconds", required=True, type=FiniteFloat(0, 86400, lo_open=True, unit="s"),
              help="How long to capture.")
@click.option("--json", "as_json", is_flag=True,
              help='Print only {"frames", "dropped", "seconds", "file", "interrupted"} as JSON on stdout '
                   "(frames and dropped per radar name with --radar).")
@click.option("--frame-interval-ms", type=FiniteFloat(0, 60000, lo_open=True, unit="ms"), default=None,
              help="Automatic-trigger interval (default: the board's minimum frame interval).")
@click.option("--name", default="H", show_default=True, help="Radar name in the recording (with PORT).")
@click.option("--chirp-config", "chirp_file", type=click.Path(dir_okay=False), default=None,
              help="Configure every board from this file (`mifly radar configure --save`) before recording.")
@click.option("--overwrite", is_flag=True, help="Replace FILE if it exists.")
@click.option("--timeout-s", default=2.0, show_default=True, type=FiniteFloat(0.05, 60, unit="s"),
              help="Read timeout per request.")
@click.option("--deaf-timeout-s", default=10.5, show_default=True, type=FiniteFloat(0, 60, lo_open=True, unit="s"),
              help="Silence kept before retrying a board that stopped answering (it ignores input for 10 s).")
@click.option("--pipeline-depth", type=click.IntRange(0, 32), default=None,
              help="Get-frame requests kept queued at the board (default: automatic; 0 = strictly one at a time, "
                   "the fallback if a board misbehaves with queued requests — hw_docs/position2go.md §2).")
def capture_cmd(port, radars, output, seconds, as_json, frame_interval_ms, name, chirp_file, overwrite, timeout_s,
                deaf_timeout_s, pipeline_depth):
    """Record raw frames from PORT (or every --radar NAME=PORT) for N seconds into FILE, with a live progress
    line on stderr. Ctrl-C or SIGTERM stops early and closes the file.

    PORT is a device path (or pyserial URL), `auto` for the only connected board, or `sn:SERIAL`.
    """
    from radar_hal.recording import RecordingWriteError, RecordingWriter, record

    ports = _parse_radars(port, radars, name)
    if os.path.isdir(output):
        raise click.BadParameter(f"{output} is a directory", param_hint="-o")
    refuse_existing(output, overwrite, "-o")
    chirp = _load_chirp_file(chirp_file) if chirp_file else None
    _probe_output(output)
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
                writer = RecordingWriter(output, radars=configs, metadata=metadata)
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


@radar.command("configure")
@click.argument("port", callback=lambda c, p, v: _validate_port(v))
@click.option("--samples", "samples_per_chirp", type=click.Choice(["32", "64", "128", "256"]), default=None,
              help="Samples per chirp and RX.")
@click.option("--chirps", "chirps_per_frame", type=click.IntRange(1, 64), default=None, help="Chirps per frame.")
@click.option("--f-lower-hz", type=FiniteFloat(24.0e9, 24.25e9, unit="Hz"), default=None, help="Chirp start.")
@click.option("--f-upper-hz", type=FiniteFloat(24.0e9, 24.25e9, unit="Hz"), default=None, help="Chirp stop.")
@click.option("--num-rx", type=click.IntRange(1, 2), default=None, help="Receive antennas in each frame.")
@click.option("--rx-spacing-mm", type=FiniteFloat(0.1, 100, unit="mm"), default=None,
              help="RX1–RX2 spacing of this hardware revision (6.22 mm on HW 1.2; the board cannot report it).")
@click.option("--pga-level", type=click.IntRange(0, 7), default=None, help="IF gain (PGA112 level).")
@click.option("--tx-power", type=click.IntRange(0, 7), default=None, help="TX power setting.")
@click.option("--save", "save", type=click.Path(dir_okay=False), default=None,
              help="Also write the configuration applied to this YAML file (for `capture --chirp-config`).")
@click.option("--overwrite", is_flag=True, help="Replace the --save file if it exists.")
@click.option("--json", "as_json", is_flag=True, help="Print the configuration read back as JSON on stdout.")
@click.option("--timeout-s", default=2.0, show_default=True, type=FiniteFloat(0.05, 60, unit="s"),
              help="Read timeout per request.")
def configure_cmd(port, samples_per_chirp, chirps_per_frame, f_lower_hz, f_upper_hz, num_rx, rx_spacing_mm,
                  pga_level, tx_power, save, overwrite, as_json, timeout_s):
    """Set the chirp configuration of the board on PORT, read it back and verify it.

    Options not given keep the board's current value. The board forgets its configuration at power-up: record
    with `capture --chirp-config FILE` (FILE from --save) so every capture applies it again.
    """
    from radar_hal.config import ChirpConfig

    if save:
        refuse_existing(save, overwrite, "--save")
    changes = {k: v for k, v in (("samples_per_chirp", None if samples_per_chirp is None else int(samples_per_chirp)),
                                 ("chirps_per_frame", chirps_per_frame), ("f_lower_hz", f_lower_hz),
                                 ("f_upper_hz", f_upper_hz), ("num_rx", num_rx),
                                 ("rx_spacing_m", None if rx_spacing_mm is None else rx_spacing_mm / 1000.0))
               if v is not None}
    with _notices(), device_errors(port):
        p = _open_radar(port, timeout_s)
        try:
            p.stop_trigger()
            current = p.chirp_config()
            try:
                wanted = current.with_(sample_rate_hz=None, **changes)
            except ValueError as exc:
                raise CliError(f"configure: {_first_line(exc)}", 2) from None
            p.configure(wanted, pga_level=pga_level, tx_power=tx_power)
            cfg = read_device_config(p)
        finally:
            p.close()
    cfg["chirp_config"]["rx_spacing_m"] = wanted.rx_spacing_m
    doc = {"port": port, "chirp_config": cfg["chirp_config"], "pga_level": cfg["pga_level"],
           "tx_power": jsonable(cfg["fmcw_config"]).get("tx_power"), "min_frame_interval_s": cfg["min_frame_interval_s"]}
    if save:
        import yaml

        keep = {k: v for k, v in cfg["chirp_config"].items() if k in ChirpConfig.__dataclass_fields__
                and k != "adc_bits"}
        try:
            with open(save, "w", encoding="utf-8") as fh:
                yaml.safe_dump({"chirp_config": keep, "pga_level": doc["pga_level"], "tx_power": doc["tx_power"]},
                               fh, sort_keys=False)
        except OSError as exc:
            raise CliError(f"--save {save} cannot be written: {exc.strerror or exc}", 2) from None
    if as_json:
        _emit_json(doc)
        return
    c = cfg["chirp_config"]
    click.echo(f"{port}: {c['samples_per_chirp']} samples × {c['chirps_per_frame']} chirps, "
               f"{c['f_lower_hz'] / 1e9:.4f}–{c['f_upper_hz'] / 1e9:.4f} GHz, {c['num_rx']} RX "
               f"({c['rx_spacing_m'] * 1000:g} mm apart), PGA {doc['pga_level']}, TX power {doc['tx_power']}, "
               f"min frame interval {doc['min_frame_interval_s'] * 1000:g} ms (verified)"
               + (f"; saved to {save}" if save else ""))


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@radar.command("replay")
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
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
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


@radar.command("usb-reset")
@click.argument("serial_number")
@click.option("--vid", default="0x058B", callback=_hex_id, show_default=True)
@click.option("--pid", default="0x0058", callback=_hex_id, show_default=True)
def usb_reset_cmd(serial_number, vid, pid):
    """USB-reset the board with SERIAL_NUMBER (recovers a board that stopped answering)."""
    from radar_hal.discovery import DiscoveryError, usb_reset

    try:
        details = usb_reset(serial_number, vid=vid, pid=pid)
    except DiscoveryError as exc:
        raise CliError(str(exc), EXIT_USB) from None
    click.echo(f"reset {serial_number} (bus {details.bus} address {details.address}); "
               "it re-enumerates in about a second — check `mifly radar list` for its port")


# --- emulate --------------------------------------------------------------------------------------------------------
class _FlightClock:
    """Maps the emulators' monotonic clock onto simulated flight time (0 when the first board starts)."""

    def __init__(self, t0_s: float, readout_s: float = 0.0):
        self.t0_s, self.readout_s = t0_s, readout_s

    def source(self, synthesizer):
        # The emulator passes the time the frame became ready (its chirps ended readout_s before); the simulator
        # wants the acquisition start (hw_docs/frames.md §8).
        def frame(config, frame_number, t_ready_s):
            t_start = t_ready_s - self.readout_s - config.frame_duration_s - self.t0_s
            return synthesizer(config, frame_number, max(0.0, t_start))
        return frame


def _frame_source(index: int, seed: int, t0_s: float, readout_s: float = 0.0):
    """Board ``index``'s frame source: the simulator's H (0) or V (1) radar flying the first demo flight."""
    import mifly.sim as sim

    _name, scenario, trajectory = sim.demo_scenarios(seed)[0]
    return _FlightClock(t0_s, readout_s).source(sim.FrameSynthesizer(scenario, trajectory,
                                                                     radar=BOARD_NAMES[index]))


@dataclasses.dataclass(frozen=True)
class _BoardTiming:
    """The emulated boards' timing options (``emulate --readout-ms`` …), as emulator keyword arguments."""

    readout_ms: float = 0.0
    clock_drift_ppm: tuple = ()
    link_bytes_per_s: float | None = None
    link_latency_ms: float = 0.0
    link_jitter_ms: float = 0.0

    def emulator_kwargs(self, index: int) -> dict:
        drift = self.clock_drift_ppm
        return {"readout_s": self.readout_ms * 1e-3,
                "clock_drift_ppm": float(drift[min(index, len(drift) - 1)]) if drift else 0.0,
                "link_bytes_per_s": self.link_bytes_per_s, "link_latency_s": self.link_latency_ms * 1e-3,
                "link_jitter_s": self.link_jitter_ms * 1e-3}

    def argv(self) -> list:
        out = ["--readout-ms", repr(self.readout_ms), "--link-latency-ms", repr(self.link_latency_ms),
               "--link-jitter-ms", repr(self.link_jitter_ms)]
        for d in self.clock_drift_ppm:
            out += ["--clock-drift-ppm", repr(d)]
        if self.link_bytes_per_s is not None:
            out += ["--link-bytes-per-s", repr(self.link_bytes_per_s)]
        return out


BOARD_NAMES = ("H", "V")


@radar.command("emulate")
@click.option("--count", type=click.IntRange(1, 2), default=1, show_default=True,
              help="Boards to emulate (2 = the H and V radars of one simulated flight, one process each).")
@click.option("--seed", type=int, default=0, show_default=True, help="Simulation seed.")
@click.option("--deaf-timeout-s", type=FiniteFloat(0, 60, lo_open=True, unit="s"), default=10.0, show_default=True,
              help="How long an emulated board ignores input after a framing error (10 s on the real board).")
@click.option("--frames", "frame_kind", type=click.Choice(["sim", "noise"]), default="sim", show_default=True,
              help="Frame content: the physics simulator, or the emulator's own noise frames (fast).")
@click.option("--firmware", default="1.1.0", show_default=True,
              help="Firmware version the board reports; below 1.1.0 it behaves as the older generation.")
@click.option("--endpoints", type=click.Choice(["6", "8"]), default=None,
              help="Endpoint layout (default: 8 for firmware ≥ 1.1.0, else 6).")
@click.option("--temperature-mode", type=click.Choice(["on_change", "every_frame"]), default=None,
              help="When the board sends a temperature message (default by generation).")
@click.option("--adc-notify/--no-adc-notify", default=None,
              help="ADC-configuration notification after set-frame-format (default by generation).")
@click.option("--fft-info/--no-fft-info", default=None, help="Whether the FFT-info query exists (default by generation).")
@click.option("--rx-mask-selection/--no-rx-mask-selection", default=None,
              help="Whether frames honour rx_mask (default by generation; older boards always send both RX).")
@click.option("--rx-mask-zero", type=click.Choice(["accept", "reject"]), default="accept", show_default=True,
              help="What set-frame-format does with rx_mask 0 (uncertain on the real board).")
@click.option("--rx-buffer-bytes", type=click.IntRange(1, 0xFFFF), default=512, show_default=True,
              help="Device receive buffer; longer host payloads get status 0x0006.")
@click.option("--algorithm-time-us", type=click.IntRange(0, 1_000_000), default=0, show_default=True,
              help="Added to the minimum frame interval (12000 when the FMCW-algorithm build flag is set).")
@click.option("--reset-hook", type=click.Choice(["empty", "reboot", "none"]), default="empty", show_default=True,
              help="Firmware-reset behaviour: two OK statuses (P2G), one OK then a reboot, or status 0xFFFF.")
@click.option("--boot-trigger-us", type=click.IntRange(0, 0xFFFFFFFF), default=150_000, show_default=True,
              help="Automatic-trigger interval at power-on (0 = not running).")
@click.option("--doppler-build", is_flag=True, help="Emulate a Doppler firmware build (one chirp per frame).")
@click.option("--board-index", type=click.IntRange(0, 1), default=None, hidden=True,
              help="Serve only this board of --count (used for the per-board processes).")
@click.option("--flight-t0-s", type=float, default=None, hidden=True,
              help="Monotonic clock time at which the simulated flight starts (shared by the board processes).")
@click.option("--readout-ms", type=FiniteFloat(0, 1000, unit="ms"), default=0.0, show_default=True,
              help="Time from a frame's last chirp to the frame going out (unknown for the real board).")
@click.option("--clock-drift-ppm", type=FiniteFloat(-10000, 10000, unit="ppm"), multiple=True,
              help="Crystal error of each board's frame timer (repeat per board; one value: every board).")
@click.option("--link-bytes-per-s", type=FiniteFloat(1, 1e10, unit="bytes/s"), default=None,
              help="USB-like link throughput: a message takes its length / this to come through [instantaneous].")
@click.option("--link-latency-ms", type=FiniteFloat(0, 1000, unit="ms"), default=0.0, show_default=True,
              help="Fixed delay of every message through the link.")
@click.option("--link-jitter-ms", type=FiniteFloat(0, 1000, unit="ms"), default=0.0, show_default=True,
              help="Extra delay of each message, uniform in [0, this).")
def emulate_cmd(count, seed, deaf_timeout_s, frame_kind, firmware, endpoints, temperature_mode, adc_notify,
                fft_info, rx_mask_selection, rx_mask_zero, rx_buffer_bytes, algorithm_time_us, reset_hook,
                boot_trigger_us, doppler_build, board_index, flight_t0_s, readout_ms, clock_drift_ppm,
                link_bytes_per_s, link_latency_ms, link_jitter_ms):
    """Emulated Position2Go boards on pseudo-terminals; prints each device path on its own line when ready.

    Serves until SIGINT or SIGTERM. With --count 2 each board is served by its own process (as real boards are
    separate devices), so neither waits for the other's frame synthesis or interpreter lock. The firmware
    generation and the points the fact sheet leaves uncertain are options, and the timing options model the board's
    readout, its crystal and a USB link (hw_docs/position2go.md).
    """
    device = dict(firmware=firmware, endpoints=None if endpoints is None else int(endpoints),
                  temperature_mode=temperature_mode, adc_notify_on_frame_format=adc_notify, fft_info=fft_info,
                  rx_mask_selection=rx_mask_selection, rx_mask_zero=rx_mask_zero, rx_buffer_bytes=rx_buffer_bytes,
                  algorithm_time_us=algorithm_time_us, reset_hook=None if reset_hook == "none" else reset_hook,
                  boot_trigger_us=boot_trigger_us, doppler_build=doppler_build)
    from radar_hal.emulator import Position2GoEmulator
    try:  # refuse a bad combination before anything is served
        Position2GoEmulator(**device)
    except ValueError as exc:
        raise CliError(f"emulate: {exc}", 2) from None
    if len(clock_drift_ppm) > count:
        raise click.BadParameter(f"give at most --count ({count}) values", param_hint="--clock-drift-ppm")
    timing = _BoardTiming(readout_ms, tuple(clock_drift_ppm), link_bytes_per_s, link_latency_ms, link_jitter_ms)
    if flight_t0_s is None:
        flight_t0_s = time.monotonic()
    if frame_kind == "sim" and seed < 0:
        raise click.BadParameter("must be >= 0 for the simulator", param_hint="--seed")
    if board_index is not None and board_index >= count:
        raise click.BadParameter(f"must be below --count ({count})", param_hint="--board-index")
    done = threading.Event()
    previous = {}
    if _main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *a: done.set())
    try:
        if board_index is None and count > 1:
            parent = click.get_current_context().parent
            verbose = (parent.params.get("verbose") or 0) if parent is not None else 0
            _serve_in_processes(count, seed, deaf_timeout_s, frame_kind, flight_t0_s, done, verbose, timing,
                                click.get_current_context())
        else:
            indices = range(count) if board_index is None else [board_index]
            # a per-board process also ends when the process that started it is gone (killed without a signal)
            parent = os.getppid() if board_index is not None else None
            _serve_here(indices, seed, deaf_timeout_s, frame_kind, flight_t0_s, done, parent, timing, device)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve_here(indices, seed: int, deaf_timeout_s: float, frame_kind: str, flight_t0_s: float,
                done: threading.Event, parent_pid: int | None = None, timing: _BoardTiming = _BoardTiming(),
                device: dict | None = None) -> None:
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    servers = []
    try:
        for i in indices:
            kw = timing.emulator_kwargs(i)
            source = _frame_source(i, seed, flight_t0_s, kw["readout_s"]) if frame_kind == "sim" else None
            emulator = Position2GoEmulator(source, clock=time.monotonic, deaf_timeout_s=deaf_timeout_s,
                                           seed=seed * 2 + i, **kw, **(device or {}))
            server = PtyServer(emulator)
            server.start()
            servers.append((BOARD_NAMES[i], server))
            click.echo(server.device_path)
            sys.stdout.flush()
            _err(f"emulated Position2Go {BOARD_NAMES[i]} on {server.device_path}")
        gc.freeze()  # the set-up objects never become garbage: spare every full collection from walking them
        while not done.wait(0.5):
            if parent_pid is not None and os.getppid() != parent_pid:
                break
            failed = next(((n, s) for n, s in servers if s.error is not None), None)
            if failed is not None:
                raise CliError(f"emulated Position2Go {failed[0]} failed: {_first_line(failed[1].error)}", 1)
    finally:
        for name, server in servers:
            server.close()
            emu = server.emulator
            _err(f"emulated Position2Go {name}: {emu.frames_sent} frames sent, {emu.frames_overwritten} overwritten "
                 f"before the host fetched them (host up to {emu.host_late_max_s * 1e3:.1f} ms late)")
            for o in emu.overwrites:
                since = (f"{(o.request_s - o.previous_sent_s) * 1e3:.1f} ms after the frame before was sent"
                         if math.isfinite(o.previous_sent_s) else "before any frame was sent")
                logging.getLogger("radar_hal.emulator").info(
                    "%s: frames %d…%d overwritten unfetched; the host's request came at %.6f s (monotonic), "
                    "%s (emulator lag credited %.1f ms)", name, o.first, o.first + o.count - 1, o.request_s, since,
                    o.lag_s * 1e3)


def _device_args(ctx: click.Context) -> list[str]:
    """The device options of ``ctx`` (the emulate command) as command-line words, for a per-board process."""
    words = []
    for param in ctx.command.params:
        if param.name in ("count", "seed", "deaf_timeout_s", "frame_kind", "board_index", "flight_t0_s",
                          "readout_ms", "clock_drift_ppm", "link_bytes_per_s", "link_latency_ms", "link_jitter_ms") \
                or ctx.get_parameter_source(param.name) != click.core.ParameterSource.COMMANDLINE:
            continue
        value = ctx.params[param.name]
        if param.is_flag and param.secondary_opts:
            words.append(param.opts[0] if value else param.secondary_opts[0])
        elif param.is_flag:
            if value:
                words.append(param.opts[0])
        else:
            words += [param.opts[0], str(value)]
    return words


def _serve_in_processes(count: int, seed: int, deaf_timeout_s: float, frame_kind: str, flight_t0_s: float,
                        done: threading.Event, verbose: int, timing: _BoardTiming = _BoardTiming(),
                        ctx: click.Context | None = None) -> None:
    """One child process per board; their device paths are printed in board order as each becomes ready."""
    import subprocess

    base = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar"] + ["-v"] * verbose + [
        "emulate", "--count", str(count), "--seed", str(seed), "--deaf-timeout-s", repr(deaf_timeout_s),
        "--frames", frame_kind, "--flight-t0-s", repr(flight_t0_s)] + timing.argv() + (_device_args(ctx) if ctx else [])
    children = []
    try:
        for i in range(count):
            children.append(subprocess.Popen(base + ["--board-index", str(i)], stdout=subprocess.PIPE, text=True,
                                             stdin=subprocess.DEVNULL))
        for i, child in enumerate(children):
            line = child.stdout.readline()  # the child prints its path when ready, or exits with its error
            if not line:
                raise CliError(f"emulated Position2Go {BOARD_NAMES[i]} did not start (exit code {child.wait()})", 1)
            click.echo(line.strip())
            sys.stdout.flush()
        while not done.wait(0.5):
            for i, child in enumerate(children):
                if child.poll() is not None:
                    raise CliError(f"emulated Position2Go {BOARD_NAMES[i]} stopped (exit code {child.returncode})",
                                   1)
    finally:
        for child in children:
            if child.poll() is None:
                child.terminate()
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            child.stdout.close()
