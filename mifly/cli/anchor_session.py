"""What the ``mifly anchor`` commands share: exit codes, options and the connection to the anchor on PORT.

The exit codes (hw_docs/cli.md), the duration type and the per-command ``--timeout-s`` / ``--wait-s`` / ``--json``
options, the group's options object, :func:`_connect` (an open AnchorClient whose device errors become one-line
CliErrors with their exit codes), and the reading of replies: typed fields, the channels' state as text.
"""
from __future__ import annotations

import functools
import json
import re
from contextlib import contextmanager

import click

from anchor_fw.client import (CHANNELS, AnchorClient, AnchorError, AnchorProtocolError, AnchorReplyError,
                              AnchorSettings, AnchorTimeout, stored_f_hz)
from anchor_fw.discovery import DiscoveryError, resolve_port
from mifly.cli.errors import EXIT_NOT_A_SERIAL_PORT, CliError, refuse_non_serial_port
from mifly.cli.params import FiniteFloat

EXIT_BAD_INPUT = 2
EXIT_PORT = 3
EXIT_REFUSED = 4
EXIT_NO_REPLY = 5
EXIT_PLANNER = 6
EXIT_NOT_CONFIRMED = 40


#: A duration option: a finite number of seconds > 0 (the shared type, mifly.cli.params).
SECONDS = FiniteFloat(0, None, lo_open=True, unit="seconds")
DEFAULT_TIMEOUT_S = 1.0


class _Options:
    def __init__(self, timeout_s, retries, vid, pid):
        self.timeout_s, self.retries, self.vid, self.pid = timeout_s, retries, vid, pid


def _set_timeout(ctx, param, value):
    if value is not None:
        ctx.find_object(_Options).timeout_s = value
    return value


def _reply_timeout(f):
    """``--timeout-s`` on a command: the deadline of each reply (overrides the group's)."""
    return click.option("--timeout-s", type=SECONDS, default=None, expose_value=False, callback=_set_timeout,
                        help=f"Seconds to wait for each reply [{DEFAULT_TIMEOUT_S:g}].")(f)


def _wait_option(default_s: float, help_text: str, *old_names: str):
    """``--wait-s`` (how long to keep trying for the outcome), with older spellings accepted but hidden."""
    def deco(f):
        @functools.wraps(f)
        def wrapper(*args, wait_s=None, old_wait_s=None, **kwargs):
            if wait_s is None:
                wait_s = default_s if old_wait_s is None else old_wait_s
            return f(*args, wait_s=wait_s, **kwargs)
        wrapper = click.option("--wait-s", "wait_s", type=SECONDS, default=None,
                               help=f"{help_text} [{default_s:g}]")(wrapper)
        if old_names:
            wrapper = click.option(*old_names, "old_wait_s", type=SECONDS, default=None, hidden=True)(wrapper)
        return wrapper
    return deco


def _json_flag(f):
    return click.option("--json", "as_json", is_flag=True, help="Print one JSON object on stdout.")(f)


def _reads_port(json_help: str):
    """The decorators of a command that reads the anchor on PORT and reports: the PORT argument, ``--json`` (with
    ``json_help``), ``--timeout-s``, and the group's options passed as the first argument."""
    def deco(f):
        for opt in reversed([click.argument("port"), click.option("--json", "as_json", is_flag=True, help=json_help),
                             _reply_timeout, click.pass_obj]):
            f = opt(f)
        return f
    return deco


@contextmanager
def _connect(opts: _Options, port: str):
    """An open AnchorClient on PORT; device errors become one-line CliErrors with their exit codes."""
    try:
        device = resolve_port(port, vid=opts.vid, pid=opts.pid)
    except DiscoveryError as exc:
        raise CliError(str(exc), EXIT_PORT) from None
    refuse_non_serial_port(device, "`mifly anchor list`")
    client = AnchorClient(device, timeout_s=opts.timeout_s, retries=opts.retries)
    try:
        try:
            client.open()
        except AnchorError as exc:
            low = str(exc).lower()
            if "inappropriate ioctl" in low or "is a directory" in low:   # as radar_session maps it
                raise CliError(f"{device} is not a serial port: pass a board's port (`mifly anchor list`)",
                               EXIT_NOT_A_SERIAL_PORT) from None
            raise CliError(f"{exc}; check the port (`mifly anchor list`) and that no other program holds it",
                           EXIT_PORT) from None
        yield client
    except AnchorReplyError as exc:
        raise CliError(f"{device}: {exc}", EXIT_REFUSED) from None
    except AnchorTimeout as exc:
        raise CliError(f"{device}: {exc}; is the anchor firmware running (see hw_docs/anchor.md, first boot)?",
                       EXIT_NO_REPLY) from None
    except AnchorProtocolError as exc:
        raise CliError(f"{device}: {exc}", EXIT_NO_REPLY) from None
    except AnchorError as exc:
        raise CliError(f"{device}: {exc}", EXIT_PORT) from None
    finally:
        client.close()


def _echo_json(data) -> None:
    click.echo(json.dumps(data, indent=2, sort_keys=True))


_FLAG_KEYS = {"active", "saved", "unsaved", "rebooting"}
_TEXT_KEYS = {"uid", "fw", "board", "channels", "cmds", "set_fields", "source", "outputs", "modulating"}
_INT_RE = re.compile(r"-?[0-9]+")
_FLOAT_RE = re.compile(r"-?[0-9]+\.[0-9]+")


def typed_fields(fields: dict[str, str]) -> dict:
    """A reply's fields with typed values: flags as booleans, numbers as numbers, the rest as text."""
    out = {}
    for key, text in fields.items():
        if key in _FLAG_KEYS or key.endswith(("_running", "_exact", "_enabled")):
            out[key] = text == "1"
        elif key not in _TEXT_KEYS and _INT_RE.fullmatch(text or ""):
            out[key] = int(text)
        elif key not in _TEXT_KEYS and _FLOAT_RE.fullmatch(text or ""):
            out[key] = float(text)
        else:
            out[key] = text
    return out


def _modulating(text: str | None) -> list[str]:
    return [] if not text or text == "none" else [ch.upper() for ch in text.split(",")]


def _number(text) -> float:
    """A reply field as a number; NaN when the anchor sent something else (device text never raises here)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def _describe_channels(status: dict, want: AnchorSettings | None = None) -> list[str]:
    lines = []
    for ch in CHANNELS:
        n = ch.lower()
        if status.get(f"{n}_running") == "1":
            exact = "exact" if status.get(f"{n}_exact") == "1" else "NOT exact"
            if exact != "exact" and want is not None and ch in want.channels:
                req = stored_f_hz(want.channels[ch].f_hz)
                err = _number(status.get(f"{n}_achieved_hz")) - req
                exact = (f"NOT exact: {req:.3f} Hz requested, off by {err:+.3f} Hz at sysclk "
                         f"{status.get('sysclk_hz')} Hz")
            lines.append(f"  {ch}: {status.get(f'{n}_achieved_hz')} Hz ({exact}), duty "
                         f"{status.get(f'{n}_achieved_duty')}")
        else:
            lines.append(f"  {ch}: off")
    return lines
