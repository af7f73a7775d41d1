"""The comma-separated number options every command parses, and their errors."""

from __future__ import annotations

import click
import pytest
from click.testing import CliRunner

from planner.common.cli import main
from planner.common.options import number_list


def test_numbers_are_parsed_in_order_and_blanks_skipped() -> None:
    assert number_list(" 1, 1.5 ,,2 ", "--ratios") == [1.0, 1.5, 2.0]
    assert number_list("1,4", "--repetitions", int) == [1, 4]
    assert number_list(None, "--ratios") == []


@pytest.mark.parametrize(("text", "kind", "noun"), [("1,x", float, "numbers"),
                                                     ("1,2.5", int, "integers")])
def test_a_bad_item_names_the_option_and_the_text(text: str, kind: type, noun: str) -> None:
    with pytest.raises(click.BadParameter) as caught:
        number_list(text, "--opt", kind)
    assert caught.value.param_hint == "--opt"
    assert f"{text!r} is not a comma-separated list of {noun}" in caught.value.format_message()


def test_a_required_list_refuses_nothing() -> None:
    with pytest.raises(click.BadParameter, match="give at least one ratio"):
        number_list(" , ", "--ratios", required=True, what="ratio")


@pytest.mark.parametrize("argv", [
    ["plan", "--all", "--ratios", "1,two"],
    ["study", "design", "--kind", "rating", "--from-catalogue", "--participants", "4",
     "--ratios", "1,two"],
    ["render", "recognition-set", "--out", "unused", "--ratios", "1,two"],
    ["report", "--responses", "none.csv", "--ratios", "1,two"],
])
def test_every_command_words_the_error_the_same(argv: list[str]) -> None:
    result = CliRunner().invoke(main, argv)
    assert result.exit_code == 2, result.output
    assert "'1,two' is not a comma-separated list of numbers" in result.output
    assert "--ratios" in result.output
