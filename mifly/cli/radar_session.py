"""What the ``mifly radar`` commands share (and ``run``, ``calibrate`` and ``anchor plan --from-radar`` use).

The exit codes, opening a board on PORT (``auto`` / ``sn:SERIAL`` resolved) with every failure it can raise turned
into one actionable :class:`CliError`, the board's configuration as plain JSON, JSON on stdout, and the driver's
log on stderr: all of it with -v, otherwise only the notices a person must see (a long wait, a lost board).
"""
from __future__ import annotations

import dataclasses
import enum
import errno
import json
import logging
import math
import sys
import threading
from contextlib import contextmanager

import click

from mifly.cli.errors import CliError, refuse_non_serial_port

EXIT_NO_PORT = 3
EXIT_BUSY = 4
EXIT_NOT_P2G = 5
EXIT_FIRMWARE = 6
EXIT_LOST = 7
EXIT_USB = 8
EXIT_RECORDING = 9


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
        if "is busy:" in text:  # the port claim's own words name the holder (radar_hal.port_claim.PortBusy)
            return CliError(f"{text} (close it, e.g. another mifly or a serial terminal)", EXIT_BUSY)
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

    refuse_non_serial_port(port, "`mifly radar list`")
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


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()
