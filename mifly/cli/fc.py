"""``mifly fc emulate``: the emulated flight controller of ``mifly rehearse`` on its own, to try ``mifly run`` and
``mifly calibrate guide`` without hardware (with ``mifly radar emulate --count 2`` boards).

It listens on UDP (default ``127.0.0.1:14580``, where PX4's onboard link listens), prints the connection string a
companion uses (``udpout:HOST:PORT``) on stdout once ready, and plays a PX4-like autopilot (system 1, component 1):
heartbeat, TIMESYNC both ways, ATTITUDE_QUATERNION at the rate asked for (body rates included), COMMAND_ACK. Its
attitude is that of the flight ``mifly radar emulate --seed N`` flies (the first demo flight of seed N), from the
moment it starts or from ``--flight-t0-s`` (give both emulators the same monotonic time to fly one flight: the poses
it receives are then scored against the radars' own truth). With ``--mavlink-key`` it signs everything and ignores whatever is not correctly signed. Ends at
SIGINT/SIGTERM (or after ``--seconds``) and reports on stderr what it received.

Exit codes: 0 done · 2 bad input (an unusable key file) · 10 the UDP address cannot be bound (in use, not local).
"""
from __future__ import annotations

import json
import math
import signal
import sys
import threading

import click

from mifly.cli.errors import CliError
from mifly.cli.mavlink import link_security, link_security_options
from mifly.cli.params import FiniteFloat

EXIT_BIND = 10


@click.group("fc")
def fc():
    """Flight controllers: an emulated one, to try `mifly run` and `calibrate guide` without hardware."""


@fc.command("emulate")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on (0.0.0.0: every interface).")
@click.option("--port", type=click.IntRange(0, 65535), default=14580, show_default=True,
              help="UDP port to listen on (0: any free port; the printed URL names it).")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True,
              help="The flight: the one `mifly radar emulate --seed N` flies.")
@click.option("--heading-deg", type=FiniteFloat(-360, 360), default=35.0, show_default=True,
              help="Compass heading of the anchor frame's +y axis (give `mifly run` the same --anchor-heading-deg).")
@click.option("--max-attitude-hz", type=FiniteFloat(0, 1000, lo_open=True), default=None,
              help="The most ATTITUDE_QUATERNION it grants whatever is asked (default: as asked).")
@click.option("--attitude-noise-rad", type=FiniteFloat(0, 0.5), default=0.002, show_default=True,
              help="White noise on each attitude sample, rad per axis.")
@click.option("--flight-t0-s", type=FiniteFloat(0), default=None,
              help="The monotonic clock time (CLOCK_MONOTONIC, s) of the flight's t = 0; give `mifly radar emulate` "
                   "the same to fly one flight (default: when this starts).")
@click.option("--seconds", type=FiniteFloat(0, lo_open=True), default=None, help="Stop after N s (default: a signal).")
@click.option("--json", "as_json", is_flag=True,
              help='At the end print {"url", "received", "errors_3d_m": {"p50", "p90"}, "stats"} on stdout.')
@click.option("--autopilot", type=click.Choice(["px4", "ardupilot"]), default="px4", show_default=True,
              help="What its heartbeat says it is (a companion's `mifly run --message auto` follows it).")
@link_security_options(target=False)
def emulate(host, port, seed, heading_deg, max_attitude_hz, attitude_noise_rad, flight_t0_s, seconds, as_json,
            autopilot, mavlink_key):
    """An emulated flight controller on UDP (a PX4 by its heartbeat, or an ArduPilot); prints the companion's
    connection string when ready."""
    import numpy as np

    import mifly.sim as sim
    from mifly.field.mavlink.emulated_fc import EmulatedFlightController

    key, _ = link_security(mavlink_key)
    _name, _scenario, trajectory = sim.demo_scenarios(seed)[0]
    try:
        fc_emu = EmulatedFlightController(trajectory, heading_deg=heading_deg, seed=seed, signing_key=key,
                                          bind_host=host, bind_port=port, max_attitude_rate_hz=max_attitude_hz,
                                          attitude_noise_rad=attitude_noise_rad, flight_t0_host_s=flight_t0_s,
                                          autopilot=autopilot)
    except OSError as exc:
        raise CliError(f"cannot listen on udp {host}:{port}: {exc.strerror or exc}", EXIT_BIND) from None
    except ValueError as exc:
        raise CliError(f"fc emulate: {exc}", 2) from None
    done = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *a: done.set())
    try:
        fc_emu.start()
        url = fc_emu.url_for_companion
        click.echo(url)
        sys.stdout.flush()
        click.echo(f"mifly: emulated flight controller (PX4, system 1 component 1) on udp {fc_emu.host}:{fc_emu.port}"
                   f", {'signed (link id %d)' % fc_emu.link_id if key is not None else 'unsigned'}; connect with "
                   f"--mavlink {url} --anchor-heading-deg {heading_deg:g}", err=True)
        done.wait(seconds)
    finally:
        fc_emu.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    received = fc_emu.received()
    err = np.array([r.position_error_m for r in received])
    stats = fc_emu.stats()
    pct = {k: (round(float(np.percentile(err, q)), 4) if err.size else None) for k, q in (("p50", 50), ("p90", 90))}
    refused = stats.get("rx_refused_signature", 0)
    click.echo(f"mifly: emulated flight controller: {len(received)} poses received"
               + (f", 3D error against the flight p50 {pct['p50'] * 100:.1f} cm / p90 {pct['p90'] * 100:.1f} cm"
                  if err.size else "")
               + (f"; {refused} messages refused for a missing or bad signature" if refused else ""), err=True)
    if as_json:
        click.echo(json.dumps({"url": url, "received": len(received), "errors_3d_m": pct,
                               "stats": {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                         for k, v in stats.items() if isinstance(v, (int, float, type(None)))}}))
