"""Command-line commands contributed by the planner."""

commands: list = []
