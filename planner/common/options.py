"""Command-line values every package's commands parse the same way."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from planner.common.method import DEFAULT_RATIOS, OBJECTIVES, TRANSITION_MODES

#: The published time ratios as a --ratios default.
DEFAULT_RATIOS_TEXT = ",".join(f"{r:g}" for r in DEFAULT_RATIOS)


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


def transitions_option(func: Callable[..., Any]) -> Callable[..., Any]:
    """Add --transitions measured|none to a command."""
    return click.option(
        "--transitions", type=click.Choice(TRANSITION_MODES), default="measured",
        show_default=True,
        help="measured: plan and time the regrasps between holds; none: the published "
             "planner, a sequence takes the sum of its elements' times (sim still "
             "regrasps when rendering).")(func)


def objective_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """Add --objective utility|recognition and --model FILE to a command."""
    func = click.option(
        "--model", "model_path", metavar="FILE",
        help="Recognition model JSON (analyze recognition-model's recognition_model.json). "
             "Required by --objective recognition; with either objective, plans then show "
             "the predicted recognition and the top two confusions.")(func)
    return click.option(
        "--objective", type=click.Choice(OBJECTIVES), default="utility", show_default=True,
        help="utility: the published objective, the highest summed utility; recognition: "
             "the highest probability the model predicts that the target is chosen "
             "(branch and bound, proven optimal).")(func)


def require_model(objective: str, model_path: str | None) -> None:
    """Refuse --objective recognition without a --model file."""
    if objective == "recognition" and model_path is None:
        raise click.UsageError("--objective recognition needs --model FILE (a recognition "
                               "model, e.g. from `propcomm analyze recognition-model`).")
