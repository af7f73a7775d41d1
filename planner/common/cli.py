"""Root of the `propcomm` command line; each package plugs in its own commands."""

from __future__ import annotations

from importlib.metadata import entry_points

import click


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="propcomm")
def main() -> None:
    """Plan, render, run and analyse property-communicating robot demonstrations."""


def _install_commands() -> None:
    """Add every command group registered under the `propcomm.commands` entry point."""
    for ep in sorted(entry_points(group="propcomm.commands"), key=lambda e: e.name):
        contributed = ep.load()
        # An entry point names a list of click commands, so a package can add several.
        for command in contributed:
            main.add_command(command)


_install_commands()
