"""Command-line commands contributed by analysis."""

commands: list = []
