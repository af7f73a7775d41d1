"""Command-line commands contributed by sim."""

commands: list = []
