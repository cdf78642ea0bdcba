"""``mifly radar list``, ``info``, ``configure`` and ``usb-reset``: find boards, show and set what a board runs.

``info`` and ``configure`` open the board on PORT (a device path, ``auto`` or ``sn:SERIAL``) through
:mod:`mifly.cli.radar_session`, which also gives their exit codes; ``list`` and ``usb-reset`` work from USB.
"""
from __future__ import annotations

import click

from mifly.cli.errors import CliError
from mifly.cli.outputs import check_output, write_output
from mifly.cli.params import BoundedInt, FiniteFloat
from mifly.cli.radar_session import (EXIT_USB, _emit_json, _err, _first_line, _notices, _open_radar,
                                     _validate_port, device_errors, jsonable, read_device_config)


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


def _format_value(v) -> str:
    if isinstance(v, dict):
        return ", ".join(f"{k}={_format_value(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "[" + ", ".join(_format_value(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


@click.command("list")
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


@click.command("info")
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


@click.command("configure")
@click.argument("port", callback=lambda c, p, v: _validate_port(v))
@click.option("--samples", "samples_per_chirp", type=click.Choice(["32", "64", "128", "256"]), default=None,
              help="Samples per chirp and RX.")
@click.option("--chirps", "chirps_per_frame", type=BoundedInt(1, 64), default=None, help="Chirps per frame.")
@click.option("--f-lower-hz", type=FiniteFloat(24.0e9, 24.25e9, unit="Hz"), default=None, help="Chirp start.")
@click.option("--f-upper-hz", type=FiniteFloat(24.0e9, 24.25e9, unit="Hz"), default=None, help="Chirp stop.")
@click.option("--num-rx", type=BoundedInt(1, 2), default=None, help="Receive antennas in each frame.")
@click.option("--rx-spacing-mm", type=FiniteFloat(0.1, 100, unit="mm"), default=None,
              help="RX1–RX2 spacing of this hardware revision (6.22 mm on HW 1.2; the board cannot report it).")
@click.option("--pga-level", type=BoundedInt(0, 7), default=None, help="IF gain (PGA112 level).")
@click.option("--tx-power", type=BoundedInt(0, 7), default=None, help="TX power setting.")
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

    target = check_output(save, "--save", overwrite=overwrite) if save else None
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
        write_output(target, yaml.safe_dump({"chirp_config": keep, "pga_level": doc["pga_level"],
                                             "tx_power": doc["tx_power"]}, sort_keys=False))
    if as_json:
        _emit_json(doc)
        return
    c = cfg["chirp_config"]
    click.echo(f"{port}: {c['samples_per_chirp']} samples × {c['chirps_per_frame']} chirps, "
               f"{c['f_lower_hz'] / 1e9:.4f}–{c['f_upper_hz'] / 1e9:.4f} GHz, {c['num_rx']} RX "
               f"({c['rx_spacing_m'] * 1000:g} mm apart), PGA {doc['pga_level']}, TX power {doc['tx_power']}, "
               f"min frame interval {doc['min_frame_interval_s'] * 1000:g} ms (verified)"
               + (f"; saved to {save}" if save else ""))


@click.command("usb-reset")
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
