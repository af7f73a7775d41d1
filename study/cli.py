"""Command-line commands contributed by study."""

commands: list = []
