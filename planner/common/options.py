"""Command-line values every package's commands parse the same way."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click


def number_list(text: str | None, option: str, kind: Callable[[str], Any] = float,
                *, required: bool = False, what: str = "number") -> list[Any]:
    """Parse a comma-separated option into numbers, naming the option and the bad text."""
    items = [t.strip() for t in (text or "").split(",") if t.strip()]
    try:
        values = [kind(t) for t in items]
    except ValueError:
        noun = "integers" if kind is int else "numbers"
        raise click.BadParameter(f"{text!r} is not a comma-separated list of {noun}",
                                 param_hint=option) from None
    if required and not values:
        raise click.BadParameter(f"give at least one {what}", param_hint=option)
    return values
