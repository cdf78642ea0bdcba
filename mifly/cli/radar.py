"""``mifly radar``: find, inspect, record, emulate and replay Position2Go radars.

Exit codes: 0 ok · 2 bad arguments · 3 no such port / no board · 4 port busy or no permission · 5 not a Position2Go
(no or odd reply) · 6 unexpected firmware answer · 7 board lost during the run · 8 USB reset impossible ·
9 unreadable recording.

This module is the group and its registration; the commands live in ``radar_device`` (list, info, configure,
usb-reset), ``radar_capture`` (capture, replay) and ``radar_emulate`` (emulate), and ``radar_session`` holds what
they share (exit codes, opening a board, its configuration as JSON, notices and logging).
"""
from __future__ import annotations

import click

from mifly.cli.radar_capture import capture_cmd, replay_cmd
from mifly.cli.radar_device import configure_cmd, info_cmd, list_cmd, usb_reset_cmd
from mifly.cli.radar_emulate import emulate_cmd
from mifly.cli.radar_session import configure_logging


@click.group()
@click.option("-v", "--verbose", count=True, help="Log driver events (resyncs, reconnects) on stderr; -vv: debug.")
def radar(verbose):
    """Position2Go radars: list, info, capture, emulate, replay, usb-reset.

    Exit codes: 3 no such port/board, 4 busy or no permission, 5 not a Position2Go, 6 unexpected firmware answer,
    7 board lost, 8 USB reset impossible, 9 unreadable recording.
    """
    configure_logging(verbose)


for _command in (list_cmd, info_cmd, capture_cmd, configure_cmd, replay_cmd, usb_reset_cmd, emulate_cmd):
    radar.add_command(_command)
