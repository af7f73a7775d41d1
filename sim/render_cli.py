"""Render demonstration clips and clip sets."""

import click


@click.group()
def render() -> None:
    """Render demonstration clips, clip sets and contact sheets."""
