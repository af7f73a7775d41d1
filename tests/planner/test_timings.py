"""Timings load, save, cover the catalogue and reject malformed files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from planner.catalogue import load_catalogue
from planner.timings import TIMINGS_PATH, Timings, TimingsError, load_timings, save_timings

from .helpers import edited


def test_packaged_timings_cover_the_catalogue() -> None:
    timings = load_timings()
    timings.check(load_catalogue())
    assert timings.status in ("provisional", "measured")
    assert timings.default_duration() == pytest.approx(
        timings.duration("grasp from middle") + timings.duration("move"))


def test_repeatable_elements_take_longer_with_more_repetitions() -> None:
    timings, cat = load_timings(), load_catalogue()
    for m in cat.motions:
        values = timings.motions[m.name]
        assert len(values) == m.max_repetitions
        assert list(values) == sorted(values), m.name


def test_round_trip(tmp_path: Path) -> None:
    original = load_timings()
    measured = Timings("measured", "2026-12-13T01:00:00+00:00", "ab" * 32,
                       dict(original.motions), dict(original.transitions))
    path = save_timings(measured, tmp_path / "t.json")
    again = load_timings(path)
    assert again == measured
    assert json.loads(path.read_text())["transitions"]["left->both_middle"] == \
        measured.transition("left", "both_middle")
    # Saving must not touch the packaged file when a path is given.
    assert load_timings(TIMINGS_PATH).status == original.status


def test_lookup_errors() -> None:
    timings = load_timings()
    with pytest.raises(TimingsError, match="Did you mean 'fan'"):
        timings.duration("fann")
    with pytest.raises(TimingsError, match="1..1 repetitions, not 2"):
        timings.duration("move", 2)
    with pytest.raises(TimingsError, match="No timing for transition none->left"):
        timings.transition("none", "left")


@pytest.mark.parametrize(("edit", "expected"), [
    (lambda d: d["motions"].__setitem__("fan", [1.0, -2.0, 3.0, 4.0]),
     r"motions\['fan'\]\[1\]: must be a positive number"),
    (lambda d: d["motions"].__setitem__("fan", [1.0, 2.0]), r"motions\['fan'\]: must be a list"),
    (lambda d: d.__setitem__("status", "guessed"), r"field 'status' must be one of"),
    (lambda d: d["transitions"].__setitem__("left-both_top", 1.0), r"key must be 'from->to'"),
])
def test_malformed_timings(tmp_path: Path, edit, expected) -> None:
    path = edited(tmp_path, "timings", edit)
    with pytest.raises(TimingsError, match=expected) as info:
        load_timings(path)
    assert str(path) in str(info.value)


def test_check_reports_missing_motion(tmp_path: Path) -> None:
    path = edited(tmp_path, "timings", lambda d: d["motions"].pop("rotate"))
    with pytest.raises(TimingsError, match="lack key element 'rotate'"):
        load_timings(path).check(load_catalogue())


def test_check_reports_names_the_catalogue_lacks(tmp_path: Path) -> None:
    def rename(d: dict) -> None:
        d["motions"]["raise and lowr"] = d["motions"]["raise and lower"]
    path = edited(tmp_path, "timings", rename)
    with pytest.raises(TimingsError, match=r"key element 'raise and lowr', which the catalogue"
                                           r" .* lacks\. Did you mean 'raise and lower'"):
        load_timings(path).check(load_catalogue())
    path = edited(tmp_path, "timings", lambda d: d["transitions"].__setitem__("left->none", 1.0))
    with pytest.raises(TimingsError, match=r"transition left->none, which the catalogue"):
        load_timings(path).check(load_catalogue())


# -- what the measured timings let the planner do (issue 9) ---------------------------------
def test_variants_take_no_longer_than_the_default_they_replace() -> None:
    """Each '... while move' lasts as long as move; no grasp element outlasts the default."""
    timings, cat = load_timings(), load_catalogue()
    move, grasp = timings.duration("move"), timings.duration("grasp from middle")
    for m in cat.motions:
        if m.stage == "transport" and m.id != "turn_over_while_move":
            assert timings.duration(m.name) == move, m.name
        if m.stage == "grasp":
            assert timings.duration(m.name) <= grasp, m.name


def _plans(ratio: float) -> dict[str, tuple[tuple[str, int], ...]]:
    """Return property -> planned (element, repetitions) steps at a ratio, shipped data."""
    from planner.common.method import PROPERTIES
    from planner.generator import plan_sequence

    return {p: tuple((e.element, e.repetitions) for e in plan_sequence(p, ratio).key_elements())
            for p in PROPERTIES}


def test_ratio_one_plans_are_distinct_and_expressive() -> None:
    """At ratio 1 heavy and smelly get an element of utility >= 2 and plans differ."""
    from planner.generator import plan_sequence
    from planner.utilities import load_utilities

    table = load_utilities()
    for prop in ("heavy", "smelly"):
        plan = plan_sequence(prop, 1.0)
        best = max(table.utility(prop, e.element, e.repetitions) for e in plan.key_elements())
        assert best >= 2.0, (prop, plan.key_elements())
    assert len(set(_plans(1.0).values())) >= 3


def test_slip_and_raise_and_lower_come_early() -> None:
    """By ratio 1.5 slippery slips; by ratio 2 light raises and lowers or rotates."""
    assert "slip" in {e for e, _ in _plans(1.5)["slippery"]}
    assert {"raise and lower", "rotate"} & {e for e, _ in _plans(2.0)["light"]}
