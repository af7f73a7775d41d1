"""Root of the `propcomm` command line; each package plugs in its own commands."""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points

import click

#: The one-line help `propcomm --help` lists, so that listing the commands imports none of
#: their modules (pandas, PyBullet, SQLAlchemy, Flask...); tests/ops/test_cli_startup.py
#: checks every line against the command's own help. A plugged-in command missing here
#: is imported to list its help.
SUMMARIES: dict[str, str] = {
    "analyze": "Analyse rating or recognition answers.",
    "bots": "Run simulated participants over the study's HTTP API.",
    "catalog": "Show every property's key elements with utilities, durations and hold states.",
    "clips": "Bring a lab's own filmed clips into a clip set a study runs on.",
    "db": "Manage the study database schema.",
    "demo": "Build a small clip set, create demo studies and an account, and serve them.",
    "design": "Plan a study before running it.",
    "export": "Export simulated motions for a real robot.",
    "loop": "Run the research loop: rate, estimate, update the planner, replan, recognise, "
            "report.",
    "plan": "Plan the best key-element sequence for a property (or a group) and time ratio.",
    "render": "Render demonstration clips, clip sets and contact sheets.",
    "report": "Write one self-contained HTML report with figures and tables.",
    "serve": "Run the study platform under gunicorn or granian (apply `propcomm db upgrade` "
             "first).",
    "study": "Create, list, open, close and export studies.",
    "timings": "Measure and show the execution times the planner uses.",
    "user": "Manage experimenter accounts.",
    "utilities": "List, show, install and compare utility tables.",
}


class PluginGroup(click.Group):
    """A group of the commands named by `propcomm.commands` entry points, each imported on use."""

    _plugged: dict[str, EntryPoint] | None = None

    def plugged(self) -> dict[str, EntryPoint]:
        """Return the entry point of every plugged-in command, by command name."""
        if self._plugged is None:
            found = sorted(entry_points(group="propcomm.commands"), key=lambda e: e.name)
            self._plugged = {ep.name: ep for ep in found}
        return self._plugged

    def list_commands(self, ctx: click.Context) -> list[str]:
        """Return every command's name, plugged in or added directly."""
        return sorted(set(self.commands) | set(self.plugged()))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        """Return the named command, importing its module the first time it is asked for."""
        if cmd_name not in self.commands and cmd_name in self.plugged():
            self.add_command(self.plugged()[cmd_name].load(), cmd_name)
        return self.commands.get(cmd_name)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        """List every command with its one-line help, importing only those not in SUMMARIES."""
        names = self.list_commands(ctx)
        if not names:
            return
        limit = formatter.width - 6 - max(len(name) for name in names)
        rows = []
        for name in names:
            command = self.commands.get(name)
            if command is None and name in SUMMARIES:
                # A stand-in only shortens the line as click shortens a command's own help.
                command = click.Command(name, help=SUMMARIES[name])
            command = command or self.get_command(ctx, name)
            if command is not None and not command.hidden:
                rows.append((name, command.get_short_help_str(limit)))
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=PluginGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="propcomm")
def main() -> None:
    """Plan, render, run and analyse property-communicating robot demonstrations."""
