"""``mifly anchor list``, ``info``, ``get``, ``outputs`` and ``reboot``: find anchors, read one, switch or restart it.

None of these writes settings (provisioning is :mod:`mifly.cli.anchor_provision`); ``outputs`` switches the
modulation on or off until the next boot.
"""
from __future__ import annotations

import click

from anchor_fw.client import CHANNELS, AnchorSettings
from anchor_fw.discovery import list_anchors
from mifly.cli.anchor_session import (_Options, _connect, _describe_channels, _echo_json, _json_flag, _modulating,
                                      _number, _reads_port, _reply_timeout, _wait_option, typed_fields)


@click.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.pass_obj
def list_cmd(opts: _Options, as_json):
    """List connected anchors (USB VID/PID match, with serial numbers)."""
    found = list_anchors(vid=opts.vid, pid=opts.pid)
    if as_json:
        _echo_json([a.to_dict() for a in found])
        return
    if not found:
        click.echo(f"no anchors with VID:PID {opts.vid:04x}:{opts.pid:04x}", err=True)
        return
    for a in found:
        click.echo(f"{a.device}\tserial={a.serial_number or '?'}\t{a.description or ''}")


@click.command("info")
@_reads_port("Print JSON {id, status} (typed values).")
def info(opts: _Options, port, as_json):
    """Identify the anchor on PORT and show what it outputs now."""
    with _connect(opts, port) as c:
        ident = c.identify()
        status = c.status()
    if as_json:
        _echo_json({"id": typed_fields(ident), "status": typed_fields(status)})
        return
    click.echo(f"anchor {ident.get('anchor_id')} uid={ident.get('uid')} firmware {ident.get('fw')} "
               f"protocol {ident.get('proto')} on {c.port}")
    click.echo(f"config source {status.get('source')}, outputs {status.get('outputs')}, sysclk "
               f"{status.get('sysclk_hz')} Hz, uptime {_number(status.get('uptime_ms')) / 1000:.1f} s, "
               f"{'saved' if status.get('saved') == '1' else 'NOT saved'}, "
               f"{'active' if status.get('active') == '1' else 'NOT active'}")
    for line in _describe_channels(status):
        click.echo(line)


def _settings_text(s: AnchorSettings) -> list[str]:
    lines = [f"anchor_id {s.anchor_id}", f"sysclk_hz {'auto' if s.sysclk_hz == 0 else s.sysclk_hz}"]
    for ch in CHANNELS:
        c = s.channels[ch]
        lines.append(f"{ch}: {c.f_hz:g} Hz, duty {c.duty:g}, {'enabled' if c.enabled else 'disabled'}")
    return lines


@click.command("get")
@_reads_port("Print JSON.")
def get(opts: _Options, port, as_json):
    """Show the anchor's settings (and whether they are active and saved)."""
    with _connect(opts, port) as c:
        fields = c.get()
    s = AnchorSettings.from_fields(fields)
    if as_json:
        from anchor_fw.settings_yaml import settings_to_data
        _echo_json({"settings": settings_to_data(s), "active": fields.get("active") == "1",
                    "saved": fields.get("saved") == "1"})
        return
    for line in _settings_text(s):
        click.echo(line)
    click.echo(f"{'active' if fields.get('active') == '1' else 'NOT active'}, "
               f"{'saved' if fields.get('saved') == '1' else 'NOT saved'}")


@click.command("outputs")
@click.argument("port")
@click.argument("state", type=click.Choice(["on", "off"]))
@_reply_timeout
@_json_flag
@click.pass_obj
def outputs(opts: _Options, port, state, as_json):
    """Switch the modulation outputs on or off now (not saved; at boot they follow the saved configuration)."""
    with _connect(opts, port) as c:
        reply = c.enable_outputs() if state == "on" else c.disable_outputs()
    if as_json:
        _echo_json({"port": c.port, "outputs": reply.get("outputs"), "modulating": _modulating(reply.get("modulating"))})
        return
    click.echo(f"outputs {reply.get('outputs')}, modulating {reply.get('modulating')}")


@click.command("reboot")
@click.argument("port")
@_wait_option(10.0, "Seconds to wait for the anchor to come back.", "--reconnect-timeout")
@_reply_timeout
@_json_flag
@click.pass_obj
def reboot(opts: _Options, port, wait_s, as_json):
    """Reboot the anchor and wait until it answers again."""
    with _connect(opts, port) as c:
        ident = c.reboot(wait=True, reconnect_timeout_s=wait_s)
        status = c.status()
    if as_json:
        _echo_json({"port": c.port, "id": typed_fields(ident), "source": status.get("source"),
                    "outputs": status.get("outputs")})
        return
    click.echo(f"anchor {ident.get('anchor_id')} back, config source {status.get('source')}, outputs "
               f"{status.get('outputs')}")
