"""``mifly anchor``: find, read, provision and verify MiFly anchors, and serve the firmware emulator.

PORT is a device path or pyserial URL, ``auto`` (the single anchor found by USB VID/PID; refuses to guess between
several) or ``sn:SERIAL`` (the anchor with that USB serial number). Exit codes (hw_docs/cli.md): 0 done, 2 bad
input, 3 no or ambiguous port / port unusable, 4 the anchor refused (ERR), 5 no or malformed reply, 6 the frequency
planner rejects the frequencies (``--force`` overrides) or finds no plan, 40 the anchor did not confirm in time.
Durations: ``--timeout-s`` is the deadline of each reply, ``--wait-s`` how long a command keeps trying for its
outcome (confirmation, reconnection). Every command that reports takes ``--json``.

This module is the group and its registration; the commands live in ``anchor_device`` (list, info, get, outputs,
reboot), ``anchor_provision`` (set, apply, verify, dump), ``anchor_emulate`` (emulate) and ``anchor_plan`` (plan),
and ``anchor_session`` holds what they share (exit codes, options, the connection to PORT).
"""
from __future__ import annotations

import click

from anchor_fw.discovery import ANCHOR_PID, ANCHOR_VID
from mifly.cli.anchor_device import get, info, list_cmd, outputs, reboot
from mifly.cli.anchor_emulate import emulate
from mifly.cli.anchor_plan import plan
from mifly.cli.anchor_provision import apply_cmd, dump, set_cmd, verify
from mifly.cli.anchor_session import DEFAULT_TIMEOUT_S, SECONDS, _Options
from mifly.cli.errors import CliError
from mifly.cli.params import BoundedInt


def _usb_id(text: str) -> int:
    try:
        value = int(text, 16)
    except ValueError:
        raise click.BadParameter(f"not a hexadecimal USB id: {text!r}") from None
    if not 0 <= value <= 0xFFFF:
        raise click.BadParameter(f"USB id out of range: {text!r}")
    return value


class _OneLineErrors(click.Group):
    """A subcommand's usage errors reach ``mifly.cli.main`` as they are (one ``mifly: usage error: …`` line, exit 2,
    the same words as every other group's); other click errors become one-line CliErrors."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.UsageError:
            raise
        except click.ClickException as exc:
            raise CliError(exc.format_message(), exc.exit_code) from None


@click.group("anchor", cls=_OneLineErrors)
@click.option("--timeout-s", "timeout_s", type=SECONDS, default=None,
              help=f"Seconds to wait for each reply [{DEFAULT_TIMEOUT_S:g}] (also accepted after the command).")
@click.option("--timeout", "old_timeout_s", type=SECONDS, default=None, hidden=True)
@click.option("--retries", type=BoundedInt(0, 100), default=2, show_default=True, help="Resends after a timeout.")
@click.option("--vid", default=f"{ANCHOR_VID:04x}", show_default=True, help="USB vendor id of anchors (hex).")
@click.option("--pid", default=f"{ANCHOR_PID:04x}", show_default=True, help="USB product id of anchors (hex).")
@click.pass_context
def anchor(ctx, timeout_s, old_timeout_s, retries, vid, pid):
    """Provision MiFly anchors (H/V modulation frequency, duty, enable) over USB serial.

    PORT is a device path or pyserial URL, `auto` (the only anchor plugged in) or `sn:SERIAL`.
    """
    timeout_s = timeout_s or old_timeout_s or DEFAULT_TIMEOUT_S
    ctx.obj = _Options(timeout_s, retries, _usb_id(vid), _usb_id(pid))


for _command in (list_cmd, info, get, set_cmd, apply_cmd, dump, verify, outputs, reboot, emulate, plan):
    anchor.add_command(_command)
