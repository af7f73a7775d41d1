"""Measure every motion's and transition's execution time in simulation."""

import click


@click.group()
def timings() -> None:
    """Measure and show the execution times the planner uses."""
