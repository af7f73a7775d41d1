"""The command line starts light: listing or running a command imports only what it needs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from importlib.metadata import entry_points
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from planner.common.cli import SUMMARIES, main

#: Libraries that take seconds to import, or print on import (PyBullet's build time).
HEAVY = ("pybullet", "pandas", "sqlalchemy", "flask", "matplotlib", "statsmodels", "scipy")
#: Runs propcomm in a fresh interpreter and prints which heavy libraries it imported.
WRAPPER = """
import json, sys
from planner.common.cli import main
for argv in json.loads(sys.argv[1]):
    main(argv, standalone_mode=False)
heavy = json.loads(sys.argv[2])
print(json.dumps(sorted(m for m in heavy if m in sys.modules)), file=sys.stderr)
"""


def run_fresh(tmp_path: Path, *argvs: list[str]) -> tuple[list[str], str]:
    """Run the command lines in one new process; return the heavy libraries loaded and stdout."""
    env = {**os.environ, "PROPCOMM_INSTANCE": str(tmp_path / "instance")}
    env.pop("DATABASE_URL", None)
    done = subprocess.run([sys.executable, "-c", WRAPPER, json.dumps(argvs), json.dumps(HEAVY)],
                          env=env, capture_output=True, text=True, check=True)
    assert "pybullet build time" not in done.stdout + done.stderr
    return json.loads(done.stderr.strip().splitlines()[-1]), done.stdout


def plugged() -> dict[str, click.Command]:
    """Load every command the `propcomm.commands` entry points name."""
    return {ep.name: ep.load() for ep in entry_points(group="propcomm.commands")}


def test_help_lists_every_command_without_importing_any(tmp_path: Path) -> None:
    loaded, out = run_fresh(tmp_path, ["--help"])
    assert loaded == []
    listed = [line.split()[0] for line in out.split("Commands:")[1].splitlines() if line.strip()]
    names = sorted(ep.name for ep in entry_points(group="propcomm.commands"))
    assert listed == names
    assert "Plan the best key-element sequence" in out


def test_study_list_imports_no_rendering_or_analysis(tmp_path: Path) -> None:
    loaded, out = run_fresh(tmp_path, ["db", "upgrade"], ["study", "list"])
    assert "database at revision head" in out
    assert "sqlalchemy" in loaded  # it did read the database
    assert not {"pybullet", "pandas", "matplotlib", "statsmodels"} & set(loaded)


def test_every_summary_is_the_command_s_own_help() -> None:
    commands = plugged()
    assert set(SUMMARIES) == set(commands)
    for name, command in commands.items():
        assert command.name == name
        for limit in (45, 200):
            stand_in = click.Command(name, help=SUMMARIES[name])
            assert stand_in.get_short_help_str(limit) == command.get_short_help_str(limit), name


@pytest.mark.parametrize("argv", [[name, "--help"] for name in sorted(SUMMARIES)]
                         + [["study", "design", "--help"]])
def test_each_command_s_help_still_works(argv: list[str]) -> None:
    result = CliRunner().invoke(main, argv)
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"Usage: main {' '.join(argv[:-1])} [OPTIONS]")


def test_study_help_lists_design() -> None:
    result = CliRunner().invoke(main, ["study", "--help"])
    assert result.exit_code == 0, result.output
    assert "design" in result.output.split("Commands:")[1]


def test_an_unknown_command_is_named() -> None:
    result = CliRunner().invoke(main, ["plna"])
    assert result.exit_code == 2
    assert "No such command 'plna'" in result.output
