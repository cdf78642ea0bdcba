"""Entry point of the ``mifly`` command: lazily loaded subcommand groups and uniform error reporting.

Every subcommand raises :class:`mifly.cli.errors.CliError` (or ValueError / OSError / a device error) for a
user-facing failure; :func:`main` turns it into one line on stderr and a nonzero exit code, never a traceback.
"""
from __future__ import annotations

import importlib
import sys

import click

from mifly.cli.errors import CliError, exit_code_for, shorten

#: subcommand name → "module:attribute" of a click command or group.
SUBCOMMANDS = {
    "demo": "mifly.cli.demo:demo",
    "radar": "mifly.cli.radar:radar",
    "anchor": "mifly.cli.anchor:anchor",
    "run": "mifly.cli.run:run",
    "localize": "mifly.cli.localize:localize",
    "rehearse": "mifly.cli.rehearse:rehearse",
    "eval": "mifly.cli.eval:eval_cmd",
    "calibrate": "mifly.cli.calibrate:calibrate",
    "mavlink": "mifly.cli.mavlink:mavlink",
    "fc": "mifly.cli.fc:fc",
    "site": "mifly.cli.site:site",
    "sitl": "mifly.cli.sitl:sitl",
    "recording": "mifly.cli.recording:recording",
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported only when used (keeps ``mifly --help`` fast)."""

    def list_commands(self, ctx):
        return sorted(SUBCOMMANDS)

    def get_command(self, ctx, name):
        target = SUBCOMMANDS.get(name)
        if target is None:
            return None
        module, attr = target.split(":")
        return getattr(importlib.import_module(module), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"],
                                              "auto_envvar_prefix": "MIFLY"})
@click.version_option(package_name="mifly")
def cli():
    """MiFly: 6DoF drone localization from one mmWave backscatter anchor."""


def main(argv=None) -> int:
    """Run the CLI; returns (and exits with) the process exit code."""
    try:
        rv = cli.main(args=argv, prog_name="mifly", standalone_mode=False)
        code = rv if isinstance(rv, int) else 0
    except click.exceptions.Exit as exc:
        code = exc.exit_code
    except click.UsageError as exc:  # one line, not click's three-line Usage/Try/Error block
        where = exc.ctx.command_path if exc.ctx is not None else "mifly"
        click.echo(f"mifly: usage error: {shorten(exc.format_message())} (see '{where} --help')", err=True)
        code = exc.exit_code
    except click.ClickException as exc:
        click.echo(f"mifly: error: {shorten(exc.format_message())}", err=True)
        code = exc.exit_code
    except click.exceptions.Abort:
        click.echo("mifly: aborted", err=True)
        code = 130
    except KeyboardInterrupt:
        click.echo("mifly: interrupted", err=True)
        code = 130
    except BrokenPipeError:
        code = 0
    except Exception as exc:  # every other failure: one clear line, no traceback
        click.echo(f"mifly: error: {CliError.describe(exc)}", err=True)
        code = exit_code_for(exc)
    sys.exit(code)


if __name__ == "__main__":
    main()
