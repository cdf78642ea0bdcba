"""``mifly mavlink``: MAVLink 2 signing keys; and the link-security options shared by every command that talks to a
flight controller (``run``, ``calibrate guide``, ``rehearse``, ``fc emulate``).

* ``mifly mavlink keygen -o FILE [--overwrite]`` writes a new random 32-byte signing key (mode 0600 from its
  creation; the key itself is never printed).
* :func:`link_security_options` adds ``--mavlink-key FILE`` and ``--target-system N`` / ``--target-component N``;
  :func:`link_security` turns them into ``(key bytes | None, target | None)``, refusing a key file that others may
  read, or a malformed one, with exit 2 (the error names the file, never the key).

* ``mifly mavlink install-key --mavlink URL --mavlink-key FILE`` sends the key to the autopilot (SETUP_SIGNING), then
  reconnects signed and waits for a heartbeat signed with it: exit 0 only once the autopilot signs with the key.

Exit codes: 0 done · 2 bad input (an unusable key file, an existing output without ``--overwrite``) · 10 the MAVLink
connection cannot be opened · 14 ``install-key``: no autopilot heard, or it did not sign with the key afterwards.
"""
from __future__ import annotations

import click

from mifly.cli.errors import CliError

EXIT_BAD_KEY = 2
EXIT_NOT_INSTALLED = 14


def load_signing_key(path: str | None) -> bytes | None:
    """The key of ``--mavlink-key FILE`` (None without one); a file that is unusable → exit 2."""
    if path is None:
        return None
    from mifly.field.mavlink.signing import KeyFileError, load_key

    try:
        return load_key(path)
    except KeyFileError as exc:
        raise CliError(f"--mavlink-key: {exc}", EXIT_BAD_KEY) from None


def link_security_options(command=None, *, target: bool = True):
    """Decorator: ``--mavlink-key FILE`` (parameter ``mavlink_key``) and, with ``target``, ``--target-system`` /
    ``--target-component`` (``target_system``, ``target_component``)."""
    def decorate(cmd):
        options = [click.option("--mavlink-key", "mavlink_key", type=click.Path(dir_okay=False), default=None,
                                metavar="FILE",
                                help="MAVLink 2 signing key (`mifly mavlink keygen`; the same key installed on the "
                                     "autopilot): sign every message, accept only signed ones.")]
        if target:
            options += [
                click.option("--target-system", type=click.IntRange(1, 255), default=None, metavar="N",
                             help="The autopilot's MAVLink system id (default: the first autopilot heard)."),
                click.option("--target-component", type=click.IntRange(1, 255), default=None, metavar="N",
                             help="The autopilot's component id (default 1 with --target-system)."),
            ]
        for option in reversed(options):
            cmd = option(cmd)
        return cmd
    return decorate if command is None else decorate(command)


def link_security(mavlink_key: str | None, target_system: int | None = None,
                  target_component: int | None = None) -> tuple[bytes | None, tuple | None]:
    """``(signing key or None, (system, component) or None)`` from the options."""
    if target_component is not None and target_system is None:
        raise click.UsageError("--target-component needs --target-system")
    key = load_signing_key(mavlink_key)
    target = None if target_system is None else (int(target_system), int(target_component or 1))
    return key, target


def trust_lines(trust: dict) -> list[str]:
    """The link's trust (``FlightControllerLink.trust_status()``) as status lines (never the key)."""
    if not trust:
        return []
    fc = trust.get("fc")
    who = "no autopilot yet" if fc is None else (
        f"autopilot {fc[0]}/{fc[1]}" + (f" at {trust['fc_address']}" if trust.get("fc_address") else "")
        + (" (first autopilot heartbeat)" if trust.get("fc_chosen_by") == "first autopilot heartbeat" else
           " (as given)"))
    sign = (f"signed, link id {trust['link_id']}" + (f", autopilot link id {trust['fc_link_id']}"
                                                     if trust.get("fc_link_id") is not None else "")
            if trust.get("signing") else "unsigned")
    refused = trust.get("refused_text") or "none"
    return [f"MAVLink trust: {who}; {sign}; refused: {refused}"]


@click.group("mavlink")
def mavlink():
    """MAVLink 2 signing keys (hw_docs/flight-controller.md §8)."""


@mavlink.command("keygen")
@click.option("-o", "--output", "output", type=click.Path(dir_okay=False), required=True, metavar="FILE",
              help="The key file to write (mode 0600). Never '-': a key is not printed.")
