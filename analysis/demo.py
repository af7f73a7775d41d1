"""First-run demo: build a small clip set, create demo studies and serve them."""

commands: list = []
