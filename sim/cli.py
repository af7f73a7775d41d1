"""Command-line commands contributed by sim."""

from sim.measure import timings
from sim.render_cli import render

commands = [timings, render]