@click.option("--overwrite", is_flag=True, help="Replace FILE if it exists (a regular file only).")
def keygen(output, overwrite):
    """Write a new random MAVLink 2 signing key (32 bytes from the operating system's generator) to FILE.

    Install the same key on the autopilot (hw_docs/flight-controller.md §8), then give it to `mifly run`,
    `mifly calibrate guide`, `mifly rehearse` or `mifly fc emulate` with --mavlink-key FILE.
    """
    from mifly.field.mavlink.signing import KeyFileError, new_key, write_key_file

    if output == "-":
        raise CliError("-o -: a signing key is never printed; give a file", EXIT_BAD_KEY)
    try:
        write_key_file(output, new_key(), overwrite=overwrite)
    except KeyFileError as exc:
        raise CliError(f"-o {exc}" if str(exc).startswith(output) else str(exc), EXIT_BAD_KEY) from None
    click.echo(f"signing key written to {output} (mode 0600)", err=True)


@mavlink.command("install-key")
@click.option("--mavlink", "mavlink_url", required=True, metavar="URL",
              help="The autopilot's connection (as `mifly run`; USB is the secure link the MAVLink specification asks "
                   "for).")
@click.option("--mavlink-key", "mavlink_key", required=True, type=click.Path(dir_okay=False), metavar="FILE",
              help="The key file to install (`mifly mavlink keygen`).")
@click.option("--target-system", type=click.IntRange(1, 255), default=None, metavar="N",
              help="The autopilot's system id (default: the first autopilot heard).")
@click.option("--target-component", type=click.IntRange(1, 255), default=None, metavar="N",
              help="The autopilot's component id (default 1 with --target-system).")
@click.option("--wait-s", type=click.FloatRange(0, 120, min_open=True), default=10.0, show_default=True,
              help="How long to wait for the autopilot, before and after.")
def install_key(mavlink_url, mavlink_key, target_system, target_component, wait_s):
    """Install a signing key on the autopilot (SETUP_SIGNING) and confirm that it then signs with it.

    An autopilot without a key accepts the key unsigned; one that has a key accepts a new one only signed with the
    old (PX4), so run this once per autopilot, over USB. The key is never printed.
    """
    from mifly.field.mavlink.link import FlightControllerLink, LinkError

    from mifly.cli.radar_session import configure_logging

    key, target = link_security(mavlink_key, target_system, target_component)
    configure_logging(0, "mifly")  # link events stay off the console: the result is the one line below

    def open_link(signing_key):
        try:
            return FlightControllerLink(mavlink_url, heading_deg=0.0, target=target, signing_key=signing_key).start()
        except LinkError as exc:
            raise CliError(str(exc), 10) from None

    link = open_link(key)  # already signing with this key? then there is nothing to install
    try:
        already = link.wait_heartbeat(min(wait_s, 3.0))
        trust = link.trust_status()
    finally:
        link.stop()
    if already:
        click.echo(f"autopilot {trust['fc'][0]}/{trust['fc'][1]} already signs with this key (its link id "
                   f"{trust.get('fc_link_id')}): nothing to install", err=True)
        return
    link = open_link(None)
    try:
        if not link.wait_heartbeat(wait_s):
            raise CliError(f"no autopilot heard on {mavlink_url} within {wait_s:g} s: nothing was installed (an "
                           "autopilot that already has a key ignores unsigned messages)", EXIT_NOT_INSTALLED)
        fc = link.state.fc
        for _ in range(3):  # SETUP_SIGNING has no acknowledgement: sent three times, then checked below
            link.send_setup_signing(key)
    finally:
        link.stop()
    link = open_link(key)
    try:
        ok = link.wait_heartbeat(wait_s)
        trust = link.trust_status()
    finally:
        link.stop()
    if not ok:
        refused = trust.get("refused_text") or "nothing heard"
        raise CliError(f"the autopilot {fc[0]}/{fc[1]} did not sign with the key within {wait_s:g} s (refused: "
                       f"{refused}); an autopilot that already has a key takes a new one only signed with the old",
                       EXIT_NOT_INSTALLED)
    click.echo(f"signing key installed on autopilot {fc[0]}/{fc[1]}: it signs with it (its link id "
               f"{trust.get('fc_link_id')}); give --mavlink-key {mavlink_key} to mifly run", err=True)
